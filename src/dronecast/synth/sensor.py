"""Events of simulated drones seen by an event camera (docs/protocol.md, Synthetic FRED), generated per simulation step.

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
drops events that follow the previous one too closely. Like the event-rate controller of Prophesee
sensors, a drone's events beyond ``drone_event_rate_limit_hz`` are dropped uniformly at random, step
by step (a near drone's rotors would otherwise give millions of events a second).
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
def rotor_rpm(acc_y_m_s2, roll_rad, pitch_rad, hover_rpm):
    """[4] RPM of the rotors (back-left, back-right, front-left, front-right) of a drone with vertical
    acceleration acc_y (image y, down positive) and tilt: the total thrust balances gravity and the
    vertical acceleration over cos(roll)·cos(pitch); a lean shifts it between sides (the controller's
    differential thrust), ±15 % per radian; thrust ∝ RPM²."""
    thrust = max(0.2, (GRAVITY_M_S2 - acc_y_m_s2) / GRAVITY_M_S2) / max(0.3, np.cos(roll_rad) * np.cos(pitch_rad))
    out = np.empty(4)
    for r in range(4):
        side = -1.0 if r % 2 == 0 else 1.0
        depth = -1.0 if r < 2 else 1.0
        share = 1.0 + 0.15 * (side * roll_rad + depth * pitch_rad)
        out[r] = hover_rpm * np.sqrt(max(0.05, thrust * share))
    return out


@numba.njit(cache=True)
def _flight_events(t_s, pos, vel, acc, tilt, step_s, focal, width, height, body_w_m, body_h_m,
                   rotor_r_m, rotor_off_m, rotor_h_m, hover_rpm, blades, blade_fire, blade_contrast,
                   body_contrast, edge_density, thresholds, step_budget, seed, cap):
    """Events (x, y, p, t_us) of one drone along its sampled flight, at most ``step_budget`` per step
    (the event-rate controller: a uniform random subset of a step's events is kept when there are
    more), and whether ``cap`` (the buffer) overflowed before the end (then call again with more)."""
    np.random.seed(seed)
    xs = np.empty(cap, np.int32)
    ys = np.empty(cap, np.int32)
    ps = np.empty(cap, np.int8)
    ts = np.empty(cap, np.int64)
    n = n_step = 0
    phase = np.random.random(4)
    cx0, cy0 = width / 2.0, height / 2.0
    for k in range(t_s.shape[0] - 1):
        if n > n_step:  # the previous step's events, thinned to the budget
            n = _thin(xs, ys, ps, ts, n_step, n, step_budget)
        n_step = n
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
        rotors = rotor_rpm(acc[k, 1], roll, pitch, hover_rpm)
        for r in range(4):
            side = -1.0 if r % 2 == 0 else 1.0  # left / right
            depth = -1.0 if r < 2 else 1.0  # back / front
            rpm = rotors[r]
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
                                return xs[:n], ys[:n], ps[:n], ts[:n], True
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
                    return xs[:n], ys[:n], ps[:n], ts[:n], True
                xs[n], ys[n], ps[n] = px, py, pol
                ts[n] = int(t0_us + dt_us * np.random.random())
                n += 1
    if n > n_step:
        n = _thin(xs, ys, ps, ts, n_step, n, step_budget)
    return xs[:n], ys[:n], ps[:n], ts[:n], False


@numba.njit(cache=True)
def _thin(xs, ys, ps, ts, start, end, budget):
    """Keep a uniform random ``budget`` of the events start:end (partial Fisher–Yates); the new end.
    Draws nothing when they fit, so flights under the rate limit keep their events exactly."""
    if end - start <= budget:
        return end
    for i in range(start, start + budget):
        j = i + int(np.random.random() * (end - i))
        xs[i], xs[j] = xs[j], xs[i]
        ys[i], ys[j] = ys[j], ys[i]
        ps[i], ps[j] = ps[j], ps[i]
        ts[i], ts[j] = ts[j], ts[i]
    return start + budget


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
        step_budget = max(1, int(sensor.drone_event_rate_limit_hz * flight_cfg.step_s))
        seed = int(rng.integers(2**31))
        cap = min(step_budget * len(steps), 1 << 25) + (1 << 20)  # the budget bounds all steps but the last
        while True:  # overflowed: the same draws again, with room for them
            *events, overflow = _flight_events(
                flight.t_s[steps], flight.pos_m[i, steps], flight.vel_m_s[i, steps], flight.acc_m_s2[i, steps],
                flight.tilt_rad[i, steps], flight_cfg.step_s, cam.focal_px, cam.width_px, cam.height_px,
                flight_cfg.size_m[0], flight_cfg.size_m[1], sensor.rotor_radius_m, sensor.rotor_offset_m,
                sensor.rotor_height_m, sensor.hover_rpm, sensor.blades, sensor.blade_fire_probability,
                sensor.blade_contrast, sensor.body_contrast, sensor.edge_density, thresholds, step_budget, seed, cap)
            if not overflow:
                break
            cap *= 4
        parts.append(events)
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
