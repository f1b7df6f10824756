"""rresm-bench: per-pair latency by stage, peak memory, FLOPs and achieved GFLOP/s of every available CPU path.

    rresm-bench [--model M.onnx] [--previous OLD.onnx] [--checkpoint C.pt] [--int8 M.int8.onnx] [--quick] [--json out.json]

Paths (rows), each through the same SDK pipeline (rectify -> align rows -> pre-process -> inference -> depth):
  ort-fp32          the model on onnxruntime's CPU provider at the input's size (preset "full"), intra-op threads =
                    physical cores
  fast, balanced    the same model and provider through the coarse-to-fine presets (``rresm_infer.cascade``): the
                    network on a smaller copy of the pair, its disparity refined up to the input ("refine" column)
  ort-fp32:previous an earlier model on the same provider (only with --previous): a new model's cost against the
                    one it replaces, timed in the same rounds; its FLOPs are its own graph's
  ort-fp32-opt      the same weights after ``rresm_infer.tools.optimize``, only where that rewrites something: the export
                    applies it, so a current model has no such row (it is for graphs exported before)
  ort-int8          a model written by ``rresm_infer.tools.quantize`` (only with --int8; never chosen silently; several
                    --int8 files give one row each, ``ort-int8:<file stem>``)
  torch-fp32        PyTorch eager on the same weights (only where torch imports and the weights are known:
                    --checkpoint, or the random-weight graph this command exports itself when no model exists)
  ov-fp32, ov-bf16  the model through OpenVINO's CPU runtime in f32 and bf16 (``providers="openvino"`` and
                    ``"openvino-bf16"``; only where OpenVINO imports, bf16 only where the CPU supports it), from
                    ``<model stem>_openvino.onnx`` (the same weights exported --plain) where that file exists
  balanced-int8, fast-int8
                    the presets with their network in each --int8 file (``balanced-int8:<file stem>`` for several)
  ov-int8           each --int8 file through OpenVINO (``providers="openvino"`` with that file as the model)
  balanced-ov-bf16, fast-ov-bf16
                    the presets with their network on OpenVINO bf16 (only where ov-bf16 runs)
  sgbm              OpenCV StereoSGBM 3-way, 192 disparities (classical reference; no network pre-processing)

Method: all rows of one size are built first and warmed up, then timed round-robin (the starting row rotates each
round), so that drift from other load on a shared machine hits every row alike; the numpy 2048^2 sgemm GFLOP/s
is measured once per round in the same loop, so "fraction of matmul" compares like with like. Peak resident
memory comes from a fresh subprocess per row and size (VmHWM, i.e. peak RSS, after building and one pair), so rows do not
inherit each other's allocations. FLOPs: 2 x multiply-adds of Conv/ConvTranspose/MatMul/Gemm counted on the ONNX
graph at the padded size (``rresm_infer.tools.flops``).
"""
from __future__ import annotations

import json
import os
import platform
import resource
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path

import click
import cv2
import numpy as np

from . import require_export, require_onnx

# "align": the rectified rows' check and re-alignment (the estimator's "alignment" and "rows"); "refine": the
# coarse-to-fine levels above the network (its "refine_<w>x<h>", "snap" and "upsample")
STAGES = ("rectify", "align", "preprocess", "inference", "refine", "depth", "other")
FULL_SIZES = ((512, 640), (1024, 1280))  # (height, width)
QUICK_SIZES = ((256, 320),)
MATMUL_N = 2048
PREVIOUS_ROW = "ort-fp32:previous"


@dataclass(frozen=True)
class RowSpec:
    """Everything a (sub)process needs to rebuild one row: plain data, so it crosses a process boundary as JSON."""

    name: str
    kind: str  # "onnx" | "openvino" | "openvino-bf16" | "torch" | "sgbm"
    model: str | None = None  # ONNX file (onnx rows; torch rows use it for the graph contract)
    checkpoint: str | None = None  # torch rows: .pt with {config, state_dict}
    threads: int = 1
    own_flops: bool = False  # another network (--previous), not the model in another precision or op order
    preset: str = "full"  # the estimator's speed preset (rresm_infer.cascade.PRESETS)


# ---------------------------------------------------------------------------------------------------- machine


