"""Forecast uncertainty: Gaussian predictive boxes, their scores, and post-hoc calibration.

A probabilistic forecast is a pair (mean [N,T,4], std [N,T,4]) in normalized cx, cy, w, h, the four
channels independent Gaussians (the box filters' predictive covariance is diagonal:
:mod:`dronecast.filters.predictive`). NaN in ``std`` means the model gives no spread for that
channel (last-four: none; the centre filters: the size); :func:`fit_calibration` then supplies an
empirical one, the RMS error of that step and channel on the calibration windows.

Scores per window and future step (:func:`interval_scores`), in px of the sensor (FRED's 1280×720 by default):

- ``nll_center``: −log density of the true centre under the 2-D Gaussian, log(2π σx σy) + d²/2, with
  d² = (ex/σx)² + (ey/σy)² (density per px²);
- ``cover50_center``, ``cover90_center``: the true centre inside the 50 / 90 % ellipse, d² ≤ −2 ln(1 − p);
- ``cover50_corners``, ``cover90_corners``: the share of the four corner coordinates (x1, y1, x2, y2)
  inside their central 50 / 90 % interval; x1 = cx − w/2 has σ² = σ_cx² + σ_w²/4;
- ``radius90_center_px``: the radius of the circle with the area of the 90 % ellipse, sqrt(χ²₂(0.9) σx σy);
- ``width90_corners_px``: the mean width of the corners' 90 % intervals, 2 · 1.645 · σ;
- ``crps_center_px``: the continuous ranked probability score of cx and cy (Gaussian closed form), their mean.

Calibration (:class:`Calibration`) multiplies the std of each future step by temperatures fitted on
held-out windows (train-eval, never test) so that the nominal 90 % regions hold 90 % of them: for the
centre one temperature per step, from the 90 % quantile of d; for w and h one per step each, from
the 90 % quantile of |e|/σ. No calibrated std is below :data:`STD_FLOOR_PX`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from dronecast.boxes import corner_std, in_pixels, to_corners
from dronecast.datasets.root import FRED_FRAME, FRED_SENSOR_PX, Frame
from dronecast.errors import DronecastError

LEVELS = (0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 0.95, 0.99)  # reliability diagram levels
SCORES = ("nll_center", "cover50_center", "cover90_center", "cover50_corners", "cover90_corners",
          "radius90_center_px", "width90_corners_px", "crps_center_px")
CALIBRATION_LEVEL = 0.9
STD_FLOOR_PX = 0.5  # no forecast is surer than the labels' whole-pixel rounding: a track held still in the
# calibration windows would otherwise give an empirical std of 0 px


def chi2_2d(level: float) -> float:
    """The ``level`` quantile of χ² with 2 degrees of freedom, −2 ln(1 − level)."""
    return -2.0 * math.log(1.0 - level)


def normal_quantile(level: float) -> float:
    """The half-width in σ of the central ``level`` interval of a Gaussian (0.9 → 1.645)."""
    return float(torch.special.ndtri(torch.tensor(0.5 + level / 2, dtype=torch.float64)))


def std_floor(like: torch.Tensor, sensor_px: tuple[int, int] = FRED_SENSOR_PX) -> torch.Tensor:
    """[4] :data:`STD_FLOOR_PX` in normalized units of cx, cy, w, h on a ``sensor_px`` (width, height) frame."""
    w, h = sensor_px
    return STD_FLOOR_PX / like.new_tensor([w, h, w, h])


def corners(mean: torch.Tensor, std: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Means and std [...,4] of the corners (x1, y1, x2, y2) of independent Gaussian (cx, cy, w, h) boxes."""
    return to_corners(mean), corner_std(std)


def center_d2(mean: torch.Tensor, std: torch.Tensor, true: torch.Tensor) -> torch.Tensor:
    """Squared Mahalanobis distance [N,T] of the true centre (unit-free)."""
    return (((true[..., :2] - mean[..., :2]) / std[..., :2]) ** 2).sum(-1)


def gaussian_crps(error: torch.Tensor, std: torch.Tensor) -> torch.Tensor:
    """CRPS of N(0, σ²) at the error e (same unit as e): σ [z(2Φ(z) − 1) + 2φ(z) − 1/√π], z = e/σ."""
    z = error / std
    pdf = torch.exp(-0.5 * z * z) / math.sqrt(2 * math.pi)
    return std * (z * torch.erf(z / math.sqrt(2)) + 2 * pdf - 1 / math.sqrt(math.pi))


