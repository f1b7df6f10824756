"""Warm start on a moving endoscope with exact ground truth: EPE and time per frame, network every frame vs warm.

    python examples/warm_start_sequence.py --frames 40 --size 640x512 --json out.json

Renders one scene (``export/synthetic_sequence.py``, the endoscopic look) seen by a rig that moves along its
baseline while the image pans, optionally cut to a second scene halfway (``--cut``), and runs every frame through
``DepthEstimator`` per preset (the network every frame) and through ``WarmStart`` for each K. EPE is over the
pixels the right camera sees. Times are the mean (and median) of the frames after the first two, the mean being what a
mix of network and warm frames costs, with the network-every-frame path of the same preset measured in the same
run: the ratios are what to read on a loaded machine.
"""
from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from export.synthetic_sequence import render_sequence  # noqa: E402
from rresm_infer import DepthEstimator  # noqa: E402
from rresm_infer.warm_start import DEFAULT_TRIGGER, WarmStart  # noqa: E402


def frames_of(args: argparse.Namespace) -> list:
    w, h = (int(v) for v in args.size.split("x"))
    focal = args.focal * w / 1280.0
    kw = dict(focal_px=focal, step_mm=args.step_mm, pan_px=(-args.pan_px, args.pan_px / 2.0))
    if not args.cut:
        return list(render_sequence(args.seed, args.frames, h, w, **kw))
    half = args.frames // 2
    return (list(render_sequence(args.seed, half, h, w, **kw))
            + list(render_sequence(args.cut_seed, args.frames - half, h, w, **kw)))


def epe(disparity: np.ndarray, pair) -> float:
    seen = ~pair.occlusion_left
    return float(np.mean(np.abs(disparity - pair.disparity_left)[seen]))


def run(predict, frames: list, warm: WarmStart | None = None) -> dict:
    errors, times, sources, ratios = [], [], [], []
    for pair in frames:
        start = time.perf_counter()
        result = predict(pair.left, pair.right)
        times.append((time.perf_counter() - start) * 1e3)
        errors.append(epe(result.disparity, pair))
        sources.append(result.source)
        ratios.append(None if warm is None else warm.last_ratio)
    steady = times[2:] if len(times) > 4 else times  # the first pairs pay onnxruntime's set-up
    return {"epe": errors, "ms": times, "sources": sources, "mean_epe": float(np.mean(errors)),
            "median_ms": statistics.median(steady), "mean_ms": statistics.fmean(steady),
            "network_passes": sources.count("network"), "confidence_ratios": ratios}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--frames", type=int, default=40)
    parser.add_argument("--size", default="640x512")
    parser.add_argument("--seed", type=int, default=3)
    parser.add_argument("--focal", type=float, default=1035.0, help="focal length (px) at 1280 px wide")
    parser.add_argument("--step-mm", type=float, default=0.05, help="the rig's motion per frame")
    parser.add_argument("--pan-px", type=float, default=2.0, help="x pan per frame (px at --size); y pans half")
    parser.add_argument("--cut", action="store_true", help="cut to another scene (--cut-seed) halfway")
    parser.add_argument("--cut-seed", type=int, default=11)
    parser.add_argument("--presets", default="balanced,fast")
    parser.add_argument("--every", default="2,4,8", help="K values, comma-separated")
    parser.add_argument("--trigger", type=float, default=DEFAULT_TRIGGER)
    parser.add_argument("--start-scale", type=float, default=None)
    parser.add_argument("--no-motion", action="store_true", help="warm frames do not follow the optical flow")
    parser.add_argument("--json", type=Path)
    args = parser.parse_args()

    frames = frames_of(args)
    rows = {}
    for preset in args.presets.split(","):
        est = DepthEstimator(preset=preset, color_order="RGB", focal_px=frames[0].focal_px,
                             baseline_mm=frames[0].baseline_mm)
        rows[f"{preset} network"] = run(est.predict, frames)
        plans = [(int(k), args.trigger) for k in args.every.split(",")] + [(int(args.every.split(",")[-1]), 0.0),
                                                                           (10 ** 6, args.trigger)]
        for every, trigger in plans:
            kw = {"motion": not args.no_motion}
            if args.start_scale is not None:
                kw["start_scale"] = args.start_scale
            warm = WarmStart(est, every, trigger=trigger, **kw)
            label = f"{preset} warm K={'inf' if every >= 10 ** 6 else every}" + ("" if trigger else " no trigger")
            rows[label] = {**run(warm.predict, frames, warm), "triggered": warm.triggered}
        base = rows[f"{preset} network"]
        for label, row in rows.items():
            if label.startswith(preset):
                row["time_ratio"] = row["mean_ms"] / base["mean_ms"]
                row["epe_ratio"] = row["mean_epe"] / base["mean_epe"]
                print(f"{label:32s} mean EPE {row['mean_epe']:.3f} px ({row['epe_ratio']:.3f}x)  "
                      f"mean {row['mean_ms']:.0f} ms ({row['time_ratio']:.2f}x), median {row['median_ms']:.0f}  "
                      f"network {row['network_passes']}/{len(frames)}  triggered {row.get('triggered', '-')}",
                      flush=True)
    if args.json:
        args.json.write_text(json.dumps({"args": vars(args) | {"json": str(args.json)}, "rows": rows}, indent=1))


if __name__ == "__main__":
    main()