def physical_cores() -> int:
    """Physical cores (hyper-threads share one core's FMA units, so more threads than cores only add contention)."""
    try:
        pairs = set()
        for cpu in Path("/sys/devices/system/cpu").glob("cpu[0-9]*/topology"):
            pairs.add(((cpu / "physical_package_id").read_text().strip(), (cpu / "core_id").read_text().strip()))
        if pairs:
            return len(pairs)
    except OSError:
        pass
    return os.cpu_count() or 1


def machine_info() -> dict:
    import onnxruntime as ort

    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    flags = ""
    try:
        flags = next(l for l in Path("/proc/cpuinfo").read_text().splitlines() if l.startswith("flags"))
    except (OSError, StopIteration):
        pass
    info = {
        "cpu": cpu, "logical_cpus": os.cpu_count(), "physical_cores": physical_cores(),
        "isa": [f for f in ("avx2", "avx512f", "avx512_vnni", "avx512_bf16", "amx_bf16", "amx_int8") if f" {f}" in flags],
        "platform": platform.platform(), "python": platform.python_version(), "numpy": np.__version__,
        "onnxruntime": ort.__version__, "opencv": cv2.__version__, "torch": _torch_version(),
        "openvino": _openvino_version(),
    }
    try:
        info["load_average"] = list(os.getloadavg())
    except OSError:
        pass
    return info


def _openvino_version() -> str | None:
    try:
        import openvino
    except ImportError:
        return None
    return str(openvino.__version__)


def _torch_version() -> str | None:
    try:
        import torch

        return str(torch.__version__)
    except ImportError:
        return None


def matmul_gflops(n: int = MATMUL_N) -> float:
    """One fp32 n x n x n sgemm through numpy's BLAS, in GFLOP/s (the machine's practical fp32 peak)."""
    rng = np.random.default_rng(0)
    a, b = rng.random((n, n), dtype=np.float32), rng.random((n, n), dtype=np.float32)
    a @ b  # first call pays for thread start-up and page faults
    t0 = time.perf_counter()
    a @ b
    return 2 * n**3 / (time.perf_counter() - t0) / 1e9


# ---------------------------------------------------------------------------------------------------- inputs


# SCARED dataset 1 keyframe 1 as recorded (1280 x 1024) and its calibration, where the data folder is beside the
# checkout: tissue for SGBM's content-dependent time, and a pair its own calibration rectifies.
_SCARED = Path(__file__).resolve().parents[3] / "shared" / "data" / "scared_d1k1_raw_rectified"
_SCARED_CALIBRATION = "endoscope_calibration_RECONSTRUCTED.yaml"
_SCARED_SIZE = (1280, 1024)


def _scared_views() -> tuple[Path, Path] | None:
    """SCARED's left and right frame files, where they and the calibration are all present."""
    views = tuple(_SCARED / "raw" / f"{s}_Image.png" for s in ("Left", "Right"))
    present = all(v.is_file() for v in views) and (_SCARED / _SCARED_CALIBRATION).is_file()
    return views if present else None  # type: ignore[return-value]


def bench_calibration(width: int, height: int):
    """SCARED's calibration scaled to this size where its frames are the pair (:func:`bench_pair`); else a plausible
    stereo endoscope (f = 0.8 w, 4.2 mm baseline, slight distortion)."""
    from dataclasses import replace

    from ..calibration import StereoCalibration, read_calibration

    if _scared_views() is not None:
        scared = read_calibration(_SCARED / _SCARED_CALIBRATION)
        # Pixel centres scale about (-0.5, -0.5): x' = (x + 0.5) s - 0.5.
        sx, sy = width / _SCARED_SIZE[0], height / _SCARED_SIZE[1]
        to_size = np.array([[sx, 0, 0.5 * sx - 0.5], [0, sy, 0.5 * sy - 0.5], [0, 0, 1]])
        return replace(scared, K1=to_size @ scared.K1, K2=to_size @ scared.K2, image_size=(width, height),
                       source="benchmark (SCARED d1k1, scaled)")
    f = 0.8 * width
    K = np.array([[f, 0, (width - 1) / 2], [0, f, (height - 1) / 2], [0, 0, 1]])
    R, _ = cv2.Rodrigues(np.array([0.002, -0.003, 0.001]))
    return StereoCalibration(
        K1=K, D1=np.array([-0.05, 0.01, 0, 0, 0]), K2=K.copy(), D2=np.array([-0.04, 0.01, 0, 0, 0]),
        R=R, T=np.array([-4.2, 0.02, 0.01]), image_size=(width, height), source="benchmark",
    )


