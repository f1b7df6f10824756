"""Export a checkpoint to one plain ONNX graph that onnxruntime runs on any CPU or GPU with no custom operator.

    python -m export.export_onnx CHECKPOINT.pt --out models/rresm_default.onnx [--version 0.1.0] [--verify]

The graph's contract, which the runtime relies on:
  inputs  ``left``, ``right``: float32 [N, 3, H, W], RGB in [0, 1]; N, H, W dynamic, H and W multiples of pad_multiple
  outputs ``disparity``: float32 [N, 1, H, W], pixels, left view, at input resolution;
          ``confidence``: float32 [N, 1, H, W] in [0, 1], the same grid (export/rresm.py's confidence_definition)
  ``metadata_props``: model_name, model_version, config, config_json, max_disparity, pad_multiple, input_color_order,
  input_range, source_checkpoint_sha256, training_data, training_steps, min_network_side, confidence_definition,
  graph_rewrites, initializer_storage
Only the standard ONNX domain, no Loop / Scan / If, opset 17. The traced graph goes through
``rresm_infer.tools.optimize`` before it is written (ConvTranspose3d as a sub-pixel Conv, the 16 -> 1 head conv as tap
convolutions: onnxruntime's CPU provider ran the plain trace 1.1-1.2x slower) and ``rresm_infer.tools.half_storage``
(the large weights stored as float16, cast back to float32 at load: half the file), so ``--verify`` checks the graph
that ships.
"""
from __future__ import annotations

import argparse
import json
import warnings
from pathlib import Path
from typing import NamedTuple

import numpy as np
import onnx
import torch

from rresm_infer.tools.half_storage import half_storage
from rresm_infer.tools.optimize import optimize_model

from .config import RRESMConfig
from .rresm import RRESM, confidence_definition
from .train import build_model, file_sha256, load_checkpoint

OPSET = 17
# The network's own rounding differences stay under 1e-4 px. The photometric refinement's soft-argmin is steep where
# a pixel's matching cost is nearly flat and can multiply them by 10-100 on a few pixels, so parity bounds 99 % of
# the pixels at 1e-3 px and every pixel at 0.05 px.
PARITY_P99_PX, PARITY_MAX_PX = 1e-3, 0.05
# The runtime enlarges input images whose shorter side is under this (metadata min_network_side, at most 4x): the
# networks here are trained on disparities of ~3-200 px at 224 x 448 crops and measured more exact on small
# cameras' pairs once enlarged (the shipped model on the synthetic held-out set at 160 x 128: EPE 0.58 -> 0.27 px;
# docs/accuracy.md).
RECOMMENDED_MIN_SIDE_PX = 512
# The confidence is a sum of softmax probabilities, upstream of the refinement: float rounding only.
PARITY_CONFIDENCE_MAX = 1e-3
# Float16 storage rounds the BatchNorm-folded weights (2^-11 relative); on the shipped weights it moves Motorcycle's
# disparity by about 3e-4 px on average, so this bound is an order of magnitude above what it does.
STORAGE_MEAN_PX = 5e-3
FORBIDDEN_OPS = {"Loop", "Scan", "If"}
INPUT_NAMES, OUTPUT_NAMES = ("left", "right"), ("disparity", "confidence")
OUTPUT_NAME = OUTPUT_NAMES[0]