def interval_scores(mean: torch.Tensor, std: torch.Tensor, true: torch.Tensor,
                    sensor_px: tuple[int, int] = FRED_SENSOR_PX) -> dict[str, torch.Tensor]:
    """The scores of the module docstring per window and step [N,T] for normalized boxes [N,T,4]."""
    m, s, t = (in_pixels(x, sensor_px) for x in (mean, std, true))
    d2 = center_d2(m, s, t)
    log_area = torch.log(s[..., 0]) + torch.log(s[..., 1])
    cm, cs = corners(m, s)
    tc, _ = corners(t, torch.zeros_like(s))
    z_corner = (tc - cm).abs() / cs
    out = {
        "nll_center": math.log(2 * math.pi) + log_area + d2 / 2,
        "radius90_center_px": torch.sqrt(chi2_2d(0.9) * s[..., 0] * s[..., 1]),
        "width90_corners_px": (2 * normal_quantile(0.9) * cs).mean(-1),
        "crps_center_px": gaussian_crps(t[..., :2] - m[..., :2], s[..., :2]).mean(-1),
    }
    for level in (0.5, 0.9):
        pct = round(level * 100)
        out[f"cover{pct}_center"] = (d2 <= chi2_2d(level)).to(mean.dtype)
        out[f"cover{pct}_corners"] = (z_corner <= normal_quantile(level)).to(mean.dtype).mean(-1)
    return out


def reliability_counts(mean: torch.Tensor, std: torch.Tensor, true: torch.Tensor,
                       sensor_px: tuple[int, int] = FRED_SENSOR_PX) -> torch.Tensor:
    """[T, len(LEVELS)]: how many windows have their true centre inside each level's ellipse, per step."""
    d2 = center_d2(*(in_pixels(x, sensor_px) for x in (mean, std, true)))
    bounds = d2.new_tensor([chi2_2d(p) for p in LEVELS])
    return (d2[..., None] <= bounds).sum(0).to(torch.float64)


@dataclass(frozen=True)
class Calibration:
    """Per future step k and channel c: std ← (model std, or ``empirical_std`` where it gives none) ×
    ``temperature``. Arrays [T,4] (normalized units for ``empirical_std``, NaN where unused); step k
    lies (k + 1) · ``period_s`` after the last box (the label grid it was fitted on), and no std is
    below :data:`STD_FLOOR_PX` of a ``sensor_px`` (width, height) frame."""

    temperature: np.ndarray
    empirical_std: np.ndarray
    windows: int
    level: float = CALIBRATION_LEVEL
    period_s: float = FRED_FRAME.label_period_s
    sensor_px: tuple[int, int] = FRED_SENSOR_PX

    def __post_init__(self) -> None:
        _check_calibration(self)

    def apply(self, std: torch.Tensor | None, like: torch.Tensor) -> torch.Tensor:
        """Calibrated std [N,T,4] (T at most the calibrated steps) for a model's std (None: none)
        and its mean forecasts ``like`` [N,T,4]."""
        steps = like.shape[1]
        if steps > len(self.temperature):
            raise DronecastError(f"calibrated for {len(self.temperature)} future steps, {steps} asked for")
        empirical = torch.from_numpy(self.empirical_std[:steps]).to(like)
        if std is None and torch.isnan(empirical).any():
            raise DronecastError("this calibration scales a model's own spread and has no empirical one to give")
        base = empirical.expand_as(like) if std is None else torch.where(torch.isnan(std), empirical, std)
        return torch.maximum(base * torch.from_numpy(self.temperature[:steps]).to(like),
                             std_floor(like, self.sensor_px))

    def apply_at_leads(self, std: np.ndarray, lead_s: np.ndarray) -> np.ndarray:
        """Calibrated std [...,4] (NaN in ``std``: no model std) for forecasts ``lead_s`` [...] seconds
        after the last box, at any times: each takes the factors of the nearest label step, and
        leads past the calibrated horizon the last step's. The factors of a lead depend on that lead
        alone, never on the other leads asked for."""
        k = np.clip(np.rint(np.asarray(lead_s) / self.period_s).astype(np.int64) - 1, 0, len(self.temperature) - 1)
        base = np.where(np.isnan(std), self.empirical_std[k], std)
        if np.isnan(base).any():
            raise DronecastError("this calibration scales a model's own spread and has no empirical one to give")
        return np.maximum(base * self.temperature[k],
                          std_floor(torch.zeros(1, dtype=torch.float64), self.sensor_px).numpy())

    def as_dict(self) -> dict:
        return {"temperature": self.temperature.tolist(), "empirical_std": np.where(
            np.isnan(self.empirical_std), None, self.empirical_std).tolist(), "windows": self.windows,
            "level": self.level, "period_s": self.period_s, "sensor_px": list(self.sensor_px)}

    @classmethod
    def from_dict(cls, d: dict, source: str | Path | None = None, steps: int | None = None) -> Calibration:
        """The calibration written by :meth:`as_dict`, checked (``source``: the file it came from, for
        the error; ``steps``: the future steps it must cover)."""
        try:
            empirical = np.array([[np.nan if v is None else v for v in row] for row in d["empirical_std"]],
                                 dtype=np.float64)
            sensor = d.get("sensor_px", FRED_SENSOR_PX)
            out = cls(np.asarray(d["temperature"], dtype=np.float64), empirical, int(d["windows"]),
                      float(d["level"]), float(d.get("period_s", FRED_FRAME.label_period_s)),
                      (int(sensor[0]), int(sensor[1])))
        except DronecastError as exc:
            raise DronecastError(f"invalid calibration: {exc.reason}", source) from None
        except (KeyError, TypeError, ValueError) as exc:
            what = f"no {exc}" if isinstance(exc, KeyError) else str(exc).splitlines()[0][:100]
            raise DronecastError(f"invalid calibration ({what}): not written by dronecast", source) from None
        if steps is not None and len(out.temperature) != steps:
            raise DronecastError(f"calibration for {len(out.temperature)} future steps, the model forecasts {steps}",
                                 source)
        return out