def bench_pair(width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
    """BGR uint8 pair: SCARED's raw ds1 kf1 frames resized when ../shared/data is there, else a shifted texture.

    Network latency does not depend on content; SGBM's does a little, so real tissue is used where available.
    """
    views = _scared_views()
    frames = [cv2.imread(str(v)) for v in views] if views is not None else []
    if frames and all(f is not None for f in frames):
        return tuple(cv2.resize(f, (width, height), interpolation=cv2.INTER_AREA) for f in frames)  # type: ignore
    rng = np.random.default_rng(0)
    tex = cv2.GaussianBlur(rng.integers(0, 255, (height, width + 32, 3), dtype=np.uint8), (5, 5), 0)
    # The right view sees the scene 16 px further left: right(x) = left(x + 16), a disparity of 16 px.
    return np.ascontiguousarray(tex[:, :width]), np.ascontiguousarray(tex[:, 16 : 16 + width])


# ---------------------------------------------------------------------------------------------------- paths


class _TorchSession:
    """Stands in for StereoSession inside DepthEstimator: the same run() contract, computed by PyTorch eager."""

    def __init__(self, checkpoint: str, like, threads: int) -> None:
        import torch

        from export.train import build_model, load_checkpoint  # repo-only: torch rows need the training code

        torch.set_num_threads(threads)
        self._torch = torch
        self._model = build_model(load_checkpoint(checkpoint)).eval()
        self.pad_multiple, self.max_disparity = like.pad_multiple, like.max_disparity
        self.providers = (f"torch-{torch.__version__}-cpu",)

    def run(self, left: np.ndarray, right: np.ndarray) -> np.ndarray:
        with self._torch.inference_mode():
            return self._model(self._torch.from_numpy(left), self._torch.from_numpy(right)).numpy()


def build_path(spec: RowSpec, width: int, height: int) -> Callable[[np.ndarray, np.ndarray], dict[str, float]]:
    """A callable pair -> {stage: ms} (stages of STAGES, "other" excluded; the caller measures the total)."""
    calibration = bench_calibration(width, height)
    if spec.kind == "sgbm":
        return _sgbm_path(calibration, width, height)
    from ..estimator import DepthEstimator

    providers = spec.kind if spec.kind.startswith("openvino") else "cpu"
    # The sizes asked for are what the network runs at: no enlarging of small ones (the model's min_network_side).
    est = DepthEstimator(spec.model, calibration, providers=providers, intra_op_threads=spec.threads, min_network_side=0,
                         preset=spec.preset)
    if spec.kind == "torch":
        # DepthEstimator has no session argument; swapping its session keeps every other stage the SDK's own.
        est.session = _TorchSession(str(spec.checkpoint), est.session, spec.threads)  # type: ignore[assignment]

    def run(left: np.ndarray, right: np.ndarray) -> dict[str, float]:
        stages = dict(est.predict(left, right).timings)
        stages["align"] = stages.pop("alignment", 0.0) + stages.pop("rows", 0.0)
        refine = [k for k in stages if k.startswith("refine_") or k in ("snap", "upsample")]
        stages["refine"] = sum(stages.pop(k) for k in refine)
        return stages

    return run


def _sgbm_path(calibration, width: int, height: int) -> Callable[[np.ndarray, np.ndarray], dict[str, float]]:
    from ..evaluation.baseline import SGBMConfig, sgbm_disparity
    from ..depth import depth_from_disparity, valid_disparity
    from ..rectification import StereoRectifier

    rect = StereoRectifier(calibration, (width, height))
    config = SGBMConfig(num_disparities=192)

    def run(left: np.ndarray, right: np.ndarray) -> dict[str, float]:
        t0 = time.perf_counter()
        left_r, right_r = rect.rectify(left, right)
        t1 = time.perf_counter()
        disparity = sgbm_disparity(left_r, right_r, config)
        t2 = time.perf_counter()
        valid = valid_disparity(disparity, config.num_disparities, rect.valid_left())
        depth_from_disparity(disparity, rect.focal_px, rect.baseline_mm, valid)
        t3 = time.perf_counter()
        return {"rectify": (t1 - t0) * 1e3, "align": 0.0, "preprocess": 0.0, "inference": (t2 - t1) * 1e3,
                "refine": 0.0, "depth": (t3 - t2) * 1e3}

    return run


def _network_hw(spec: RowSpec, height: int, width: int) -> tuple[int, int]:
    """(height, width) the network of a preset row runs at for input pairs of that size."""
    from ..cascade import PRESETS, budget_size

    w, h = budget_size((width, height), PRESETS[spec.preset].network_pixels)
    return h, w


def timed(path: Callable[[np.ndarray, np.ndarray], dict[str, float]], left: np.ndarray, right: np.ndarray) -> dict[str, float]:
    """One pair: the path's stage times plus "other" (what the pipeline spends outside them) and "total"."""
    t0 = time.perf_counter()
    stages = path(left, right)
    total = (time.perf_counter() - t0) * 1e3
    out = {s: float(stages.get(s, 0.0)) for s in STAGES if s != "other"}
    out["other"] = max(0.0, total - sum(out.values()))
    out["total"] = total
    return out


# ---------------------------------------------------------------------------------------------------- memory


def peak_memory_mb(spec: RowSpec, width: int, height: int) -> float | None:
    """Peak RSS (MB) of a fresh process that builds the row, warms it up and runs one pair; None if it failed."""
    cmd = [sys.executable, "-m", "rresm_infer.tools.benchmark", "--probe", json.dumps(asdict(spec)), f"{height}x{width}"]
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, [str(Path(__file__).resolve().parents[2]), os.environ.get("PYTHONPATH")]))}
    try:
        done = subprocess.run(cmd, capture_output=True, text=True, timeout=1800, env=env, check=True)
        return float(json.loads(done.stdout.strip().splitlines()[-1])["peak_rss_mb"])
    except subprocess.CalledProcessError as e:
        print(f"memory probe for {spec.name} failed: {(e.stderr or '').strip().splitlines()[-1:]}", file=sys.stderr)
    except (subprocess.SubprocessError, ValueError, KeyError, IndexError) as e:
        print(f"memory probe for {spec.name} failed: {e}", file=sys.stderr)
    return None


