"""The numbers of FRED and of the paper's protocol, defined once (docs/protocol.md: Dataset, Windows, Metrics).

Everything else imports them; nothing here loads torch or numba.
"""

from __future__ import annotations

SENSOR_WIDTH_PX = 1280  # Prophesee EVK4 HD: the frame the labels, events and metrics are in
SENSOR_HEIGHT_PX = 720
LABEL_PERIOD_S = 0.033333  # one box per event frame, ~30 Hz
FRAME_PERIOD_US = 33_333  # event frames: one per label period
HISTORY_BOXES = 13  # boxes a forecast sees, the last one at the anchor time t0
HORIZONS_S = (0.4, 0.8)  # the paper's short and mid horizons: 12 and 24 future boxes
# the synthetic FRED `dronecast demo` writes: many short recordings rather than a few long ones, so that
# train-eval and test hold several flights each (on seed 0, 8 × 60 s: 16 of the 25 claims agreed; 16 × 30 s: 22)
DEMO_RECORDINGS = 16
DEMO_SECONDS = 30.0
# a synthetic FRED root (dronecast synth, dronecast.synth.write.SynthConfig): its default size, and how long a
# recording may be: one window's labels at least (37 at 30 Hz); at most an hour, since its flights are simulated
# in memory at once
SYNTH_RECORDINGS = 16
SYNTH_SECONDS = 60.0
SYNTH_MIN_SECONDS, SYNTH_MAX_SECONDS = 1.24, 3600.0
EVENT_INPUTS = ("cstr", "ef")  # the event cutouts dronecast prepare writes: CSTR and event frames
VIDEO_SUFFIXES = (".mp4", ".gif")  # the videos dronecast show writes: H.264 MP4 or GIF
COMPARE_CAP = 50_000  # windows per root that dronecast compare measures (whole recordings, a seeded order)
FUTURE_BOXES = round(max(HORIZONS_S) / LABEL_PERIOD_S)  # 24: the longer horizon at FRED's label rate
CSTR_WINDOW_S = 0.4  # trailing event window of the CSTR input
RUN_FILE = "run.json"  # a run folder's description (dronecast.residual.run names the others): what makes it one
# the paper's tuning objective J = FDE_C + 0.25·ADE_C − 100·mIoU (px): the filters are fitted on it, and a
# trained row's checkpoint is chosen on it (dronecast.metrics.accuracy.objective_j)
J_ADE_WEIGHT, J_IOU_WEIGHT = 0.25, 100.0
J_TEXT = f"FDE_C + {J_ADE_WEIGHT:g}*ADE_C - {J_IOU_WEIGHT:g}*mIoU (px)"  # as fit files and --help write it


def horizon_label(horizon_s: float) -> str:
    """The paper's name of a horizon: "Short (400 ms)" for the shorter of :data:`HORIZONS_S`, else "Mid"."""
    name = "Short" if float(horizon_s) <= min(HORIZONS_S) + 1e-9 else "Mid"
    return f"{name} ({round(float(horizon_s) * 1000)} ms)"
