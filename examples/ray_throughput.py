"""Pairs per second of a serial run and of ``rresm-infer --ray``, after start-up: the table of docs/ray.md.

    python examples/ray_throughput.py [--pairs 16] [--repeats 3] [--workers 2] [--presets balanced fast]

The input is the shipped sample pair (640 x 512, with its calibration) repeated ``--pairs`` times. The serial run
is the API in this process at onnxruntime's own thread count (model loading not counted, the first pair's warm-up
counted); the Ray run is the command with ``--workers`` x 1 thread, its rate taken from ``--json`` (``ray.pairs_per_s``:
pairs over the time after the workers were ready, so Ray's start-up, reported apart, is not counted either). Each
figure is the median of ``--repeats`` runs; a Markdown table goes to stdout.
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from rresm_infer import DepthEstimator
from rresm_infer.writers import write_outputs

SAMPLE = Path(__file__).parent / "sample"
CALIB = SAMPLE / "endoscope_calibration.yaml"


def make_pairs(folder: Path, count: int) -> tuple[Path, Path]:
    for side in ("left", "right"):
        (folder / side).mkdir(parents=True)
        for i in range(count):
            (folder / side / f"s{i:03d}.png").symlink_to((SAMPLE / f"{side}.png").resolve())
    return folder / "left", folder / "right"


def serial_rate(left: Path, right: Path, preset: str, out: Path) -> float:
    estimator = DepthEstimator(calibration=CALIB, preset=preset)
    lefts = sorted(left.iterdir())
    start = time.perf_counter()
    for path in lefts:
        result = estimator.predict(path, right / path.name)
        write_outputs(result, out, path.stem)
    return len(lefts) / (time.perf_counter() - start)


def ray_rate(left: Path, right: Path, preset: str, workers: int, out: Path) -> tuple[float, float]:
    done = subprocess.run([sys.executable, "-m", "rresm_infer", str(left), str(right), "--calib", str(CALIB),
                           "--preset", preset, "--ray", "--workers", str(workers), "--threads-per-worker", "1",
                           "--json", "-o", str(out)], capture_output=True, text=True, check=False)
    if done.returncode != 0:
        sys.exit(f"ray_throughput: the Ray run failed: {done.stderr.strip()}")
    ray = json.loads(done.stdout)["ray"]
    return ray["pairs_per_s"], ray["start_s"]


def cpu_name() -> str:
    try:
        lines = subprocess.run(["lscpu"], capture_output=True, text=True, check=True).stdout.splitlines()
        return next(line.split(":", 1)[1].strip() for line in lines if line.startswith("Model name"))
    except (OSError, subprocess.CalledProcessError, StopIteration):
        return "unknown CPU"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--pairs", type=int, default=16)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--presets", nargs="+", default=["balanced", "fast"])
    args = parser.parse_args()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        left, right = make_pairs(Path(tmp) / "in", args.pairs)
        for preset in args.presets:
            serial, ray, starts = [], [], []
            for i in range(args.repeats):
                serial.append(serial_rate(left, right, preset, Path(tmp) / f"serial_{preset}_{i}"))
                rate, start = ray_rate(left, right, preset, args.workers, Path(tmp) / f"ray_{preset}_{i}")
                ray.append(rate)
                starts.append(start)
            s, r = statistics.median(serial), statistics.median(ray)
            rows.append(f"| {preset} | {s:.3f} | {r:.3f} | {r / s:.2f}x | {statistics.median(starts):.1f} |")
            print(f"{preset}: serial {[round(v, 3) for v in serial]}, ray {[round(v, 3) for v in ray]}, "
                  f"start {starts}", file=sys.stderr)
    print(f"{args.pairs} pairs of 640 x 512, {cpu_name()}, {os.cpu_count()} CPUs, median of {args.repeats}\n")
    print(f"| preset | serial (pairs/s) | {args.workers} workers x 1 thread (pairs/s) | ratio | Ray start (s) |")
    print("| --- | --- | --- | --- | --- |")
    print("\n".join(rows))


if __name__ == "__main__":
    main()
