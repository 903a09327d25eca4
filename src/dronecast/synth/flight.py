"""Simulated multirotor flights seen by a pinhole camera (docs/protocol.md, Synthetic FRED), batched over flights.

Camera frame: X right, Y down, Z forward (metres); the drone must stay in front of the camera.
A pilot gives stick-like velocity commands that change abruptly at random times (flights toward
points in view, hovers that hold position, quick reversals), in a style drawn per recording; near
an image edge the command turns back toward the centre. The flight controller realizes the
commanded acceleration by tilting the thrust vector: the tilt follows its command with a first-order
lag (``attitude_lag_s``), so the tilt leads the acceleration it causes. Wind gusts (an
Ornstein–Uhlenbeck disturbance) push the drone and make a hover jitter; quadratic drag slows fast
flight.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dronecast.boxes import to_corners
from dronecast.constants import SENSOR_HEIGHT_PX, SENSOR_WIDTH_PX

GRAVITY_M_S2 = 9.81


@dataclass(frozen=True)
class Camera:
    """Pinhole camera of FRED's geometry (1280×720)."""

    width_px: int = SENSOR_WIDTH_PX
    height_px: int = SENSOR_HEIGHT_PX
    focal_px: float = 900.0

    def project(self, pos_m: np.ndarray) -> np.ndarray:
        """[...,3] camera-frame points → [...,2] pixel coordinates."""
        z = pos_m[..., 2]
        u = self.width_px / 2 + self.focal_px * pos_m[..., 0] / z
        v = self.height_px / 2 + self.focal_px * pos_m[..., 1] / z
        return np.stack([u, v], -1)


@dataclass(frozen=True)
class PilotStyle:
    """How one recording is flown. Stick commands switch at Poisson times, ``switch_interval_s``
    apart on average; a new command is a hover (hold the current position) with
    ``hover_probability``, a reversal of the current one with ``reversal_probability``, else a
    flight toward a point in view at a speed drawn up to ``max_speed_range_m_s``. ``gust_std_m_s2``:
    the strength of the wind on that day."""

    name: str
    weight: float
    max_speed_range_m_s: tuple[float, float]
    switch_interval_s: float
    hover_probability: float
    reversal_probability: float
    gust_std_m_s2: float


# calibrated against the real FRED sample (recordings 0, 132) and the paper's full-FRED ratios: tools/calibrate_synth.py
STYLES = (
    PilotStyle("hover", 0.3, (0.61, 2.39), 4.19, 0.6, 0.2, 0.63),  # slow, mostly holding position (like recording 132)
    PilotStyle("aggressive", 0.3, (4.8, 12.05), 1.73, 0.1, 0.35, 1.25),  # fast, quick reversals (like recording 0)
    PilotStyle("mixed", 0.4, (1.82, 7.26), 2.59, 0.3, 0.25, 0.94),
)


@dataclass(frozen=True)
class FlightConfig:
    """Pilot, wind and airframe; each flight draws a :class:`PilotStyle` by weight."""

    step_s: float = 1 / 300
    depth_range_m: tuple[float, float] = (1.28, 7.0)
    styles: tuple[PilotStyle, ...] = STYLES
    max_tilt_deg: float = 30.0
    attitude_lag_s: float = 0.1
    velocity_time_constant_s: float = 0.356  # how fast the flight controller reaches a commanded velocity
    hold_gain_per_s: float = 1.95  # position hold: commanded velocity per metre of drift
    gust_time_constant_s: float = 0.6  # correlation time of the wind disturbance (Ornstein–Uhlenbeck)
    drag_per_m: float = 0.02  # quadratic drag coefficient, a = −c·|v|·v
    edge_margin: float = 0.045  # fraction of the frame that counts as "near the edge"
    size_m: tuple[float, float] = (0.24, 0.12)  # airframe width, height


@dataclass
class Flight:
    """Sampled states of F flights over K time steps: t_s [K], pos/vel/acc [F,K,3], tilt_rad [F,K,2]
    (about the camera's Z- and X-axes: sideways and forward lean)."""

    t_s: np.ndarray
    pos_m: np.ndarray
    vel_m_s: np.ndarray
    acc_m_s2: np.ndarray
    tilt_rad: np.ndarray


def _points_in_view(n: int, rng: np.random.Generator, cfg: FlightConfig, cam: Camera,
                    central: float | np.ndarray) -> np.ndarray:
    """n random points whose projection lies in the central ``central`` fraction of the frame."""
    z = rng.uniform(*cfg.depth_range_m, n)
    u = rng.uniform(-0.5, 0.5, n) * central * cam.width_px
    v = rng.uniform(-0.5, 0.5, n) * central * cam.height_px
    return np.stack([u * z / cam.focal_px, v * z / cam.focal_px, z], -1)


def _leads_out(pos: np.ndarray, vel_cmd: np.ndarray, cfg: FlightConfig, cam: Camera) -> np.ndarray:
    """[F] bool: near an image edge with a command that moves the projection further out, or beyond
    a depth limit with one that goes further."""
    uv = cam.project(pos)
    e = cfg.edge_margin
    near = ((uv[:, 0] < e * cam.width_px) | (uv[:, 0] > (1 - e) * cam.width_px) | (uv[:, 1] < e * cam.height_px)
            | (uv[:, 1] > (1 - e) * cam.height_px))
    centre = np.array([cam.width_px / 2, cam.height_px / 2])
    radial = np.einsum("fi,fi->f", cam.project(pos + 0.1 * vel_cmd) - uv, uv - centre) > 0
    z = pos[:, 2]
    deeper = ((z < cfg.depth_range_m[0]) & (vel_cmd[:, 2] <= 0)) | ((z > cfg.depth_range_m[1]) & (vel_cmd[:, 2] >= 0))
    return (near & radial) | deeper


