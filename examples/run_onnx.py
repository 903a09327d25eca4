"""Run a model written by ``dronecast export --format onnx`` with ONNX Runtime and NumPy only.

    python examples/run_onnx.py MODEL.onnx [x1 y1 x2 y2 px of the last 13 boxes, 30 Hz, oldest first ...]

Without boxes it forecasts a drone moving right at 90 px/s. Prints the forecast corners and their
90 % intervals in px at each label period after the last box. CNN rows also need the 64×64 cutout
(``image``); this example feeds an empty one.
"""

import sys

import numpy as np
import onnxruntime

WIDTH, HEIGHT = 1280, 720  # FRED's sensor: the exported model's normalized units


def main() -> None:
    session = onnxruntime.InferenceSession(sys.argv[1])
    if len(sys.argv) > 2:
        xyxy = np.array(sys.argv[2:], dtype=np.float64).reshape(-1, 4)
    else:
        t = np.arange(13) / 30
        xyxy = np.stack([600 + 90 * t, 350 + 0 * t, 640 + 90 * t, 380 + 0 * t], 1)
    scale = np.array([WIDTH, HEIGHT, WIDTH, HEIGHT])
    boxes = np.concatenate([(xyxy[:, :2] + xyxy[:, 2:]) / 2, xyxy[:, 2:] - xyxy[:, :2]], 1) / scale
    feeds = {"history_boxes": boxes[None].astype(np.float32)}
    if any(i.name == "image" for i in session.get_inputs()):
        feeds["image"] = np.zeros((1, 3, 64, 64), np.float32)
    mean, std = (a[0].astype(np.float64) * scale for a in session.run(["boxes", "std"], feeds))
    for k, (m, s) in enumerate(zip(mean, std, strict=True), start=1):
        corners = np.concatenate([m[:2] - m[2:] / 2, m[:2] + m[2:] / 2])
        spread = 1.645 * np.sqrt(s[:2] ** 2 + s[2:] ** 2 / 4)  # x1 = cx - w/2: independent channels
        print(f"{k / 30:.3f} s: x1 y1 x2 y2 = " + " ".join(f"{c:.1f}" for c in corners)
              + f"  (90 %: ±{spread[0]:.1f} px in x, ±{spread[1]:.1f} px in y)")


if __name__ == "__main__":
    main()