def _probe(spec_json: str, size: str) -> None:
    spec = RowSpec(**json.loads(spec_json))
    h, w = (int(v) for v in size.split("x"))
    left, right = bench_pair(w, h)
    timed(build_path(spec, w, h), left, right)
    print(json.dumps({"peak_rss_mb": _peak_rss_mb()}))


def _peak_rss_mb() -> float:
    """This process's peak resident set, MB.

    VmHWM first: ru_maxrss survives execve on Linux, so a child forked from a big benchmark process would report
    the parent's peak, not its own. ru_maxrss (KiB on Linux, bytes on macOS) where /proc is absent.
    """
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024
    except OSError:
        pass
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return peak / 2**20 if sys.platform == "darwin" else peak / 1024


# ---------------------------------------------------------------------------------------------------- statistics


def summary(values: list[float]) -> dict[str, float]:
    a = np.asarray(values, dtype=np.float64)
    q1, med, q3 = np.percentile(a, [25, 50, 75])
    return {"median": float(med), "q1": float(q1), "q3": float(q3), "min": float(a.min()), "max": float(a.max()), "n": int(a.size)}


# ---------------------------------------------------------------------------------------------------- rows


def available_rows(model: Path, checkpoint: Path | None, int8: tuple[Path, ...], workdir: Path,
                   threads: int, previous: Path | None = None) -> list[RowSpec]:
    from .optimize import optimize_file

    rows = [RowSpec("ort-fp32", "onnx", str(model), threads=threads)]
    if previous is not None:
        rows.append(RowSpec(PREVIOUS_ROW, "onnx", str(previous), threads=threads, own_flops=True))
    rows += [RowSpec(name, "onnx", str(model), threads=threads, preset=name) for name in ("balanced", "fast")]
    subpixel = workdir / f"{model.stem}.opt.onnx"
    if optimize_file(model, subpixel):
        rows.append(RowSpec("ort-fp32-opt", "onnx", str(subpixel), threads=threads))
    for path in int8:  # several int8 variants (e.g. with more layers kept float) each get their own row
        name = "ort-int8" if len(int8) == 1 else f"ort-int8:{path.stem}"
        rows.append(RowSpec(name, "onnx", str(path), threads=threads))
        rows += [RowSpec(f"{preset}-{name.removeprefix('ort-')}", "onnx", str(path), threads=threads, preset=preset)
                 for preset in ("balanced", "fast")]
    # OpenVINO runs the graph exported for it (export_onnx --plain, <stem>_openvino.onnx) where one lies beside.
    ov_model = model.with_name(f"{model.stem}_openvino.onnx")
    for kind, name in openvino_rows():
        rows.append(RowSpec(name, kind, str(ov_model if ov_model.is_file() else model), threads=threads))
        if kind == "openvino":  # OpenVINO runs the QDQ files too (its own int8 kernels, f32 between them)
            rows += [RowSpec("ov-int8" if len(int8) == 1 else f"ov-int8:{path.stem}", kind, str(path),
                             threads=threads) for path in int8]
    rows += [RowSpec(name, kind, str(model), threads=threads, preset=preset) for kind, name, preset in
             openvino_preset_rows()]
    if checkpoint is not None and _torch_version() is not None:
        rows.append(RowSpec("torch-fp32", "torch", str(model), str(checkpoint), threads=threads))
    rows.append(RowSpec("sgbm", "sgbm"))
    return rows