def simulate_flights(n_flights: int, duration_s: float, rng: np.random.Generator,
                     cfg: FlightConfig = FlightConfig(), cam: Camera = Camera()) -> Flight:
    """Integrate ``n_flights`` independent flights for ``duration_s`` (semi-implicit Euler).

    Pilot: piecewise-constant stick commands (see :class:`PilotStyle`); near an image edge or a depth
    limit, a command that leads further out is replaced by one toward the centre. Flight
    controller: velocity commands (or position hold while hovering) become acceleration commands
    with time constant ``velocity_time_constant_s``, realized by tilting (the tilt lags its command
    by ``attitude_lag_s``, so it leads the acceleration). Wind: an Ornstein–Uhlenbeck acceleration
    per axis. Quadratic drag slows fast flight."""
    steps = int(round(duration_s / cfg.step_s)) + 1
    dt = cfg.step_s
    weights = np.array([s.weight for s in cfg.styles], dtype=np.float64)
    style = rng.choice(len(cfg.styles), size=n_flights, p=weights / weights.sum())
    pick = lambda field: np.array([getattr(cfg.styles[k], field) for k in style])  # noqa: E731
    switch_rate = 1.0 / pick("switch_interval_s")
    p_hover, p_reverse, gust_std = pick("hover_probability"), pick("reversal_probability"), pick("gust_std_m_s2")
    speed_lo, speed_hi = np.array([cfg.styles[k].max_speed_range_m_s for k in style]).T
    pos = _points_in_view(n_flights, rng, cfg, cam, central=0.6)
    vel = np.zeros((n_flights, 3))
    tilt = np.zeros((n_flights, 2))
    vertical_acc = np.zeros(n_flights)
    gust = rng.normal(0.0, 1.0, (n_flights, 3)) * gust_std[:, None]
    vel_cmd = np.zeros((n_flights, 3))
    hovering = np.ones(n_flights, dtype=bool)
    hold = pos.copy()
    max_tilt = np.deg2rad(cfg.max_tilt_deg)
    decay = np.exp(-dt / cfg.gust_time_constant_s)
    out_pos = np.empty((n_flights, steps, 3))
    out_vel = np.empty_like(out_pos)
    out_acc = np.empty_like(out_pos)
    out_tilt = np.empty((n_flights, steps, 2))
    for k in range(steps):
        # pilot: a new stick command at Poisson times, or when the current one leads out of view
        outward = _leads_out(pos, np.where(hovering[:, None], vel, vel_cmd), cfg, cam)
        switch = (rng.random(n_flights) < switch_rate * dt) | outward
        if switch.any():
            n = int(switch.sum())
            draw = rng.random(n)
            target = _points_in_view(n, rng, cfg, cam, central=np.where(outward[switch], 0.4, 0.8))
            to_target = target - pos[switch]
            speed = rng.uniform(speed_lo[switch], speed_hi[switch])
            new_cmd = to_target / np.maximum(np.linalg.norm(to_target, axis=1, keepdims=True), 1e-6) * speed[:, None]
            hover = (draw < p_hover[switch]) & ~outward[switch]
            reverse = ~hover & (draw < p_hover[switch] + p_reverse[switch]) & ~hovering[switch] & ~outward[switch]
            new_cmd[reverse] = -vel_cmd[switch][reverse]
            new_cmd[hover] = 0.0
            vel_cmd[switch] = new_cmd
            hovering[switch] = hover
            hold[switch] = pos[switch]
        target_vel = np.where(hovering[:, None], cfg.hold_gain_per_s * (hold - pos), vel_cmd)
        acc_cmd = (target_vel - vel) / cfg.velocity_time_constant_s
        # horizontal (X, Z) acceleration through tilt, lagging its command; vertical through thrust
        tilt_cmd = np.clip(np.arctan(acc_cmd[:, [0, 2]] / GRAVITY_M_S2), -max_tilt, max_tilt)
        tilt += (tilt_cmd - tilt) * (dt / cfg.attitude_lag_s)
        vertical_acc += (np.clip(acc_cmd[:, 1], -3.0, 3.0) - vertical_acc) * (dt / cfg.attitude_lag_s)
        gust = gust * decay + rng.normal(0.0, 1.0, (n_flights, 3)) * (gust_std * np.sqrt(1 - decay**2))[:, None]
        drag = -cfg.drag_per_m * np.linalg.norm(vel, axis=1, keepdims=True) * vel
        acc = np.stack([GRAVITY_M_S2 * np.tan(tilt[:, 0]), vertical_acc, GRAVITY_M_S2 * np.tan(tilt[:, 1])], -1)
        acc = acc + drag + gust
        vel = vel + acc * dt
        pos = pos + vel * dt
        pos[:, 2] = np.maximum(pos[:, 2], 1.0)  # never behind the camera
        out_pos[:, k], out_vel[:, k], out_acc[:, k], out_tilt[:, k] = pos, vel, acc, tilt
    return Flight(np.arange(steps) * dt, out_pos, out_vel, out_acc, out_tilt)


def flight_boxes(flight: Flight, cfg: FlightConfig = FlightConfig(), cam: Camera = Camera()) -> np.ndarray:
    """[F,K,4] true corner boxes (x1, y1, x2, y2) in pixels, unclipped."""
    center = cam.project(flight.pos_m)
    z = flight.pos_m[..., 2]
    half_w = 0.5 * cam.focal_px * cfg.size_m[0] / z
    half_h = 0.5 * cam.focal_px * cfg.size_m[1] / z
    return to_corners(np.stack([center[..., 0], center[..., 1], 2 * half_w, 2 * half_h], -1))  # ×2, /2: exact
