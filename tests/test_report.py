"""The reproduction report: claims checked against hand-made tables, the sign convention of the
relative tables, Figure 1's choice of examples, and the dataset label."""

from __future__ import annotations

import numpy as np

from dronecast.datasets.root import Root
from dronecast.pipeline.reproduce import distinct_examples
from dronecast.report.claims import claims_markdown, table1_claims, table2_claims, table3_claims, table4_claims
from dronecast.report.tables import relative_change, relative_markdown
from dronecast.windows import Windows


def _m(ade_c, ade_bb=None, miou=0.5):
    ade_bb = ade_c * 1.1 if ade_bb is None else ade_bb
    return {"ade_center_px": ade_c, "fde_center_px": 2 * ade_c, "ade_bb_px": ade_bb, "fde_bb_px": 2 * ade_bb,
            "miou": miou, "windows": 10}


def _verdicts(claims):
    return {c.text: c.holds for c in claims}


def test_table1_claims_follow_the_measured_order():
    table1 = {"0.8": {"cv_kalman": _m(40.0), "ca_kalman": _m(39.5), "last_four": _m(42.0, 60.0, 0.4),
                      "linear": _m(38.0), "mlp": _m(39.0), "cnn-cstr": _m(30.0)}}
    v = _verdicts(table1_claims(table1))
    assert v["the CA filter is only slightly better than the CV filter (ADE_C ratio 0.95–1; FRED: 0.99) (800 ms)"]
    table1["0.8"]["ca_kalman"] = _m(30.0)  # far better than CV: the synthetic world is too smooth, not FRED-like
    assert not _verdicts(table1_claims(table1))["the CA filter is only slightly better than the CV filter (ADE_C "
                                                "ratio 0.95–1; FRED: 0.99) (800 ms)"]
    table1["0.8"]["ca_kalman"] = _m(39.5)
    assert v["the linear residual improves on the CV filter (800 ms)"] is True
    assert v["the MLP residual improves on the linear one (800 ms)"] is False  # 39 > 38
    assert v["cnn-cstr improves on the MLP residual (800 ms)"] is True
    assert v["last-four has worse box ADE and mIoU than the CV filter (800 ms)"] is True
    assert not any("cnn-ef" in text for text in v)  # a row that was not run is not judged


def test_table2_to_4_claims():
    table2 = {"train": {"before": {"mean_abs_rho": 0.128, "mean_r2": 0.244},
                        "after": {"mean_abs_rho": 0.008, "mean_r2": 0.030}}}
    v = _verdicts(table2_claims(table2))
    assert v["decorrelation cuts mean |ρ| of the train split tenfold or more"] is True
    assert v["decorrelation cuts R² of the train split tenfold or more"] is False  # 0.244 / 0.030 ≈ 8
    table3 = {"0.4": {"cv_kalman": (_m(20.0), _m(19.0)), "mlp": (_m(16.0), _m(15.0)), "cnn-ef": (_m(14.0), _m(13.0))}}
    (claim,) = table3_claims(table3)
    assert claim.holds and "mlp +6.7 %" in claim.measured
    table3["0.4"]["cnn-ef"] = (_m(12.0), _m(13.0))
    assert not table3_claims(table3)[0].holds
    table4 = {"0.8": {("mlp", "canonical"): (_m(36.0), _m(34.0)), ("mlp", "decorrelated"): (_m(35.0), _m(36.0)),
                      ("cnn-cstr", "canonical"): (_m(30.0), _m(29.0)),
                      ("cnn-cstr", "decorrelated"): (_m(31.0), _m(30.0))}}
    v = _verdicts(table4_claims(table4))
    # one of two rows is worse with canonical training: not "mostly"
    assert v["on the decorrelated test, canonical-trained rows are mostly worse than decorrelated-trained ones "
             "(800 ms)"] is False
    assert v["on the decorrelated test, the event rows stay ahead of the box-only rows (canonical training, "
             "800 ms)"] is True
    assert v["box-only rows trained on canonical data do worse on the decorrelated test than on the canonical test "
             "(800 ms)"] is True  # mlp: 36 on the decorrelated test vs 34
    text = claims_markdown(table2_claims(table2), "synthetic FRED")
    assert text.startswith("Measured on synthetic FRED")
    assert "differ from the paper (1 of 2)" in text and "R² of the train split tenfold or more: not here" in text