def _check_calibration(c: Calibration) -> None:
    """Temperatures finite and > 0, [T,4] like the empirical std (finite and > 0 where given, NaN
    where the model gives its own), at least one window, a level in (0, 1) and a label period > 0."""
    t, e = np.asarray(c.temperature), np.asarray(c.empirical_std)
    if t.ndim != 2 or t.shape[1] != 4 or len(t) == 0 or e.shape != t.shape:
        raise DronecastError(f"temperatures and empirical std must both be [T,4] with T >= 1, got "
                             f"{list(t.shape)} and {list(e.shape)}")
    if not (np.isfinite(t).all() and (t > 0).all()):
        raise DronecastError("every temperature must be finite and positive")
    given = ~np.isnan(e)
    if not (np.isfinite(e[given]).all() and (e[given] > 0).all()):
        raise DronecastError("every empirical std must be finite and positive (or null)")
    if not (c.windows >= 1 and 0 < c.level < 1 and math.isfinite(c.period_s) and c.period_s > 0
            and min(c.sensor_px) >= 1):
        raise DronecastError(f"windows {c.windows}, level {c.level}, period {c.period_s} s or sensor {c.sensor_px} "
                             "out of range")


def load_calibration(source: Calibration | str | Path, method: str) -> Calibration:
    """A calibration, or a method's entry (e.g. ``cv_kalman``) of the ``<stem>_calibration.json`` that
    ``dronecast baselines --json`` writes, checked (:meth:`Calibration.from_dict`)."""
    if isinstance(source, Calibration):
        return source
    from dronecast.outputs import read_json

    path = Path(source)
    if not path.is_file():
        raise DronecastError("no such calibration file (dronecast baselines --json FILE writes "
                             "FILE_calibration.json beside it when it scores the test part)", path)
    entries = read_json(path)
    if not isinstance(entries, dict):
        raise DronecastError("not a calibration file (expected an object of methods)", path)
    if method not in entries:
        raise DronecastError(f"no {method} calibration here (it has {', '.join(entries) or 'none'})", path)
    entry = entries[method]
    if not isinstance(entry, dict):
        raise DronecastError(f"invalid {method} calibration (not an object)", path)
    return Calibration.from_dict(entry, path)


def fit_calibration(mean: torch.Tensor, true: torch.Tensor, std: torch.Tensor | None = None,
                    level: float = CALIBRATION_LEVEL, frame: Frame = FRED_FRAME) -> Calibration:
    """Fit :class:`Calibration` on held-out forecasts: means and true boxes [N,T,4], the model's std
    [N,T,4] (NaN per channel, or None, where it gives none). The temperatures make the nominal
    ``level`` centre ellipse and size intervals hold exactly ``level`` of these windows; ``frame``:
    the sensor and label period of the windows (step k lies (k + 1) periods after the last box)."""
    if len(mean) == 0:
        raise DronecastError("no windows to calibrate the forecast uncertainty on")
    mean, true = mean.double(), true.double()
    error = true - mean
    std = torch.full_like(mean, float("nan")) if std is None else std.double()
    missing = torch.isnan(std).any(0)  # [T,4]: channels without a model std at some window
    if (torch.isnan(std).any(0) != torch.isnan(std).all(0)).any():
        raise DronecastError("a model's std must be NaN for a channel in every window or in none")
    sensor = frame.sensor_px
    rms = torch.maximum(error.pow(2).mean(0).sqrt(), std_floor(error, sensor))
    empirical = torch.where(missing, rms, torch.full_like(rms, float("nan")))
    base = torch.maximum(torch.where(torch.isnan(std), rms.expand_as(std), std), std_floor(error, sensor))
    d = torch.sqrt(center_d2(*(in_pixels(x, sensor) for x in (mean, base, true))))  # [N,T]
    size_z = (error[..., 2:] / base[..., 2:]).abs()  # [N,T,2]
    q = lambda x: torch.from_numpy(np.quantile(x.numpy(), level, axis=0))  # noqa: E731
    centre = q(d) / math.sqrt(chi2_2d(level))
    sizes = q(size_z) / normal_quantile(level)
    temperature = torch.cat([centre[:, None], centre[:, None], sizes], 1).clamp_min(1e-6)
    return Calibration(temperature.numpy(), empirical.numpy(), int(len(mean)), level, frame.label_period_s, sensor)