def openvino_preset_rows() -> list[tuple[str, str, str]]:
    """(provider, row name, preset) of the presets with their network on OpenVINO bf16, where this machine runs
    bf16: the network is most of a preset's time, and bf16 its fastest CPU path."""
    return [(kind, f"{preset}-{name}", preset) for kind, name in openvino_rows() if kind == "openvino-bf16"
            for preset in ("balanced", "fast")]


def openvino_rows() -> list[tuple[str, str]]:
    """(provider, row name) of the OpenVINO paths this machine can run: none without OpenVINO, no bf16 without
    the CPU's bf16 support."""
    try:
        import openvino
    except ImportError:
        return []
    rows = [("openvino", "ov-fp32")]
    if "BF16" in openvino.Core().get_property("CPU", "OPTIMIZATION_CAPABILITIES"):
        rows.append(("openvino-bf16", "ov-bf16"))
    return rows


def random_weight_model(config: str, workdir: Path) -> tuple[Path, Path]:
    """Export a seeded random-weight graph of ``config`` (needs torch and the repo's export package)."""
    import torch

    from export.config import get_config
    from export.export_onnx import export_model
    from export.rresm import RRESM

    torch.manual_seed(0)
    model = RRESM(get_config(config)).eval()
    ckpt, onnx_path = workdir / f"{config}.random.pt", workdir / f"{config}.random.onnx"
    torch.save({"config": model.config.to_dict(), "state_dict": model.state_dict()}, ckpt)
    meta = {"model_name": "RRESM", "model_version": "random", "config": config, "max_disparity": str(model.config.max_disparity),
            "pad_multiple": str(model.config.pad_multiple), "input_color_order": "RGB", "input_range": "0..1",
            "training_data": "none (random weights)"}
    export_model(model, onnx_path, meta)
    return onnx_path, ckpt


