"""GPU check for an RRESM ONNX model: CUDA EP with IO binding, TensorRT EP (fp16, engine cache), parity vs CPU.

    python examples/gpu_check.py MODEL.onnx [--size 1024x1280] [--repeats 20] [--trt-cache ./trt_cache]

NOT YET RUN ON A GPU: written on a CPU-only machine (no onnxruntime-gpu there). It exits with status 2 and a one-line
reason when no CUDA provider is available, so a CI job on a CPU runner fails loudly instead of timing the CPU.

What it does, and why:
  * CUDA EP with IO binding: inputs copied to the device once, the output bound to a device buffer, so the timed
    loop measures the network and not host<->device copies of 2 x 15 MB inputs per pair. Fixed-shape warm-up first:
    cuDNN picks its convolution algorithms per shape on the first runs (cudnn_conv_algo_search=EXHAUSTIVE).
  * Every timed run ends with synchronize_outputs(), so the time is the latency of a finished result; the copy of the
    output to the host stays outside the loop (done once, for parity). The paper's 23.38 ms had no synchronise.
  * TensorRT EP in fp16 with an engine cache: the first build of a 1280x1024 engine takes minutes, the cache makes
    later sessions start in seconds. Shapes are pinned by trt_profile_min/opt/max_shapes to the one size.
  * Parity: max and mean |disparity| difference against the CPU provider on the same pair (fp32 CUDA should agree to
    ~1e-3 px, fp16 TensorRT to ~0.1 px; larger is a failure to report, not to hide).
  * The SDK's own path last: DepthEstimator(providers="cuda" / "tensorrt") on a uint8 pair, per-pair wall time with
    its stage split (rectify, pre-process, inference incl. host<->device copies, depth): what a caller gets.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np


def _providers_or_exit() -> list[str]:
    try:
        import onnxruntime as ort
    except ImportError:
        sys.exit("gpu_check: onnxruntime is not installed")
    available = ort.get_available_providers()
    if "CUDAExecutionProvider" not in available:
        print(f"gpu_check: no CUDAExecutionProvider in this onnxruntime ({', '.join(available)}); install "
              "onnxruntime-gpu on a machine with an NVIDIA GPU. Nothing was measured.", file=sys.stderr)
        sys.exit(2)
    return available


def _pair(h: int, w: int) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(0)
    base = rng.random((1, 3, h, w + 16), dtype=np.float32)
    return {"left": np.ascontiguousarray(base[..., 16:]), "right": np.ascontiguousarray(base[..., :w])}


def _time_iobinding(session, feeds: dict[str, np.ndarray], repeats: int, warmup: int) -> tuple[list[float], np.ndarray]:
    """Per-run ms with device-resident inputs and output; returns the times and the output copied to the host."""
    import onnxruntime as ort

    binding = session.io_binding()
    for name, x in feeds.items():
        binding.bind_ortvalue_input(name, ort.OrtValue.ortvalue_from_numpy(x, "cuda", 0))
    binding.bind_output("disparity", "cuda", 0)
    for _ in range(warmup):
        session.run_with_iobinding(binding)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        session.run_with_iobinding(binding)
        binding.synchronize_outputs()
        times.append((time.perf_counter() - t0) * 1e3)
    return times, binding.copy_outputs_to_cpu()[0]


def _summary(name: str, times: list[float], out: np.ndarray, ref: np.ndarray) -> dict:
    diff = np.abs(out - ref)
    row = {"path": name, "median_ms": float(np.median(times)), "min_ms": float(min(times)), "max_ms": float(max(times)),
           "max_abs_diff_px": float(diff.max()), "mean_abs_diff_px": float(diff.mean())}
    print(f"{name:<22} median {row['median_ms']:8.2f} ms  [{row['min_ms']:.2f}-{row['max_ms']:.2f}]  "
          f"vs CPU: max {row['max_abs_diff_px']:.2e} px, mean {row['mean_abs_diff_px']:.2e} px")
    return row


def _sdk_rows(model: Path, h: int, w: int, repeats: int, warmup: int, providers: list[str], trt_cache: Path,
              available: list[str]) -> list[dict]:
    """The SDK pipeline end to end on an already-rectified uint8 pair (no calibration: rectification is skipped)."""
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    from rresm_infer import DepthEstimator

    pair = _pair(h, w)
    left, right = ((pair[k][0].transpose(1, 2, 0) * 255).astype(np.uint8) for k in ("left", "right"))
    ref = DepthEstimator(model, providers="cpu", alignment_check=False).predict(left, right).disparity
    rows = []
    for name in providers:
        if name == "tensorrt" and "TensorrtExecutionProvider" not in available:
            continue
        est = DepthEstimator(model, providers=name, alignment_check=False, trt_engine_cache_path=trt_cache,
                             warmup_size=(h, w))
        for _ in range(warmup):
            est.predict(left, right)
        times, stages = [], []
        for _ in range(repeats):
            t0 = time.perf_counter()
            result = est.predict(left, right)
            times.append((time.perf_counter() - t0) * 1e3)
            stages.append(dict(result.timings))
        rows.append(_summary(f"sdk-{name}", times, result.disparity, ref))
        print("    stages (median ms): " + ", ".join(
            f"{k} {np.median([s[k] for s in stages]):.2f}" for k in stages[0]))
    return rows


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("model", type=Path)
    p.add_argument("--size", default="1024x1280", help="HxW, multiples of the model's pad_multiple (default 1024x1280)")
    p.add_argument("--repeats", type=int, default=20)
    p.add_argument("--warmup", type=int, default=5)
    p.add_argument("--trt-cache", type=Path, default=Path("trt_cache"))
    p.add_argument("--no-trt", action="store_true", help="skip the TensorRT EP")
    args = p.parse_args(argv)
    available = _providers_or_exit()
    import onnxruntime as ort

    h, w = (int(v) for v in args.size.lower().split("x"))
    feeds = _pair(h, w)
    options = ort.SessionOptions()
    options.log_severity_level = 3
    cpu = ort.InferenceSession(str(args.model), options, providers=["CPUExecutionProvider"])
    ref = cpu.run(["disparity"], feeds)[0]

    rows = []
    cuda = ort.InferenceSession(str(args.model), options, providers=[
        ("CUDAExecutionProvider", {"device_id": 0, "cudnn_conv_algo_search": "EXHAUSTIVE", "arena_extend_strategy": "kSameAsRequested"}),
        "CPUExecutionProvider"])
    if cuda.get_providers()[0] != "CUDAExecutionProvider":
        print(f"gpu_check: CUDA session fell back to {cuda.get_providers()}", file=sys.stderr)
        return 2
    times, out = _time_iobinding(cuda, feeds, args.repeats, args.warmup)
    rows.append(_summary("cuda-fp32-iobinding", times, out, ref))

    if not args.no_trt and "TensorrtExecutionProvider" in available:
        args.trt_cache.mkdir(parents=True, exist_ok=True)
        shapes = f"left:1x3x{h}x{w},right:1x3x{h}x{w}"
        trt_options = {"device_id": 0, "trt_fp16_enable": True, "trt_engine_cache_enable": True,
                       "trt_engine_cache_path": str(args.trt_cache), "trt_timing_cache_enable": True,
                       "trt_profile_min_shapes": shapes, "trt_profile_opt_shapes": shapes, "trt_profile_max_shapes": shapes}
        t0 = time.perf_counter()
        trt = ort.InferenceSession(str(args.model), options, providers=[
            ("TensorrtExecutionProvider", trt_options), "CUDAExecutionProvider", "CPUExecutionProvider"])
        times, out = _time_iobinding(trt, feeds, args.repeats, args.warmup)
        print(f"tensorrt session + engine build/load + warm-up: {time.perf_counter() - t0:.1f} s")
        rows.append(_summary("tensorrt-fp16-iobinding", times, out, ref))
    elif not args.no_trt:
        print("gpu_check: TensorrtExecutionProvider not available, TensorRT row skipped", file=sys.stderr)

    rows += _sdk_rows(args.model, h, w, args.repeats, args.warmup, ["cuda"] + ([] if args.no_trt else ["tensorrt"]),
                      args.trt_cache, available)
    worst = max(r["max_abs_diff_px"] for r in rows if r["path"].startswith(("cuda", "sdk-cuda")))
    if worst > 1e-2:
        print(f"gpu_check: CUDA fp32 disagrees with the CPU by {worst:.3g} px (> 0.01): FAIL", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
