"""Simulated multirotor flights seen by a pinhole camera (SPEC §8), batched over flights.

Camera frame: X right, Y down, Z forward (metres); the drone must stay in front of the camera.
A pilot steers toward waypoints inside the camera's view and picks a new one, toward the image
centre, when the drone nears an image edge. The commanded horizontal acceleration is realized by
tilting the thrust vector: the tilt follows its command with a first-order lag (``attitude_lag_s``),
so the tilt leads the acceleration it causes. Quadratic drag slows fast flight.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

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
class FlightConfig:
    """Pilot and airframe parameters; per-flight values are drawn from the given ranges."""

    step_s: float = 1 / 300
    depth_range_m: tuple[float, float] = (4.0, 22.0)
    max_speed_range_m_s: tuple[float, float] = (2.0, 9.0)
    max_tilt_deg: float = 30.0
    attitude_lag_s: float = 0.1
    velocity_gain_s: float = 0.7  # time constant of the pilot's velocity tracking
    drag_per_m: float = 0.02  # quadratic drag coefficient, a = −c·|v|·v
    edge_margin: float = 0.08  # fraction of the frame that counts as "near the edge"
    waypoint_hold_range_s: tuple[float, float] = (1.5, 5.0)
    size_m: tuple[float, float] = (0.40, 0.20)  # airframe width, height


@dataclass
class Flight:
    """Sampled states of F flights over K time steps: t_s [K], pos/vel/acc [F,K,3], tilt_rad [F,K,2]
    (about the camera's Z- and X-axes: sideways and forward lean)."""

    t_s: np.ndarray
    pos_m: np.ndarray
    vel_m_s: np.ndarray
    acc_m_s2: np.ndarray
    tilt_rad: np.ndarray


def _waypoints(n: int, rng: np.random.Generator, cfg: FlightConfig, cam: Camera, central: float) -> np.ndarray:
    """n random points whose projection lies in the central ``central`` fraction of the frame."""
    z = rng.uniform(*cfg.depth_range_m, n)
    u = rng.uniform(-central / 2, central / 2, n) * cam.width_px
    v = rng.uniform(-central / 2, central / 2, n) * cam.height_px
    return np.stack([u * z / cam.focal_px, v * z / cam.focal_px, z], -1)


def simulate_flights(n_flights: int, duration_s: float, rng: np.random.Generator,
                     cfg: FlightConfig = FlightConfig(), cam: Camera = Camera()) -> Flight:
    """Integrate ``n_flights`` independent flights for ``duration_s`` (semi-implicit Euler)."""
    steps = int(round(duration_s / cfg.step_s)) + 1
    dt = cfg.step_s
    pos = _waypoints(n_flights, rng, cfg, cam, central=0.6)
    vel = np.zeros((n_flights, 3))
    tilt = np.zeros((n_flights, 2))
    vertical_acc = np.zeros(n_flights)
    target = _waypoints(n_flights, rng, cfg, cam, central=0.8)
    hold = rng.uniform(*cfg.waypoint_hold_range_s, n_flights)
    max_speed = rng.uniform(*cfg.max_speed_range_m_s, n_flights)
    max_tilt = np.deg2rad(cfg.max_tilt_deg)
    out_pos = np.empty((n_flights, steps, 3))
    out_vel = np.empty_like(out_pos)
    out_acc = np.empty_like(out_pos)
    out_tilt = np.empty((n_flights, steps, 2))
    for k in range(steps):
        # pilot: new waypoint when reached, when held long enough, or (toward the centre) near an edge
        uv = cam.project(pos)
        edge = cfg.edge_margin
        near_edge = ((uv[:, 0] < edge * cam.width_px) | (uv[:, 0] > (1 - edge) * cam.width_px)
                     | (uv[:, 1] < edge * cam.height_px) | (uv[:, 1] > (1 - edge) * cam.height_px)
                     | (pos[:, 2] < cfg.depth_range_m[0]) | (pos[:, 2] > cfg.depth_range_m[1]))
        hold -= dt
        reached = np.linalg.norm(target - pos, axis=1) < 0.5
        renew = reached | (hold <= 0)
        turn_back = near_edge & (np.linalg.norm(uv - [cam.width_px / 2, cam.height_px / 2], axis=1)
                                 < np.linalg.norm(cam.project(target) - [cam.width_px / 2, cam.height_px / 2], axis=1))
        renew |= turn_back
        if renew.any():
            n = int(renew.sum())
            target[renew] = _waypoints(n, rng, cfg, cam, central=np.where(near_edge[renew], 0.4, 0.8))
            hold[renew] = rng.uniform(*cfg.waypoint_hold_range_s, n)
        to_target = target - pos
        distance = np.linalg.norm(to_target, axis=1, keepdims=True)
        speed_cmd = np.minimum(max_speed[:, None], 0.8 * distance)
        vel_cmd = to_target / np.maximum(distance, 1e-6) * speed_cmd
        acc_cmd = (vel_cmd - vel) / cfg.velocity_gain_s
        # horizontal (X, Z) acceleration through tilt, lagging its command; vertical through thrust
        tilt_cmd = np.clip(np.arctan(acc_cmd[:, [0, 2]] / GRAVITY_M_S2), -max_tilt, max_tilt)
        tilt += (tilt_cmd - tilt) * (dt / cfg.attitude_lag_s)
        vertical_acc += (np.clip(acc_cmd[:, 1], -3.0, 3.0) - vertical_acc) * (dt / cfg.attitude_lag_s)
        drag = -cfg.drag_per_m * np.linalg.norm(vel, axis=1, keepdims=True) * vel
        acc = np.stack([GRAVITY_M_S2 * np.tan(tilt[:, 0]), vertical_acc, GRAVITY_M_S2 * np.tan(tilt[:, 1])], -1) + drag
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
    cx, cy = center[..., 0], center[..., 1]
    return np.stack([cx - half_w, cy - half_h, cx + half_w, cy + half_h], -1)
