"""The shipped forecasters: listed, loadable by name everywhere a run folder is taken, abstaining on
another camera's label rate, and one-line errors for what they cannot do."""

from __future__ import annotations

import numpy as np
import pytest

from dronecast.cli import main
from dronecast.deploy.online import Forecaster, StreamConfig
from dronecast.deploy.pretrained import CATALOGUE, pretrained_run, resolve_run
from dronecast.errors import DronecastError

NAME = "anti-uav410-mlp-0.8"
FRED_NAME = "fred-synthetic-mlp-0.8"  # trained on synthetic FRED only
UNGATED = StreamConfig(outcome_gate=False)  # the row itself on every track, not the outcome gate


def test_the_command_lists_every_shipped_forecaster(capsys):
    assert main(["pretrained"]) == 0
    out = capsys.readouterr().out
    assert set(CATALOGUE) == {NAME, FRED_NAME}
    for name in CATALOGUE:
        assert name in out
        assert (pretrained_run(name) / "best.pt").is_file()


def test_names_resolve_and_paths_stay_paths(tmp_path):
    assert resolve_run(NAME) == CATALOGUE[NAME].run
    assert resolve_run(tmp_path) == tmp_path
    with pytest.raises(DronecastError, match="dronecast pretrained"):
        pretrained_run("no-such-model")


def _track_prediction(f: Forecaster, period_s: float):
    """A drone crossing a 640×512 frame (Anti-UAV410's) at 150 px/s, then slowing, one box a label."""
    for k in range(13):
        x = 200 + 150 * k * period_s - 40 * (k * period_s) ** 2
        f.update("d", k * period_s, (x, 250, x + 24, 268))
    return f.predict("d", [0.4, 0.8])


def _track_forecast(f: Forecaster, period_s: float) -> np.ndarray:
    return _track_prediction(f, period_s).boxes_xyxy_px


def test_from_pretrained_forecasts_and_abstains_at_another_rate():
    kalman = Forecaster.from_pretrained(NAME).row.kalman  # the CV filter the row corrects

    def cv():
        return Forecaster("cv", kalman, frame_size_px=(640, 512))

    at_25 = _track_forecast(Forecaster.from_pretrained(NAME, UNGATED), 1 / 25)
    at_30 = _track_forecast(Forecaster.from_pretrained(NAME, UNGATED), 1 / 30)
    assert np.isfinite(at_25).all()
    assert np.abs(at_25 - _track_forecast(cv(), 1 / 25)).max() > 1.0  # its own rate: the row forecasts (px)
    # FRED's rate: the CV filter's forecast (the row's float32 rollout against the filter's float64: < 0.01 px)
    np.testing.assert_allclose(at_30, _track_forecast(cv(), 1 / 30), atol=0.01)


def test_what_a_shipped_folder_cannot_do_is_a_one_line_error(capsys):
    assert main(["evaluate", NAME]) != 0
    assert "give --data" in capsys.readouterr().err
    assert main(["export", NAME]) != 0
    assert "give --out" in capsys.readouterr().err


def test_a_prediction_says_when_the_row_abstained():
    assert _track_prediction(Forecaster.from_pretrained(NAME, UNGATED), 1 / 25).method == "mlp"
    assert _track_prediction(Forecaster.from_pretrained(NAME, UNGATED), 1 / 30).method == \
        "cv (mlp: inputs outside its training range)"


@pytest.mark.parametrize("recordings", [[0, 132], [0], [132]])
def test_the_fred_row_trained_on_synthetic_fred_is_ahead_of_the_filter_on_real_fred(sample, tmp_path, recordings,
                                                                                    capsys):
    """Scored on the real FRED recordings (it never saw one), behind the outcome gate as a Forecaster runs
    it: at most 0.95× the CV filter's ADE_C on both recordings together and within +5 % on each alone, with
    an mIoU not below the filter's by more than 0.005; nowhere outside its training range."""
    import json

    from helpers import make_root

    root = make_root(tmp_path / "fred", sample, train=[], test=recordings)
    out = tmp_path / "scores.json"
    assert main(["evaluate", FRED_NAME, "--data", str(root), "--json", str(out)]) == 0
    got = json.loads(out.read_text())["0.8"]
    cv, gated = got["cv_kalman"], got["mlp_gated"]
    assert gated["ade_center_px"] <= (0.95 if len(recordings) == 2 else 1.05) * cv["ade_center_px"]
    assert gated["miou"] >= cv["miou"] - 0.005
    assert got["mlp"]["outside_training_range"] == 0.0 and 0 < got["mlp_gated"]["row_used"] < 1
    assert capsys.readouterr().err.count("the CV filter the rest\n") == 1  # no reason given: the row was used


def test_a_row_never_used_behind_the_gate_says_why(sample, tmp_path, capsys):
    """The Anti-UAV410 row (25 Hz) on a real FRED recording (30 Hz): it abstains on every window, so the
    gate never uses it, and evaluate's note says that this is why."""
    import json

    from helpers import make_root

    root = make_root(tmp_path / "fred", sample, train=[], test=[132])
    out = tmp_path / "scores.json"
    assert main(["evaluate", NAME, "--data", str(root), "--json", str(out)]) == 0
    got = json.loads(out.read_text())["0.8"]
    assert got["mlp"]["outside_training_range"] == 1.0 and got["mlp_gated"]["row_used"] == 0.0
    assert "forecast 0.0% of these windows, the CV filter the rest: the row abstained on every window" in \
        capsys.readouterr().err
