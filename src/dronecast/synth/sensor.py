"""Events of simulated drones seen by an event camera (SPEC §8), generated per simulation step.

Sources, all on one µs clock:
- propellers: four rotor discs above the body (±0.15 m sideways and in depth). Each blade pass
  darkens then restores a disc pixel, giving a negative then a positive event. The blade-pass
  frequency is blades × RPM / 60, with each rotor's RPM set by its share of the thrust, so the
  rotors of a tilting or accelerating drone flicker at different rates. The disc layout turns with
  the tilt (sideways lean rotates it in the image, forward lean separates front and back rotors),
  so the events show the attitude that leads the acceleration;
- the body: an ellipse whose outline sweeps pixels as it moves; the leading edge (dark body
  arriving over brighter sky) gives negative events, the trailing edge positive ones, in
  proportion to the normal speed;
- background noise: events at uniformly random pixels and times over the whole frame.
Every pixel has its own contrast threshold (normal around ``threshold``), which sets how many
events a brightness step of a given log contrast produces there; a refractory period per pixel
drops events that follow the previous one too closely.
"""

from __future__ import annotations

import numba
import numpy as np

from dronecast.configs import SensorConfig
from dronecast.synth.flight import GRAVITY_M_S2, Camera, Flight, FlightConfig


@numba.njit(cache=True)
def _poisson(lam):
    return np.random.poisson(lam) if lam > 0 else 0


@numba.njit(cache=True)
def _flight_events(t_s, pos, vel, acc, tilt, step_s, focal, width, height, body_w_m, body_h_m,
                   rotor_r_m, rotor_off_m, rotor_h_m, hover_rpm, blades, blade_fire, blade_contrast,
                   body_contrast, edge_density, thresholds, seed, cap):
    """Events (x, y, p, t_us) of one drone along its sampled flight; ``cap`` bounds their number."""
    np.random.seed(seed)
    xs = np.empty(cap, np.int32)
    ys = np.empty(cap, np.int32)
    ps = np.empty(cap, np.int8)
    ts = np.empty(cap, np.int64)
    n = 0
    phase = np.random.random(4)
    cx0, cy0 = width / 2.0, height / 2.0
    for k in range(t_s.shape[0] - 1):
        z = pos[k, 2]
        if z < 0.5:
            continue
        scale = focal / z
        u = cx0 + scale * pos[k, 0]
        v = cy0 + scale * pos[k, 1]
        if u < -50 or u > width + 50 or v < -50 or v > height + 50:
            continue
        t0_us = t_s[k] * 1e6
        dt_us = step_s * 1e6
        roll, pitch = tilt[k, 0], tilt[k, 1]
        cr, sr = np.cos(roll), np.sin(roll)
        # thrust per rotor: total thrust balances gravity and vertical acceleration; a lean shifts
        # it between sides (the controller's differential thrust), here ±15 % per radian of lean
        thrust = max(0.2, (GRAVITY_M_S2 - acc[k, 1]) / GRAVITY_M_S2) / max(0.3, np.cos(roll) * np.cos(pitch))
        for r in range(4):
            side = -1.0 if r % 2 == 0 else 1.0  # left / right
            depth = -1.0 if r < 2 else 1.0  # back / front
            share = 1.0 + 0.15 * (side * roll + depth * pitch)
            rpm = hover_rpm * np.sqrt(max(0.05, thrust * share))
            passes = blades * rpm / 60.0 * step_s
            # rotor image position: lateral offset turned by the roll; depth offset shows as a
            # vertical shift by the pitch (front rotors dip when leaning forward)
            lx, ly = side * rotor_off_m, -rotor_h_m + depth * rotor_off_m * np.sin(pitch)
            ru = u + scale * (cr * lx - sr * ly)
            rv = v + scale * (sr * lx + cr * ly)
            radius = max(1.0, scale * rotor_r_m)
            area = np.pi * radius * radius
            start = phase[r]
            phase[r] = (phase[r] + passes) % 1.0
            n_pass = int(np.floor(start + passes))
            for b in range(n_pass):
                t_pass = t0_us + dt_us * (b + 1 - start) / passes
                if t_pass >= t0_us + dt_us:
                    break
                hits = _poisson(area * blade_fire)
                for _ in range(hits):
                    a = 2 * np.pi * np.random.random()
                    d = radius * np.sqrt(np.random.random())
                    px, py = int(ru + d * np.cos(a)), int(rv + d * np.sin(a))
                    if px < 0 or py < 0 or px >= width or py >= height:
                        continue
                    count = int(blade_contrast / thresholds[py, px])
                    half_period = 0.5 * 1e6 * 60.0 / (rpm * blades)
                    for c in range(count):
                        for pol in range(2):
                            if n >= cap:
                                return xs[:n], ys[:n], ps[:n], ts[:n]
                            xs[n], ys[n], ps[n] = px, py, pol
                            ts[n] = int(t_pass + pol * 0.5 * half_period + c * 30 + 40 * np.random.random())
                            n += 1
        # body outline: sampled points, leading edge negative, trailing edge positive
        vu = scale * vel[k, 0] - scale * pos[k, 0] * vel[k, 2] / z
        vv = scale * vel[k, 1] - scale * pos[k, 1] * vel[k, 2] / z
        speed = np.sqrt(vu * vu + vv * vv)
        aw, ah = max(1.0, 0.5 * scale * body_w_m), max(1.0, 0.5 * scale * body_h_m * max(0.3, np.cos(pitch)))
        perimeter = np.pi * (aw + ah)
        samples = _poisson(perimeter * speed * step_s * edge_density)
        for _ in range(samples):
            a = 2 * np.pi * np.random.random()
            ex, ey = aw * np.cos(a), ah * np.sin(a)
            nx, ny = np.cos(a) / aw, np.sin(a) / ah
            norm = np.sqrt(nx * nx + ny * ny)
            vn = (vu * nx + vv * ny) / norm
            if np.random.random() * speed > abs(vn):
                continue
            px = int(u + cr * ex - sr * ey)
            py = int(v + sr * ex + cr * ey)
            if px < 0 or py < 0 or px >= width or py >= height:
                continue
            pol = 0 if vn > 0 else 1
            count = int(body_contrast / thresholds[py, px])
            for _ in range(count):
                if n >= cap:
                    return xs[:n], ys[:n], ps[:n], ts[:n]
                xs[n], ys[n], ps[n] = px, py, pol
                ts[n] = int(t0_us + dt_us * np.random.random())
                n += 1
    return xs[:n], ys[:n], ps[:n], ts[:n]