def test_relative_tables_say_positive_is_worse_for_every_metric():
    reference = _m(10.0, 12.0, miou=0.50)
    worse = _m(11.0, 13.2, miou=0.45)  # 10 % more error, 10 % less IoU
    change = relative_change(worse, reference)
    assert abs(change["ade_center_px"] - 10.0) < 1e-9 and abs(change["ade_bb_px"] - 10.0) < 1e-9
    assert abs(change["miou"] - 10.0) < 1e-9  # a lower IoU is positive, like a higher error
    assert "0.450 (+10.0%)" in relative_markdown([("Mid (800 ms)", "Boxes+FS", worse, reference)])


def _windows(recording, track, anchor_s):
    n = len(recording)
    history_t = np.tile(np.arange(-12, 1) / 30, (n, 1))
    future_t = np.tile(np.arange(1, 25) / 30, (n, 1))
    return Windows(np.zeros((n, 13, 4)), history_t, np.zeros((n, 24, 4)), future_t, np.asarray(recording),
                   np.asarray(track), (np.asarray(anchor_s) * 1e6).astype(np.int64))


def test_figure_examples_come_from_distinct_tracks_first():
    w = _windows([0, 0, 0, 1, 1, 2], [1, 1, 2, 1, 1, 1], [1.0, 1.03, 5.0, 2.0, 9.0, 3.0])
    gain = np.array([9.0, 8.0, 1.0, 7.0, 6.0, 0.5])
    assert distinct_examples(w, gain) == [0, 3, 2, 5]  # best window of each of the four tracks


def test_figure_examples_on_one_track_do_not_overlap():
    anchors = [1.0, 1.03, 1.06, 2.5, 2.53, 4.0, 6.0]  # one track: spans of 1.2 s
    w = _windows([0] * 7, [1] * 7, anchors)
    gain = np.array([9.0, 8.9, 8.8, 5.0, 4.9, 3.0, 1.0])
    picked = distinct_examples(w, gain)
    assert picked == [0, 3, 5, 6]
    times = sorted(anchors[i] for i in picked)
    assert min(np.diff(times)) > 1.2


def test_a_root_says_what_it_holds(tmp_path):
    from helpers import synthetic_fred

    assert Root.open(tmp_path).name == "FRED"
    root = synthetic_fred(tmp_path / "s", recordings=2, duration_s=3.0, events=False)
    assert Root.open(root).name == "synthetic FRED"


def test_progress_estimates_training_left_per_row():
    from dronecast.pipeline.reproduce import ReproduceProgress

    bar = ReproduceProgress(False, [("linear", "l1"), ("linear", "l2"), ("cnn-ef", "c1"), ("cnn-ef", "c2"), ("mlp", "m1")])
    bar.trained("linear", "l1", 2.0)
    assert bar.left_s() == 4 * 2.0  # only linear seen: every other run is estimated at its time
    bar.trained("cnn-ef", "c1", 30.0)
    bar.trained("cnn-ef", "c1", None)  # a cached run again: counted once, no time
    assert bar.left_s() == 2.0 + 30.0 + 30.0  # l2 at linear's mean, c2 at cnn-ef's, m1 at the slowest


def test_the_checkpoint_table_names_what_epoch_0_is():
    from dronecast.report.tables import checkpoints_markdown

    def kept(epoch, untrained):
        return {"checkpoint": {"epoch": epoch, "epochs": 3, "train_eval_j": 1.0, "untrained": untrained}}

    results = {"0.8": {"cv_kalman": {}, "mlp": kept(0, "cv"), "lstm": kept(0, "last box"), "linear": kept(2, "cv")}}
    md = checkpoints_markdown(results)
    assert "| MLP→Acc | 0 of 3 (= CV) |" in md and "| Lin. Regr.→Acc | 2 of 3 |" in md
    assert "0 of 3 (holds the last box)" in md and "Tied with CV by construction: MLP→Acc at 800 ms" in md
    assert "Holding the last box (no epoch lowered train-eval J): LSTM (FRED's) at 800 ms" in md