class Exportable(torch.nn.Module):
    """The eval-mode network as the graph has it: the refined disparity and the confidence, nothing of training."""

    def __init__(self, model: RRESM) -> None:
        super().__init__()
        self.model = model.eval()

    def forward(self, left: torch.Tensor, right: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return self.model.forward_with_confidence(left, right)


def deployed_parameter_count(model: RRESM) -> int:
    """Parameters the inference graph uses: all but the pred0 head, which only the training loss reads."""
    return sum(p.numel() for name, p in model.named_parameters() if not name.startswith("head0."))


def export_model(model: RRESM, path: str | Path, metadata: dict[str, str], sample_size: tuple[int, int] | None = None,
                 rewrites: bool = True, float16_storage: bool = True) -> onnx.ModelProto:
    """Trace ``model`` to ``path`` with dynamic N, H, W; then add metadata, apply ``rresm_infer.tools.optimize``'s rewrites
    (the same numbers, computed the way onnxruntime's CPU provider runs fastest) and check the contract.

    ``rewrites=False`` writes the traced graph as it is, for runtimes with kernels of their own for what the rewrites
    replace: OpenVINO runs the plain graph's ConvTranspose3d 1.2-1.5x faster than the sub-pixel Conv onnxruntime
    needs (whose zero-padded kernel has 2.4x the multiply-adds). ``float16_storage=False`` keeps every initializer
    float32 (twice the file, weights to the last bit of the checkpoint)."""
    path = Path(path)
    multiple = model.config.pad_multiple
    h, w = sample_size or (2 * multiple, 7 * multiple)
    sample = (torch.rand(1, 3, h, w), torch.rand(1, 3, h, w))
    dynamic = {name: {0: "N", 2: "H", 3: "W"} for name in (*INPUT_NAMES, *OUTPUT_NAMES)}
    tmp = path.with_suffix(".tmp.onnx")
    with warnings.catch_warnings(), torch.no_grad():
        warnings.simplefilter("ignore")  # the TorchScript exporter's deprecation and tracer notices
        torch.onnx.export(
            Exportable(model), sample, str(tmp), input_names=list(INPUT_NAMES), output_names=list(OUTPUT_NAMES),
            dynamic_axes=dynamic, opset_version=OPSET, do_constant_folding=True, dynamo=False,
        )
    graph = onnx.load(str(tmp))
    tmp.unlink()
    for key, value in metadata.items():
        graph.metadata_props.append(onnx.StringStringEntryProto(key=key, value=str(value)))
    if rewrites:
        graph, _ = optimize_model(graph)
    if float16_storage:
        graph, _ = half_storage(graph)
    check_graph(graph)
    tmp_final = path.with_suffix(".part")
    onnx.save(graph, str(tmp_final))
    tmp_final.replace(path)
    return graph


def check_graph(graph: onnx.ModelProto) -> None:
    """onnx.checker with full_check, the standard domain only, and no control flow."""
    onnx.checker.check_model(graph, full_check=True)
    ops = {(n.domain or "ai.onnx", n.op_type) for n in graph.graph.node}
    foreign = sorted(f"{d}:{o}" for d, o in ops if d != "ai.onnx")
    if foreign:
        raise ValueError(f"graph uses operators outside the standard domain: {foreign}")
    control = sorted({o for _, o in ops} & FORBIDDEN_OPS)
    if control:
        raise ValueError(f"graph uses control-flow operators: {control}")
    if [i.name for i in graph.graph.input] != list(INPUT_NAMES) or [o.name for o in graph.graph.output] != list(OUTPUT_NAMES):
        raise ValueError("graph inputs/outputs do not follow the contract")


def initializer_bytes(graph: onnx.ModelProto) -> int:
    return sum(onnx.numpy_helper.to_array(t).nbytes for t in graph.graph.initializer)


class Parity(NamedTuple):
    """|torch - onnxruntime| disparity (px) and confidence over one pair's pixels."""

    max: float
    p99: float  # 99th percentile
    confidence_max: float

    def ok(self) -> bool:
        return self.p99 <= PARITY_P99_PX and self.max <= PARITY_MAX_PX and self.confidence_max <= PARITY_CONFIDENCE_MAX


def parity(model: RRESM, onnx_path: str | Path, pairs: list[tuple[np.ndarray, np.ndarray]]) -> list[Parity]:
    """|torch - onnxruntime| disparity and confidence for each pair of [N, 3, H, W] float32 arrays."""
    import onnxruntime as ort

    session = ort.InferenceSession(str(onnx_path), providers=["CPUExecutionProvider"])
    model.eval()
    out = []
    for left, right in pairs:
        with torch.no_grad():
            ref, ref_conf = (t.numpy() for t in model.forward_with_confidence(torch.from_numpy(left),
                                                                              torch.from_numpy(right)))
        got, got_conf = session.run(list(OUTPUT_NAMES), {"left": left, "right": right})
        diff = np.abs(ref - got)
        out.append(Parity(float(diff.max()), float(np.percentile(diff, 99)), float(np.abs(ref_conf - got_conf).max())))
    return out


def real_pair(folder: str | Path, multiple: int) -> tuple[np.ndarray, np.ndarray]:
    """The Middlebury Motorcycle pair of ``folder`` (im0.png, im1.png) as the graph takes it: RGB in [0, 1],
    1 x 3 x H x W, edge-padded at the bottom and right to a multiple of ``multiple`` as the runtime pads."""
    import cv2

    from rresm_infer.padding import pad_to_multiple

    views = []
    for name in ("im0.png", "im1.png"):
        bgr = cv2.imread(str(Path(folder) / name), cv2.IMREAD_COLOR)
        if bgr is None:
            raise FileNotFoundError(f"{Path(folder) / name}: not a readable image")
        rgb = np.ascontiguousarray(bgr[..., ::-1].transpose(2, 0, 1)[None], dtype=np.float32) / np.float32(255.0)
        views.append(pad_to_multiple(rgb, multiple)[0])
    return views[0], views[1]


def checkpoint_metadata(ckpt_path: str | Path, ckpt: dict, version: str) -> dict[str, str]:
    config = ckpt["config"]
    return {
        "model_name": "RRESM",
        "model_version": version,
        "config": config["name"],
        "config_json": json.dumps(config, sort_keys=True),
        "max_disparity": str(config["max_disparity"]),
        "pad_multiple": str(config["pad_multiple"]),
        "input_color_order": "RGB",
        "input_range": "0..1",
        "source_checkpoint_sha256": file_sha256(ckpt_path),
        "training_data": str(ckpt.get("training_data", "none (untrained)")),
        "training_steps": str(ckpt.get("step", 0)),
        "min_network_side": str(RECOMMENDED_MIN_SIDE_PX),
        "confidence_definition": confidence_definition(RRESMConfig.from_dict(config)),
    }


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("checkpoint", help=".pt with {config, state_dict} (train.py's model.pt)")
    p.add_argument("--out", required=True)
    p.add_argument("--version", default="0.1.0")
    p.add_argument("--plain", action="store_true",
                   help="skip rresm_infer.tools.optimize's rewrites (OpenVINO runs the traced ConvTranspose3d "
                        "faster; rresm-bench runs a <stem>_openvino.onnx beside the model with it)")
    p.add_argument("--float32-storage", action="store_true",
                   help="store every weight as float32 (the default stores the large ones as float16: half the file)")
    p.add_argument("--verify", action="store_true",
                   help="parity against PyTorch on random pairs at two sizes and on the real pair of --real")
    p.add_argument("--real", default=str(Path(__file__).resolve().parents[1].parent / "shared" / "data" /
                                         "middlebury2014_motorcycle_Q"),
                   help="folder with im0.png/im1.png for the real-pair parity (skipped where it is absent)")
    args = p.parse_args(argv)
    ckpt = load_checkpoint(args.checkpoint)
    model = build_model(ckpt).eval()
    metadata = checkpoint_metadata(args.checkpoint, ckpt, args.version)
    graph = export_model(model, args.out, metadata, rewrites=not args.plain, float16_storage=not args.float32_storage)
    size, params = Path(args.out).stat().st_size, deployed_parameter_count(model)
    print(f"wrote {args.out}: {size / 1e6:.2f} MB, {params} deployed parameters ({size / (4 * params):.3f} x 4 B each), "
          f"{len(graph.graph.node)} nodes")
    if args.verify:
        verify(model, Path(args.out), args.real, float16_storage=not args.float32_storage, metadata=metadata,
               rewrites=not args.plain)


def verify(model: RRESM, out: Path, real: str, float16_storage: bool, metadata: dict[str, str], rewrites: bool) -> None:
    """Parity of the graph's arithmetic with PyTorch on random pairs at two sizes and on the real pair; with float16
    storage, on a float32-storage export of the same weights (the float16 rounding of the BatchNorm-folded weights
    is no parity error), and the storage's own disparity change on the real pair beside it."""
    m = model.config.pad_multiple
    rng = np.random.default_rng(0)
    pairs = [tuple(rng.random((1, 3, h, w), dtype=np.float32) for _ in range(2)) for h, w in ((4 * m, 6 * m), (5 * m, 8 * m))]
    names = [f"random {p[0].shape[2]}x{p[0].shape[3]}" for p in pairs]
    if (Path(real) / "im0.png").exists():
        pairs.append(real_pair(real, m))
        names.append(f"{Path(real).name} {pairs[-1][0].shape[2]}x{pairs[-1][0].shape[3]}")
    else:
        print(f"{real}: absent, real-pair parity skipped")
    reference = out.with_suffix(".float32.onnx") if float16_storage else out
    if float16_storage:
        export_model(model, reference, metadata, rewrites=rewrites, float16_storage=False)
    try:
        diffs = parity(model, reference, pairs)
        print("|disparity difference| px, max / 99th percentile; |confidence difference| max:",
              ", ".join(f"{n}: {d.max:.2e} / {d.p99:.2e}; {d.confidence_max:.2e}" for n, d in zip(names, diffs)))
        if not all(d.ok() for d in diffs):
            raise SystemExit(f"{reference}: parity above {PARITY_MAX_PX:g} px max or {PARITY_P99_PX:g} px on 99 % "
                             f"of pixels, or confidence above {PARITY_CONFIDENCE_MAX:g}")
        if float16_storage and len(pairs) == 3:
            change = graph_difference(reference, out, pairs[-1])
            print(f"float16 storage on {names[-1]}: |disparity change| mean {change.mean():.2e}, "
                  f"99th percentile {np.percentile(change, 99):.2e}, max {change.max():.2e} px")
            if change.mean() > STORAGE_MEAN_PX:
                raise SystemExit(f"{out}: float16 storage moves the real pair's disparity by {change.mean():.2e} px "
                                 f"on average (bound {STORAGE_MEAN_PX:g})")
    finally:
        if float16_storage:
            reference.unlink(missing_ok=True)


def graph_difference(a: Path, b: Path, pair: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
    """|disparity of graph a - of graph b| on one pair, both through onnxruntime's CPU provider."""
    import onnxruntime as ort

    feeds = {"left": pair[0], "right": pair[1]}
    runs = [ort.InferenceSession(str(p), providers=["CPUExecutionProvider"]).run([OUTPUT_NAMES[0]], feeds)[0]
            for p in (a, b)]
    return np.abs(runs[0] - runs[1])

if __name__ == "__main__":
    main()