@numba.njit(cache=True)
def _refractory(x, y, t, width, height, refractory_us):
    """Mask of the events kept: each pixel ignores events within the refractory period of its last."""
    last = np.full(width * height, -(1 << 62), dtype=np.int64)
    keep = np.zeros(t.shape[0], dtype=np.bool_)
    for i in range(t.shape[0]):
        pix = y[i] * width + x[i]
        if t[i] - last[pix] >= refractory_us:
            keep[i] = True
            last[pix] = t[i]
    return keep


def pixel_thresholds(rng: np.random.Generator, cfg: SensorConfig, cam: Camera) -> np.ndarray:
    """[H, W] per-pixel contrast thresholds (kept above a third of the mean)."""
    return np.maximum(rng.normal(cfg.threshold, cfg.threshold_sigma, (cam.height_px, cam.width_px)),
                      cfg.threshold / 3)


def recording_events(
    flights: list[tuple[Flight, int, np.ndarray]], duration_s: float, rng: np.random.Generator,
    sensor: SensorConfig = SensorConfig(), flight_cfg: FlightConfig = FlightConfig(), cam: Camera = Camera(),
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """All events of one recording, sorted by time (µs from the recording start).

    ``flights`` holds (flight, index into it, [K] bool mask of the steps where that drone is present).
    """
    thresholds = pixel_thresholds(rng, sensor, cam)
    parts = []
    for flight, i, present in flights:
        steps = np.flatnonzero(present)
        if len(steps) < 2:
            continue
        cap = int(4e5 * duration_s) + 1000
        parts.append(_flight_events(
            flight.t_s[steps], flight.pos_m[i, steps], flight.vel_m_s[i, steps], flight.acc_m_s2[i, steps],
            flight.tilt_rad[i, steps], flight_cfg.step_s, cam.focal_px, cam.width_px, cam.height_px,
            flight_cfg.size_m[0], flight_cfg.size_m[1], sensor.rotor_radius_m, sensor.rotor_offset_m,
            sensor.rotor_height_m, sensor.hover_rpm, sensor.blades, sensor.blade_fire_probability,
            sensor.blade_contrast, sensor.body_contrast, sensor.edge_density, thresholds,
            int(rng.integers(2**31)), cap))
    n_noise = rng.poisson(sensor.noise_rate_hz * duration_s)
    parts.append((rng.integers(0, cam.width_px, n_noise).astype(np.int32),
                  rng.integers(0, cam.height_px, n_noise).astype(np.int32),
                  rng.integers(0, 2, n_noise).astype(np.int8),
                  rng.integers(0, int(duration_s * 1e6), n_noise).astype(np.int64)))
    x, y, p, t = (np.concatenate([part[j] for part in parts]) for j in range(4))
    inside = (t >= 0) & (t < int(duration_s * 1e6))
    x, y, p, t = x[inside], y[inside], p[inside], t[inside]
    order = np.argsort(t, kind="stable")
    x, y, p, t = x[order], y[order], p[order], t[order]
    keep = _refractory(x, y, t, cam.width_px, cam.height_px, sensor.refractory_us)
    return x[keep].astype(np.uint16), y[keep].astype(np.uint16), p[keep].astype(np.uint8), t[keep]
