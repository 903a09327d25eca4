"""Run a model written by ``dronecast export --format onnx`` with ONNX Runtime and NumPy only.

    python examples/run_onnx.py MODEL.onnx [x1 y1 x2 y2 px of the last boxes, oldest first ...]

The sensor size, the label period and the number of history boxes come from ``MODEL.onnx.json``, which
``dronecast export`` writes beside the model. Without boxes it forecasts a drone moving right at
90 px/s from the sensor's centre. Prints the forecast corners and their 90 % intervals in px at each
label period after the last box. CNN rows also need the 64×64 cutout (``image``); this example feeds an
empty one. The graph is the learned row alone, without the Forecaster's outcome gate: it forecasts what
its training data taught it (the shipped Anti-UAV410 row, from a camera that pans to follow the drone,
brings this right-moving box back toward the centre by 0.8 s, with a ±80 px 90 % interval in x).
"""

import json
import sys
from pathlib import Path

import numpy as np
import onnxruntime


def main() -> None:
    model = Path(sys.argv[1])
    described = json.loads(model.with_name(model.name + ".json").read_text())
    if "sensor_px" not in described:
        sys.exit(f"{model}.json has no sensor_px: export the run again with this version of dronecast")
    width, height = described["sensor_px"]
    period_s, history = described["label_period_s"], described["history_boxes"]
    if len(sys.argv) > 2:
        xyxy = np.array(sys.argv[2:], dtype=np.float64).reshape(-1, 4)
        if len(xyxy) != history:
            sys.exit(f"the model reads the last {history} boxes, got {len(xyxy)}")
    else:
        t = np.arange(history) * period_s
        x0, y0 = width / 2 - 20 - 90 * t[-1], height / 2 - 15
        xyxy = np.stack([x0 + 90 * t, y0 + 0 * t, x0 + 40 + 90 * t, y0 + 30 + 0 * t], 1)
    scale = np.array([width, height, width, height], dtype=np.float64)
    boxes = np.concatenate([(xyxy[:, :2] + xyxy[:, 2:]) / 2, xyxy[:, 2:] - xyxy[:, :2]], 1) / scale
    session = onnxruntime.InferenceSession(str(model))
    feeds = {"history_boxes": boxes[None].astype(np.float32)}
    if any(i.name == "image" for i in session.get_inputs()):
        feeds["image"] = np.zeros((1, 3, 64, 64), np.float32)
    mean, std = (a[0].astype(np.float64) * scale for a in session.run(["boxes", "std"], feeds))
    for k, (m, s) in enumerate(zip(mean, std, strict=True), start=1):
        corners = np.concatenate([m[:2] - m[2:] / 2, m[:2] + m[2:] / 2])
        spread = 1.645 * np.sqrt(s[:2] ** 2 + s[2:] ** 2 / 4)  # x1 = cx - w/2: independent channels
        print(f"{k * period_s:.3f} s: x1 y1 x2 y2 = " + " ".join(f"{c:.1f}" for c in corners)
              + f"  (90 %: ±{spread[0]:.1f} px in x, ±{spread[1]:.1f} px in y)")


if __name__ == "__main__":
    main()
