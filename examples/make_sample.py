"""Re-create the sample pair in examples/sample/ (rendered by the project's synthetic generator: redistributable).

    python examples/make_sample.py

A 512 x 640 rectified pair from a SCARED-like endoscope at half resolution (focal 517.5 px, baseline 4.1 mm), its
calibration (identity rotation, no distortion) and its exact ground-truth disparity (uint16 PNG, px x 256).
"""
import sys
from pathlib import Path

import cv2
import numpy as np

# The training package export/ is not installed (the wheel carries the runtime only): it sits at the checkout's root.
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from export.synthetic import render_pair  # noqa: E402
from rresm_infer.formats import write_uint16_png  # noqa: E402

SEED, HEIGHT, WIDTH, FOCAL, BASELINE = 20261213, 512, 640, 517.5, 4.1
OUT = Path(__file__).resolve().parent / "sample"


def main() -> None:
    pair = render_pair(SEED, HEIGHT, WIDTH, focal_px=FOCAL, baseline_mm=BASELINE)
    OUT.mkdir(exist_ok=True)
    cv2.imwrite(str(OUT / "left.png"), cv2.cvtColor(pair.left, cv2.COLOR_RGB2BGR))
    cv2.imwrite(str(OUT / "right.png"), cv2.cvtColor(pair.right, cv2.COLOR_RGB2BGR))
    write_uint16_png(OUT / "disparity_gt.png", pair.disparity_left)
    k = np.array([[FOCAL, 0, (WIDTH - 1) / 2], [0, FOCAL, (HEIGHT - 1) / 2], [0, 0, 1]])
    fs = cv2.FileStorage(str(OUT / "endoscope_calibration.yaml"), cv2.FILE_STORAGE_WRITE)
    for name, value in (("M1", k), ("D1", np.zeros((1, 5))), ("M2", k), ("D2", np.zeros((1, 5))),
                        ("R", np.eye(3)), ("T", np.array([[-BASELINE], [0.0], [0.0]]))):
        fs.write(name, value)
    fs.write("image_width", WIDTH)
    fs.write("image_height", HEIGHT)
    fs.release()
    print(f"wrote {OUT}: disparity {np.nanmin(pair.disparity_left):.1f}..{np.nanmax(pair.disparity_left):.1f} px")


if __name__ == "__main__":
    main()
