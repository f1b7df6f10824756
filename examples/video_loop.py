"""Embed the estimator in a stereo video loop and print frames per second.

    python examples/video_loop.py rgb.mp4 --calib endoscope_calibration.yaml --stacked vertical [--preset fast]
    python examples/video_loop.py left.avi right.avi --calib cam.yaml

Without a video at hand, ``--demo N`` writes a short side-by-side clip from the shipped sample pair and plays it.
"""
from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from rresm_infer import DepthEstimator, RRESMError, WarmStart, iter_stereo_video

SAMPLE = Path(__file__).resolve().parent / "sample"


def demo_video(frames: int, folder: Path) -> Path:
    """A side-by-side MJPG clip of the sample pair, shifted a little every frame so that frames differ."""
    left, right = cv2.imread(str(SAMPLE / "left.png")), cv2.imread(str(SAMPLE / "right.png"))
    path = folder / "demo.avi"
    h, w = left.shape[:2]
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 25, (2 * w, h))
    for i in range(frames):
        shift = np.float32([[1, 0, 0], [0, 1, i % 5]])  # vertical shift of both views keeps them rectified
        writer.write(np.hstack([cv2.warpAffine(v, shift, (w, h), borderMode=cv2.BORDER_REPLICATE) for v in (left, right)]))
    writer.release()
    return path


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("video", nargs="*", help="one stacked video, or a left and a right video")
    p.add_argument("--calib", default=None)
    p.add_argument("--stacked", choices=("vertical", "horizontal"), default=None)
    p.add_argument("--model", default=None, help="ONNX model (default: the installed one)")
    p.add_argument("--preset", choices=("fast", "balanced", "full"), default=None,
                   help="speed preset (default: the estimator's, balanced)")
    p.add_argument("--latency-ms", type=float, default=None, help="instead of --preset: a time budget per frame")
    p.add_argument("--warm-start", type=int, default=None, metavar="K",
                   help="the network on every K-th frame, its disparity refined on the frames between (docs/speed.md)")
    p.add_argument("--demo", type=int, default=0, metavar="N", help="play an N-frame clip made from the sample")
    args = p.parse_args()
    if not args.demo and len(args.video) not in (1, 2):
        print("video_loop: error: give one stacked video (with --stacked), a left and a right video, or --demo N",
              file=sys.stderr)
        return 2
    with tempfile.TemporaryDirectory() as tmp:
        if args.demo:
            sources, stacked, calib = [demo_video(args.demo, Path(tmp))], "horizontal", str(SAMPLE / "endoscope_calibration.yaml")
        else:
            sources, stacked, calib = args.video, args.stacked, args.calib
        try:
            estimator = DepthEstimator(args.model, calib, preset=args.preset, latency_ms=args.latency_ms)
            predict = estimator.predict if args.warm_start is None else WarmStart(estimator, args.warm_start).predict
            times = []
            for index, left, right in iter_stereo_video(*sources, stacked=stacked):
                t0 = time.perf_counter()
                result = predict(left, right)
                times.append(time.perf_counter() - t0)
                depth = result.depth
                median = float(np.nanmedian(depth)) if depth is not None and np.isfinite(depth).any() else float("nan")
                print(f"frame {index} ({result.source}): median depth {median:.1f} mm, {1 / times[-1]:.2f} fps",
                      flush=True)
        except RRESMError as e:
            print(f"video_loop: error: {e}", file=sys.stderr)
            return 2
    if len(times) > 1:
        steady = statistics.median(times[1:])  # the first frame builds the rectification maps
        print(f"{len(times)} frames, median {steady * 1000:.0f} ms per frame = {1 / steady:.2f} fps "
              f"({', '.join(estimator.providers)}; network {result.network_size[0]}x{result.network_size[1]})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
