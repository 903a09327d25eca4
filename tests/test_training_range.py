"""A learned row abstains outside its training data: where its inputs leave the range the training
windows spanned, it forecasts exactly the CV filter; inside, the row itself."""

from __future__ import annotations

import torch

from dronecast.filters.kalman import kalman_forecast
from dronecast.filters.params import FRED_PAPER_CV
from dronecast.residual.model import ResidualConfig, ResidualForecaster


def _windows(n: int, period_s: float, speed: float, seed: int) -> tuple[torch.Tensor, ...]:
    """n straight tracks at a random speed up to ``speed`` (frame widths per s), 13 history boxes
    ``period_s`` apart, 12 future ones."""
    g = torch.Generator().manual_seed(seed)
    t = torch.arange(-12, 13, dtype=torch.float64) * period_s
    start = 0.3 + 0.4 * torch.rand(n, 1, 4, generator=g, dtype=torch.float64)
    start[..., 2:] = 0.05
    v = speed * (2 * torch.rand(n, 1, 4, generator=g, dtype=torch.float64) - 1)
    v[..., 2:] = 0
    boxes = start + v * t[None, :, None]
    ht, ft = t[None, :13].expand(n, 13) - t[12], t[None, 13:].expand(n, 12) - t[12]
    return boxes[:, :13].float(), ht.float().contiguous(), ft.float().contiguous()


def _trained_looking(model: ResidualForecaster) -> ResidualForecaster:
    """A row whose head is not zero, so that its forecasts differ from the filter's."""
    torch.manual_seed(0)
    for p in model.parameters():
        p.data.normal_(0, 0.1)
    return model.eval()


def test_outside_the_training_range_the_row_is_the_cv_filter():
    model = ResidualForecaster(ResidualConfig.from_name("mlp"), FRED_PAPER_CV)
    hb, ht, _ = _windows(500, 1 / 25, 0.2, seed=0)
    model.fit_input_range(hb, ht)
    model = _trained_looking(model)

    inside_b, inside_t, inside_f = _windows(50, 1 / 25, 0.1, seed=1)  # the same camera, slower tracks
    other_b, other_t, other_f = _windows(50, 1 / 30, 0.1, seed=1)  # another label rate
    fast_b, fast_t, _ = _windows(50, 1 / 25, 3.0, seed=2)  # far faster than any training track
    assert not model.outside_training_range(inside_b, inside_t).any()
    assert model.outside_training_range(other_b, other_t).all()
    assert model.outside_training_range(fast_b, fast_t).float().mean() > 0.9

    with torch.no_grad():
        cv = kalman_forecast(other_b.double(), other_t.double(), other_f.double(), FRED_PAPER_CV).float()
        assert torch.allclose(model(other_b, other_t, other_f), cv, atol=1e-6)
        inside_cv = kalman_forecast(inside_b.double(), inside_t.double(), inside_f.double(), FRED_PAPER_CV).float()
        assert (model(inside_b, inside_t, inside_f) - inside_cv).abs().amax() > 1e-3  # the row itself


def test_mirrored_training_spans_the_mirror_image():
    model = ResidualForecaster(ResidualConfig.from_name("mlp"), FRED_PAPER_CV)
    hb, ht, _ = _windows(300, 1 / 25, 0.2, seed=0)
    speed = 0.1 + 0.1 * torch.rand(len(hb), 1, generator=torch.Generator().manual_seed(4))
    hb[..., 0] = 0.5 + speed * ht  # every training track flies right, 0.1 to 0.2 frame widths per s
    mirror = hb.clone()
    mirror[..., 0] = 1 - mirror[..., 0]  # the same tracks flying left
    model.fit_input_range(hb, ht)
    assert model.outside_training_range(mirror, ht).all()
    model.fit_input_range(hb, ht, mirrored=True)
    assert not model.outside_training_range(mirror, ht).any()


def test_a_run_from_before_the_range_never_abstains_and_a_resumed_one_keeps_its_range():
    old = {k: v for k, v in ResidualForecaster(ResidualConfig.from_name("mlp"), FRED_PAPER_CV).state_dict().items()
           if not k.startswith("range_")}  # a checkpoint written before the range existed
    other_b, other_t, _ = _windows(20, 1 / 30, 3.0, seed=1)
    loaded = ResidualForecaster(ResidualConfig.from_name("mlp"), FRED_PAPER_CV)  # as load_model builds it
    loaded.load_state_dict(old)
    assert not loaded.outside_training_range(other_b, other_t).any()
    resumed = ResidualForecaster(ResidualConfig.from_name("mlp"), FRED_PAPER_CV)  # as training resumes
    resumed.fit_input_range(*_windows(100, 1 / 25, 0.2, seed=0)[:2])
    resumed.load_state_dict(old)
    assert resumed.outside_training_range(other_b, other_t).all()


def test_clock_jitter_is_not_another_camera():
    model = ResidualForecaster(ResidualConfig.from_name("mlp"), FRED_PAPER_CV)
    hb, ht, _ = _windows(300, 1 / 25, 0.2, seed=0)
    model.fit_input_range(hb, ht)
    jb, jt, _ = _windows(50, 1 / 25, 0.1, seed=1)
    g = torch.Generator().manual_seed(3)
    jittered = jt + 0.002 * (2 * torch.rand(jt.shape, generator=g) - 1)  # ±2 ms, a twentieth of a period
    jittered[:, -1] = 0.0
    assert not model.outside_training_range(jb, jittered).any()