def graph_flops(model: str, height: int, width: int) -> float:
    """FLOPs of one pair through ``model`` at the size the estimator feeds it (padded to its pad_multiple)."""
    import onnx

    from .flops import count_flops

    props = {p.key: p.value for p in onnx.load(model, load_external_data=False).metadata_props}
    m = int(props.get("pad_multiple", "1"))
    return count_flops(model, -(-height // m) * m, -(-width // m) * m)["total"]


def run_benchmark(
    rows: list[RowSpec], sizes: tuple[tuple[int, int], ...], repeats: int, warmup: int, memory: bool,
    log: Callable[[str], None] = lambda s: None,
) -> dict:
    results, matmul = [], []
    for h, w in sizes:
        left, right = bench_pair(w, h)
        paths = {}
        for spec in rows:
            log(f"{h}x{w}: building {spec.name}")
            paths[spec.name] = build_path(spec, w, h)
            for _ in range(warmup):
                timed(paths[spec.name], left, right)
        samples: dict[str, list[dict[str, float]]] = {s.name: [] for s in rows}
        names = list(paths)
        for r in range(repeats):
            for name in names[r % len(names):] + names[: r % len(names)]:
                samples[name].append(timed(paths[name], left, right))
            matmul.append(matmul_gflops())
            log(f"{h}x{w}: round {r + 1}/{repeats}")
        del paths
        # One count for every network row: the exported graph's, at the size the estimator feeds it (padded to the
        # model's own pad_multiple). The rewrites and int8 compute the same network in another order or precision;
        # counting their own graphs (padded tap convs, zero-padded fused sub-kernels) would credit them with work
        # they add, not with speed.
        model_flops = graph_flops(next(s.model for s in rows if s.kind == "onnx" and s.model), h, w)
        for spec in rows:
            stats = {k: summary([s[k] for s in samples[spec.name]]) for k in (*STAGES, "total")}
            flops = (None if spec.kind == "sgbm" else graph_flops(spec.model, h, w) if spec.own_flops
                     else graph_flops(spec.model, *_network_hw(spec, h, w)) if spec.preset != "full" else model_flops)
            row = {"size": [h, w], "path": spec.name, "stages_ms": {k: stats[k] for k in STAGES}, "total_ms": stats["total"],
                   "flops": flops, "gflops_per_s": flops / stats["inference"]["median"] / 1e6 if flops else None,
                   "peak_rss_mb": peak_memory_mb(spec, w, h) if memory else None}
            results.append(row)
    mm = summary(matmul)
    for row in results:
        base = next(r for r in results if r["size"] == row["size"] and r["path"] == rows[0].name)
        row["speedup_vs_" + rows[0].name] = base["total_ms"]["median"] / row["total_ms"]["median"]
        row["inference_speedup_vs_" + rows[0].name] = base["stages_ms"]["inference"]["median"] / row["stages_ms"]["inference"]["median"]
        row["fraction_of_matmul"] = row["gflops_per_s"] / mm["median"] if row["gflops_per_s"] else None
        pre_post = sum(row["stages_ms"][k]["median"] for k in ("rectify", "align", "preprocess", "refine", "depth",
                                                               "other"))
        row["pre_post_fraction"] = pre_post / row["total_ms"]["median"]
    return {"matmul_gflops": mm, "results": results}


# The shared real frames with GT that every accuracy column reads, where ../shared/data is beside the checkout.
ACCURACY_FRAMES = ("middlebury2014_teddy_H", "middlebury2003_cones_pandora", "kitti2015_000005_10",
                   "middlebury2014_motorcycle_Q")
# The rows whose error is measured beside their time: every speed of the fp32 model, and the classical reference.
ACCURACY_ROWS = ("ort-fp32", "balanced", "fast", "sgbm")


def default_accuracy_data() -> tuple[Path, ...]:
    shared = _SCARED.parent
    return tuple(shared / name for name in ACCURACY_FRAMES if (shared / name).is_dir())


def accuracy(rows: list[RowSpec], data: tuple[Path, ...], log: Callable[[str], None] = lambda s: None) -> dict:
    """EPE (px) of each row of ACCURACY_ROWS on every pair of ``data`` (rresm-eval's disparity sets), at input
    scale 1: {row: {pair: epe}, ...} with the mean over each folder's pairs as ``<folder>`` where it holds several.
    SGBM is rresm-eval's ``sgbm_filled`` (holes filled, so that both answer every pixel)."""
    from ..evaluation.evaluate import evaluate_pairs, load_sample, model_predictor, select_pairs, sgbm_predictors

    predictors = {}
    for spec in rows:
        if spec.name in ACCURACY_ROWS and spec.kind == "onnx":
            predictors[spec.name] = model_predictor(Path(spec.model), "cpu", preset=spec.preset)  # type: ignore[arg-type]
        elif spec.name == "sgbm":
            predictors["sgbm"] = sgbm_predictors()["sgbm_filled"]
    out: dict[str, dict[str, float]] = {name: {} for name in predictors}
    for folder in data:
        pairs = select_pairs(folder)
        log(f"accuracy: {folder.name} ({len(pairs)} pairs)")
        scored = evaluate_pairs((load_sample(p) for p in pairs), predictors)
        for name in predictors:
            epes = [float(r["epe"]) for r in scored if r["method"] == name]
            key = folder.name if len(epes) > 1 else str(next(r["pair"] for r in scored if r["method"] == name))
            out[name][key] = float(np.mean(epes))
    return out


def format_accuracy(table: dict) -> str:
    names = list(table)
    sets = list(table[names[0]]) if names else []
    head = f"{'EPE px (scale 1)':<34}" + "".join(f"{n:>10}" for n in names)
    lines = [head, "-" * len(head)]
    for s in sets:
        lines.append(f"{s[:34]:<34}" + "".join(f"{table[n][s]:10.3f}" for n in names))
    return "\n".join(lines)


def format_table(report: dict) -> str:
    base = report["settings"]["baseline"]
    head = (f"{'size':>10} {'path':<18} {'total ms':>15} {'rectify':>8} {'align':>6} {'pre':>7} {'infer':>9}"
            f" {'refine':>7} {'depth':>7}"
            f" {'other':>6}"
            f" {'x base':>6} {'GFLOP':>7} {'GFLOP/s':>8} {'%mm':>5} {'peak MB':>8}")
    lines = [head, "-" * len(head)]
    for r in report["results"]:
        s, t = r["stages_ms"], r["total_ms"]
        fl = f"{r['flops'] / 1e9:7.1f}" if r["flops"] else f"{'-':>7}"
        gs = f"{r['gflops_per_s']:8.1f}" if r["gflops_per_s"] else f"{'-':>8}"
        fr = f"{100 * r['fraction_of_matmul']:4.0f}%" if r["fraction_of_matmul"] else f"{'-':>5}"
        mem = f"{r['peak_rss_mb']:8.0f}" if r["peak_rss_mb"] else f"{'-':>8}"
        lines.append(
            f"{r['size'][0]:>4}x{r['size'][1]:<5} {r['path']:<18} {t['median']:7.1f} [{t['min']:.0f}-{t['max']:.0f}]".ljust(45)
            + f" {s['rectify']['median']:8.1f} {s['align']['median']:6.1f} {s['preprocess']['median']:7.1f}"
            f" {s['inference']['median']:9.1f} {s['refine']['median']:7.1f}"
            f" {s['depth']['median']:7.1f} {s['other']['median']:6.1f} {r['speedup_vs_' + base]:6.2f} {fl} {gs} {fr} {mem}"
        )
    for r in report["results"]:
        if r["path"] == PREVIOUS_ROW:
            lines.append(f"{r['size'][0]}x{r['size'][1]}: the model takes {r['speedup_vs_' + base]:.3f}x the previous "
                         f"model's time per pair ({report['settings']['previous_model']})")
    mm = report["matmul_gflops"]
    lines.append(f"numpy fp32 sgemm {MATMUL_N}^3: {mm['median']:.0f} GFLOP/s median [{mm['min']:.0f}-{mm['max']:.0f}], "
                 f"{report['machine']['cpu']}, {report['machine']['physical_cores']} physical cores")
    return "\n".join(lines)


def _checkout_or_usage_error(feature: str) -> None:
    try:
        require_export(feature, "benchmark")
    except ModuleNotFoundError as e:
        raise click.UsageError(str(e)) from None


def _size(text: str) -> tuple[tuple[int, int], ...]:
    try:
        return tuple(tuple(int(v) for v in s.lower().split("x")) for s in text.split(","))  # type: ignore[misc]
    except ValueError:
        raise click.BadParameter(f"sizes are HxW[,HxW...], got {text!r}") from None


# click re-wraps every paragraph of a help text; "\b" before one keeps its lines (the usage and the row table).
_HELP = __doc__.replace("\n    rresm-bench [", "\n\b\n    rresm-bench [").replace("\nPaths (rows)", "\n\b\nPaths (rows)")


@click.command(context_settings={"help_option_names": ["-h", "--help"]}, help=_HELP)
@click.version_option(package_name="rresm-infer", prog_name="rresm-bench")
@click.option("--model", type=click.Path(exists=True, dir_okay=False, path_type=Path),
              help="ONNX model (default: the installed default model, else a random-weight --config graph).")
@click.option("--previous", type=click.Path(exists=True, dir_okay=False, path_type=Path),
              help="An earlier ONNX model to time beside --model in the same rounds (row ort-fp32:previous).")
@click.option("--checkpoint", type=click.Path(exists=True, dir_okay=False, path_type=Path),
              help="The .pt the model was exported from: enables the torch-fp32 row.")
@click.option("--int8", "int8", type=click.Path(exists=True, dir_okay=False, path_type=Path), multiple=True,
              help="An int8 model from rresm_infer.tools.quantize: adds the ort-int8 row (repeatable: one row per file, "
                   "named after it).")
@click.option("--config", default="rresm_small", show_default=True, help="Config of the random-weight graph.")
@click.option("--sizes", callback=lambda c, p, v: _size(v) if v else None, help="HxW[,HxW...] (default 512x640,1024x1280).")
@click.option("--repeats", type=int, default=None, help="Timed pairs per row and size (default 7, quick 3).")
@click.option("--warmup", type=int, default=1, show_default=True, help="Untimed pairs per row after the warm-up run.")
@click.option("--threads", type=int, default=None, help="Intra-op threads (default: physical cores).")
@click.option("--no-memory", is_flag=True, help="Skip the per-row subprocesses that measure peak memory.")
@click.option("--quick", is_flag=True, help="CI-sized: 256x320 only, 3 repeats.")
@click.option("--json", "json_path", type=click.Path(dir_okay=False, path_type=Path), default=Path("benchmark.json"),
              show_default=True)
@click.option("--accuracy", "accuracy_data", type=click.Path(exists=True, file_okay=False, path_type=Path),
              multiple=True, help="A disparity set (as rresm-eval reads) to score the fp32 speeds and SGBM on, "
              "beside their times (repeatable; default: the shared real frames where ../shared/data is there).")
@click.option("--no-accuracy", is_flag=True, help="Time only.")
@click.option("--probe", nargs=2, hidden=True)
def main(model, previous, checkpoint, int8, config, sizes, repeats, warmup, threads, no_memory, quick, json_path,
         accuracy_data, no_accuracy, probe) -> None:
    if probe:
        _probe(*probe)
        return
    sizes = sizes or (QUICK_SIZES if quick else FULL_SIZES)
    require_onnx("rresm-bench")  # the FLOP count and the optimize row read the graph
    repeats = repeats or (3 if quick else 7)
    threads = threads or physical_cores()
    if checkpoint is not None:
        _checkout_or_usage_error("the torch-fp32 row (--checkpoint)")
    with tempfile.TemporaryDirectory(prefix="rresm-bench-") as tmp:
        workdir = Path(tmp)
        weights = "given"
        if model is None:
            from ..errors import ModelError
            from ..session import default_model_path

            try:
                model, weights = default_model_path(), "default model"
            except ModelError:
                if _torch_version() is None:
                    raise click.UsageError("no default model is installed and torch is absent: pass --model") from None
                _checkout_or_usage_error("no default model is installed: pass --model; the random-weight graph")
                model, checkpoint = random_weight_model(config, workdir)
                weights = f"random ({config}, seed 0)"
        rows = available_rows(model, checkpoint, int8, workdir, threads, previous)
        report = {"machine": machine_info(),
                  "settings": {"sizes": [list(s) for s in sizes], "repeats": repeats, "warmup": warmup, "threads": threads,
                               "baseline": rows[0].name, "model": str(model), "weights": weights,
                               "previous_model": str(previous) if previous else None}}
        report.update(run_benchmark(rows, sizes, repeats, warmup, not no_memory, lambda s: click.echo(s, err=True)))
        data = () if no_accuracy else accuracy_data or (() if quick else default_accuracy_data())
        if data:
            report["accuracy_epe_px"] = accuracy(rows, data, lambda s: click.echo(s, err=True))
    json_path.write_text(json.dumps(report, indent=2))
    click.echo(format_table(report))
    if "accuracy_epe_px" in report:
        click.echo(format_accuracy(report["accuracy_epe_px"]))
    click.echo(f"wrote {json_path}")


if __name__ == "__main__":
    main()
