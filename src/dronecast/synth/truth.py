"""Ground truth that synthetic FRED knows and real FRED does not: each rotor's RPM per label.

``<recording>/rotor_rpm.txt`` (dronecast's own file, not part of FRED's layout), one line per
label of ``coordinates.txt``: ``t_s: rpm_back_left, rpm_back_right, rpm_front_left, rpm_front_right,
drone_id`` — the rotor speeds the event simulator used at that label's time (docs/protocol.md,
Synthetic FRED; :func:`dronecast.synth.sensor.rotor_rpm`).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from dronecast.errors import DronecastError

ROTOR_RPM_FILE = "rotor_rpm.txt"


def rotor_rpm_line(t_s: float, rpm: np.ndarray, drone_id: int) -> str:
    return f"{t_s:.6f}: " + ", ".join(f"{r:.2f}" for r in rpm) + f", {drone_id}.0"


def read_rotor_rpm(folder: str | Path) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    """{drone id: (t_s [K], rpm [K,4])} from a synthetic recording folder's ``rotor_rpm.txt``."""
    path = Path(folder) / ROTOR_RPM_FILE
    if not path.is_file():
        raise DronecastError(f"no {ROTOR_RPM_FILE}: rotor speeds are known only for synthetic FRED written by "
                             "'dronecast synth' with events", Path(folder))
    rows: dict[int, list] = {}
    for number, line in enumerate(path.read_text().splitlines(), 1):
        time, _, rest = line.partition(":")
        try:
            values = [float(v) for v in rest.split(",")]
            if len(values) != 5:
                raise ValueError
            rows.setdefault(int(values[4]), []).append([float(time), *values[:4]])
        except ValueError:
            raise DronecastError(f"line {number}: expected 't_s: rpm, rpm, rpm, rpm, id', got {line[:60]!r}",
                                 path) from None
    return {d: (np.array(r)[:, 0], np.array(r)[:, 1:]) for d, r in rows.items()}
