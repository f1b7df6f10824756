"""Static int8 (QDQ) quantisation of an RRESM ONNX graph, calibrated on synthetic endoscope pairs.

    rresm-quantize IN.onnx OUT.int8.onnx [--pairs 8] [--size 256x320] [--ops Conv,Relu]
    rresm-quantize IN.onnx OUT.int8.onnx --compare-only    # the change on the real pairs only
    rresm-quantize IN.onnx IN.onnx --compare-only --provider openvino-bf16   # a runtime's precision

IN is the exported float graph: the rewrites of ``rresm_infer.tools.optimize`` (which the export already applied to the
shipped model: then there is nothing left to rewrite) come first. After writing, it reports the mean |disparity change| (px) of OUT against IN on the real pairs of
../shared/data (Middlebury Motorcycle as given, the SCARED ds1 kf1 raw pair rectified by the SDK), where that folder
exists.

The written file is a separate model: the runtime runs it only when a user passes it (``DepthEstimator(model=...)``
or ``rresm-bench --int8``); nothing switches precision silently. Quantisation is limited to ``--ops`` (default Conv
and the Relus, which fold into the Convs' uint8 ranges) plus pure data movement around quantised Convs (the
depth-tap stacking and the sub-pixel interleave); the cost volume, the Mamba2 scan, softmax regression and
normalisations stay float, because their dynamic ranges (products of features, exp of cumulated decays, softmax
logits) do not survive 8 bits. Weights are per-channel symmetric int8, activations uint8 with MinMax ranges over the
calibration pairs (U8S8 is the pairing MLAS's VNNI/AMX kernels take; percentile ranges cost accuracy here, entropy
gave MinMax's). Convs with fewer than 8 outputs stay float, so do 3-D 1x1x1 Convs that only float ops read (MCA's
input redirections: ``pointwise_into_float``), and any named in ``--keep-float`` (or by a preset of
``KEEP_FLOAT_PRESETS``). 3-D Convs with <= 16 input channels get their depth taps stacked on channels first
(``rresm_infer.tools.optimize.rewrite_conv3d_depth_concat``): MLAS's int8 kernel runs them 2-3x faster that way.

Calibration pairs come from ``export.synthetic.render_pair`` (numpy/OpenCV only, no torch) and are fed as the graph
expects: RGB / 255, N x 3 x H x W float32.
"""
from __future__ import annotations

import argparse
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from . import require_export, require_onnx

if TYPE_CHECKING:
    import onnx  # imported on use: rresm-quantize says in one line when it is missing


# The SCARED camera the generator models: f ~ 1035 px at 1280 px wide.
SCARED_FOCAL_PX, SCARED_WIDTH_PX = 1035.0, 1280


# --calibration choices: onnxruntime's CalibrationMethod and its extra options.
CALIBRATIONS: dict[str, tuple[str, dict]] = {
    "minmax": ("MinMax", {}),
    "moving-average": ("MinMax", {"CalibMovingAverage": True}),
    "percentile": ("Percentile", {"CalibPercentile": 99.999}),
    "entropy": ("Entropy", {}),
}


# --keep-float presets: name fragments of Convs that stay float. "high-res-features": the feature net's stem, its
# 1/4 and 1/8 stages and its decoder (whose output is what the correlation multiplies); quantising them is most of
# the int8 graph's disparity change on the real pairs (per-part study in docs/quantization.md), keeping them float costs the
# least time of the parts that matter.
# The fragments start at the network's own modules: graphs traced through RRESM.forward name them /model/feature/...,
# those traced through forward_with_confidence (two outputs) /feature/...; a fragment matches both.
KEEP_FLOAT_PRESETS: dict[str, tuple[str, ...]] = {
    "high-res-features": ("/feature/encoder/conv_stem", "/feature/encoder/blocks.0", "/feature/encoder/blocks.1",
                          "/feature/up", "/feature/out_proj"),
}


def keep_float_fragments(text: str) -> tuple[str, ...]:
    """``--keep-float``: comma-separated preset names (``KEEP_FLOAT_PRESETS``) and Conv name fragments."""
    items = [k for k in text.split(",") if k]
    return tuple(f for k in items for f in KEEP_FLOAT_PRESETS.get(k, (k,)))


def calibration_pairs(count: int, height: int, width: int, seed: int = 1000) -> Iterator[dict[str, np.ndarray]]:
    """Graph feeds for ``count`` synthetic scenes (seeds ``seed`` ...), RGB in [0, 1], 1 x 3 x H x W.

    The focal length scales with the width, as when a SCARED frame is resized to it: the disparities (and with them
    the cost volume's and the regression's activations) then span the range a real frame of that size gives.
    """
    require_export("synthetic calibration pairs", "quantize")
    from export.synthetic import render_pair  # repo-only helper; the installed SDK never needs it

    focal = SCARED_FOCAL_PX * width / SCARED_WIDTH_PX
    for i in range(count):
        pair = render_pair(seed + i, height, width, focal_px=focal)
        yield {
            name: np.ascontiguousarray(np.transpose(img, (2, 0, 1))[None], dtype=np.float32) / np.float32(255.0)
            for name, img in (("left", pair.left), ("right", pair.right))
        }


class _Reader:
    """onnxruntime.quantization's CalibrationDataReader protocol over a list of feeds."""

    def __init__(self, feeds: list[dict[str, np.ndarray]]) -> None:
        self._it = iter(feeds)

    def get_next(self) -> dict[str, np.ndarray] | None:
        return next(self._it, None)


def quantize_file(
    src: str | Path,
    dst: str | Path,
    pairs: int = 8,
    size: tuple[int, int] = (256, 320),
    op_types: tuple[str, ...] = ("Conv", "Relu"),
    min_out_channels: int = 8,
    depth_concat_max_in: int = 16,
    keep_float: tuple[str, ...] = (),
    calibration: str = "minmax",
) -> None:
    """Write the int8 QDQ version of ``src`` to ``dst``, calibrated on ``pairs`` synthetic pairs of ``size`` (h, w).

    Convs with fewer than ``min_out_channels`` outputs stay float: onnxruntime's QLinearConv has no blocked kernel
    for them (the 3-D 16 -> 1 regression conv took 3x its float time), and they are the ones that write the
    disparity logits and the refinement residual, where 8 bits cost the most accuracy; so do the tap convolutions
    ``rresm_infer.tools.optimize`` writes for them.

    Relu is quantised with Conv: the quantiser then drops a Relu that follows a Conv into the Conv's output range
    (asymmetric uint8 clips at the zero point), so Conv -> Relu -> Conv stays uint8 end to end; with Conv alone every
    such Relu was a DequantizeLinear, a float Relu and a QuantizeLinear over the whole activation.

    3-D Convs with <= ``depth_concat_max_in`` input channels (0: none) are first rewritten as a depth-tap Concat and
    a (1, kh, kw) Conv (``rresm_infer.tools.optimize.rewrite_conv3d_depth_concat``), the Slices and Concat quantised too.
    Convs whose name contains one of ``keep_float`` stay float (for sensitivity studies).

    ``calibration`` picks how activation ranges come out of the calibration pairs: ``minmax`` (over all of them),
    ``moving-average`` (the mean of each pair's min and of its max: onnxruntime's CalibMovingAverage), ``percentile`` (99.999 %) or
    ``entropy``.
    """
    onnx = require_onnx()
    from onnxruntime.quantization import CalibrationMethod, QuantFormat, QuantType, quantize_static

    if calibration not in CALIBRATIONS:
        raise ValueError(f"unknown calibration {calibration!r}; known: {', '.join(CALIBRATIONS)}")
    method_name, calib_options = CALIBRATIONS[calibration]
    feeds = list(calibration_pairs(pairs, *size))
    with tempfile.TemporaryDirectory() as tmp:
        pre = Path(tmp) / "pre.onnx"
        graph, stacked = _prepared_graph(src, pre, depth_concat_max_in)
        chosen, kept_float = _node_choice(graph, op_types, min_out_channels, keep_float)
        moved = {"Slice", "Concat", "Reshape", "Transpose", "DepthToSpace"}
        quantize_static(
            str(pre), str(dst), _Reader(feeds),
            quant_format=QuantFormat.QDQ, op_types_to_quantize=sorted({*op_types, *moved}), per_channel=True,
            activation_type=QuantType.QUInt8, weight_type=QuantType.QInt8,
            calibrate_method=getattr(CalibrationMethod, method_name),
            extra_options={"ActivationSymmetric": False, "WeightSymmetric": True, **calib_options},
            nodes_to_exclude=kept_float,
            nodes_to_quantize=chosen,
        )
    model = onnx.load(str(dst))
    stacked_uint8 = stack_depth_taps_in_uint8(model)
    shapes_from_codes(model)
    _set_metadata(model, src, {
        "precision": "int8-qdq", "quantized_ops": ",".join(op_types),
        "calibration": f"{calibration}, {pairs} synthetic pairs {size[0]}x{size[1]}",
        "float_convs": str(len(kept_float)), "keep_float": ",".join(keep_float),
        "depth_stacked_convs": f"{stacked} ({stacked_uint8} on uint8)"})
    onnx.save(model, str(dst))


def _prepared_graph(src: str | Path, pre: Path, depth_concat_max_in: int) -> tuple[onnx.ModelProto, int]:
    """``src`` as the quantiser should see it, also saved to ``pre``: the float rewrites, shape inference and the
    basic fusions (Conv+BN folded, as onnxruntime recommends: ranges are then taken on the tensors that will be
    quantised), the depth-tap stacking, and a name for every node (exclusion goes by name); and how many 3-D Convs
    were stacked."""
    onnx = require_onnx()
    from onnxruntime.quantization.shape_inference import quant_pre_process

    from .optimize import optimize_model, rewrite_conv3d_depth_concat

    rewritten = pre.with_name("rewritten.onnx")
    # A no-op on a graph the export or rresm_infer.tools.optimize already rewrote.
    onnx.save(optimize_model(onnx.load(str(src)))[0], str(rewritten))
    quant_pre_process(str(rewritten), str(pre), skip_symbolic_shape=True)
    graph = onnx.load(str(pre))
    stacked = 0
    if depth_concat_max_in:
        graph, stacked = rewrite_conv3d_depth_concat(graph, depth_concat_max_in)
    for i, node in enumerate(graph.graph.node):
        node.name = node.name or f"{node.op_type}_{i}"
    onnx.save(graph, str(pre))
    return graph, stacked


def _node_choice(graph: onnx.ModelProto, op_types: tuple[str, ...], min_out_channels: int,
                 keep_float: tuple[str, ...]) -> tuple[list[str], list[str]]:
    """(nodes to quantise, Convs kept float) of a prepared graph, by name."""
    from .optimize import DEPTH_CONCAT_SUFFIX, DEPTH_TAP_SUFFIX, SUBPIXEL_MARK

    stacking = [n.name for n in graph.graph.node
                if (n.op_type == "Slice" and DEPTH_TAP_SUFFIX in n.name) or n.name.endswith(DEPTH_CONCAT_SUFFIX)]
    # The sub-pixel interleave after a quantised Conv (Reshape, Transpose, DepthToSpace: pure data movement, the
    # quantiser gives them their input's scale) runs on uint8 and dequantises once, after it.
    interleave = [n.name for n in graph.graph.node
                  if SUBPIXEL_MARK in n.name and n.op_type in ("Reshape", "Transpose", "DepthToSpace")]
    kept_float = narrow_convs(graph, min_out_channels)
    kept_float += [n for n in pointwise_into_float(graph, op_types, {*stacking, *interleave}) if n not in kept_float]
    kept_float += [n.name for n in graph.graph.node
                   if n.op_type == "Conv" and n.name not in kept_float and any(k in n.name for k in keep_float)]
    chosen = [n.name for n in graph.graph.node if n.op_type in op_types and n.name not in kept_float]
    return chosen + stacking + interleave, kept_float


def _set_metadata(model: onnx.ModelProto, src: str | Path, added: dict[str, str]) -> None:
    """``src``'s metadata (the runtime's contract: normalisation, names, sizes) with ``added`` over it."""
    onnx = require_onnx()
    source = {p.key: p.value for p in onnx.load(str(src), load_external_data=False).metadata_props}
    del model.metadata_props[:]
    for key, value in {**source, **added}.items():
        model.metadata_props.append(onnx.StringStringEntryProto(key=key, value=value))


def stack_depth_taps_in_uint8(model: onnx.ModelProto) -> int:
    """Run each depth-tap stacking (Pad, Slices, Concat before a stacked Conv) on uint8; returns how many.

    The quantiser leaves the Pad float (onnxruntime has no QDQ Pad fusion) and with it the Slices, then quantises
    each Slice output and the Concat output separately: three float copies of the volume and four QuantizeLinears.
    All of these carry the same range (the Concat's: the input's, plus the zero padding), so the stacking is exact
    on the uint8 codes: one QuantizeLinear with the Concat's scale and zero point in front (none when the input
    already comes out of a DequantizeLinear with those), a Pad with the zero point, uint8 Slices and Concat, and the
    Concat's DequantizeLinear in front of the Conv, which onnxruntime then fuses into a QLinearConv.
    """
    onnx = require_onnx()
    helper, numpy_helper = onnx.helper, onnx.numpy_helper

    from .optimize import DEPTH_CONCAT_SUFFIX, DEPTH_PAD_SUFFIX, DEPTH_TAP_SUFFIX

    graph = model.graph
    inits = {t.name: t for t in graph.initializer}
    producer = {o: n for n in graph.node for o in n.output}
    consumers: dict[str, list] = {}
    for n in graph.node:
        for i in n.input:
            consumers.setdefault(i, []).append(n)
    value = lambda name: numpy_helper.to_array(inits[name]) if name in inits else None  # noqa: E731
    drop, count = set(), 0
    for cat in [n for n in graph.node if n.op_type == "Concat" and n.name.endswith(DEPTH_CONCAT_SUFFIX)]:
        prefix = cat.name[: -len(DEPTH_CONCAT_SUFFIX)]
        q_c = consumers.get(cat.output[0], [])
        if len(q_c) != 1 or q_c[0].op_type != "QuantizeLinear" or len(consumers.get(q_c[0].output[0], [])) != 1:
            continue
        q_c = q_c[0]
        dq_c = consumers[q_c.output[0]][0]
        if dq_c.op_type != "DequantizeLinear" or value(q_c.input[1]) is None or value(q_c.input[1]).size != 1:
            continue
        scale, zero = q_c.input[1], q_c.input[2]
        old, taps = [cat, q_c], []
        for i in cat.input:  # tap i: Slice -> QuantizeLinear -> DequantizeLinear -> Concat (or Slice -> Concat)
            node = producer[i]
            while node.op_type in ("QuantizeLinear", "DequantizeLinear"):
                old.append(node)
                node = producer[node.input[0]]
            if node.op_type != "Slice" or DEPTH_TAP_SUFFIX not in node.name:
                break
            taps.append(node)
        else:
            pad = producer.get(taps[0].input[0])
            pad = pad if pad is not None and pad.name == f"{prefix}{DEPTH_PAD_SUFFIX}" else None
            source = pad.input[0] if pad is not None else taps[0].input[0]
            src_node = producer.get(source)
            nodes = []
            if (src_node is not None and src_node.op_type == "DequantizeLinear"
                    and np.array_equal(value(src_node.input[1]), value(scale))
                    and np.array_equal(value(src_node.input[2]), value(zero))):
                codes = src_node.input[0]  # already uint8 with these parameters
            else:
                codes = f"{prefix}_depth_codes"
                nodes.append(helper.make_node("QuantizeLinear", [source, scale, zero], [codes], name=codes))
            if pad is not None:
                padded = f"{prefix}_depth_pad_codes"
                nodes.append(helper.make_node("Pad", [codes, pad.input[1], zero], [padded], name=padded, mode="constant"))
                old.append(pad)
                codes = padded
            for t in taps:
                nodes.append(helper.make_node("Slice", [codes, *t.input[1:]], [f"{t.name}_codes"], name=f"{t.name}_codes"))
            old += taps
            nodes.append(helper.make_node("Concat", [f"{t.name}_codes" for t in taps], [f"{cat.name}_codes"],
                                          name=f"{cat.name}_codes", axis=1))
            dq_c.input[0] = f"{cat.name}_codes"
            at = list(graph.node).index(cat)
            for k, n in enumerate(nodes):
                graph.node.insert(at + k, n)
            drop.update(id(n) for n in old)
            count += 1
    kept = [n for n in graph.node if id(n) not in drop]
    del graph.node[:]
    graph.node.extend(kept)
    used = {i for n in kept for i in n.input}
    unused = [t for t in graph.initializer if t.name not in used]  # the dropped Q/DQ pairs' scales and zero points
    for t in unused:
        graph.initializer.remove(t)
    return count


def shapes_from_codes(model: onnx.ModelProto) -> int:
    """Point every Shape that reads a DequantizeLinear's output at its uint8 input (same shape); returns how many.

    A Shape alone (e.g. the sub-pixel rewrite's output-shape arithmetic) otherwise keeps a DequantizeLinear of a
    whole activation alive whose float result nothing else reads.
    """
    producer = {o: n for n in model.graph.node for o in n.output}
    count = 0
    for node in model.graph.node:
        source = producer.get(node.input[0]) if node.op_type == "Shape" else None
        if source is not None and source.op_type == "DequantizeLinear":
            node.input[0] = source.input[0]
            count += 1
    used = {i for n in model.graph.node for i in n.input} | {o.name for o in model.graph.output}
    dead = [n for n in model.graph.node if n.op_type == "DequantizeLinear" and n.output[0] not in used]
    for n in dead:
        model.graph.node.remove(n)
    return count


def pointwise_into_float(model: onnx.ModelProto, op_types: tuple[str, ...], quantized: set[str]) -> list[str]:
    """Names of the 3-D 1x1x1 Convs (group 1) whose every consumer stays float: kept float themselves.

    Such a Conv does Cin multiply-adds per output value, and its int8 output would be dequantised right away for
    the float op that reads it: a full pass over the volume per consumer (onnxruntime duplicates the
    DequantizeLinear for each), more than the int8 arithmetic saves. In RRESM these are the 1x1x1 redirections in
    front of MCA (whose normalisation and products stay float): for redir1 two DequantizeLinear of the 1/4
    volume, ~27 ms at 512x640, for a conv of 16 multiply-adds per voxel (measured: 36-44 ms less kernel time per
    pair, two profiles each). A consumer counts as quantised when its op type is in ``op_types`` or its name is in
    ``quantized``. 2-D pointwise convs are left to the quantiser: in the encoder they feed residual Adds, which
    onnxruntime fuses with their Q/DQ into QLinearAdd, so they do stay int8.
    """
    weights = {t.name: tuple(t.dims) for t in model.graph.initializer}
    consumers: dict[str, list[onnx.NodeProto]] = {}
    for n in model.graph.node:
        for i in n.input:
            consumers.setdefault(i, []).append(n)
    outputs = {o.name for o in model.graph.output}
    out = []
    for n in model.graph.node:
        dims = weights.get(n.input[1]) if n.op_type == "Conv" and len(n.input) > 1 else None
        group = next((a.i for a in n.attribute if a.name == "group"), 1)
        if dims is None or len(dims) != 5 or group != 1 or any(k != 1 for k in dims[2:]) or n.output[0] in outputs:
            continue
        users = consumers.get(n.output[0], [])
        if users and all(u.op_type not in op_types and u.name not in quantized for u in users):
            out.append(n.name)
    return out


def narrow_convs(model: onnx.ModelProto, min_out_channels: int) -> list[str]:
    """Names of the Conv nodes that stay float: fewer than ``min_out_channels`` outputs, or a narrow conv's taps."""
    from .optimize import NARROW_TAPS_SUFFIX

    shapes = {t.name: tuple(t.dims) for t in model.graph.initializer}
    return [n.name for n in model.graph.node
            if n.op_type == "Conv" and len(n.input) > 1 and n.input[1] in shapes
            and (shapes[n.input[1]][0] < min_out_channels or n.name.endswith(NARROW_TAPS_SUFFIX))]


def real_pairs(data: Path) -> list[tuple[str, Path, Path, Path | None]]:
    """(name, left, right, calibration or None) of the real pairs present under ``data``."""
    candidates = [
        ("middlebury-motorcycle", data / "middlebury2014_motorcycle_Q" / "im0.png", data / "middlebury2014_motorcycle_Q" / "im1.png", None),
        ("scared-d1k1-raw", data / "scared_d1k1_raw_rectified" / "raw" / "Left_Image.png",
         data / "scared_d1k1_raw_rectified" / "raw" / "Right_Image.png",
         data / "scared_d1k1_raw_rectified" / "endoscope_calibration_RECONSTRUCTED.yaml"),
    ]
    return [c for c in candidates if c[1].is_file() and c[2].is_file()]


def disparity_change(reference: str | Path, candidate: str | Path, data: Path, providers: str = "cpu") -> list[dict]:
    """Per real pair: mean / p99 / max |disparity(candidate) - disparity(reference)| in px over valid pixels.

    Both models run through the SDK's own DepthEstimator (rectification, padding, resizing as in production), the
    reference on onnxruntime's CPU provider, the candidate on ``providers`` (e.g. ``"openvino-bf16"``: the same
    file then measures a runtime's precision); pixels count where the reference's disparity is valid.
    """
    from ..estimator import DepthEstimator

    rows = []
    for name, left, right, calib in real_pairs(data):
        ref = DepthEstimator(reference, calib, providers="cpu").predict(left, right)
        got = DepthEstimator(candidate, calib, providers=providers).predict(left, right)
        diff = np.abs(got.disparity - ref.disparity)[ref.valid]
        rows.append({"pair": name, "pixels": int(diff.size), "mean_px": float(diff.mean()),
                     "p99_px": float(np.percentile(diff, 99)), "max_px": float(diff.max()),
                     "reference_median_px": float(np.median(ref.disparity[ref.valid]))})
    return rows


def package_version() -> str:
    from importlib.metadata import version

    return version("rresm-infer")


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(prog="rresm-quantize", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--version", action="version", version=f"rresm-quantize, version {package_version()}")
    p.add_argument("src")
    p.add_argument("dst")
    p.add_argument("--pairs", type=int, default=8, help="calibration pairs (default 8)")
    p.add_argument("--size", default="256x320", help="calibration size HxW, multiples of 32 (default 256x320)")
    p.add_argument("--ops", default="Conv,Relu", help="comma-separated op types to quantise (default Conv,Relu)")
    p.add_argument("--min-out-channels", type=int, default=8, help="Convs with fewer outputs stay float (default 8)")
    p.add_argument("--depth-concat-max-in", type=int, default=16,
                   help="3-D Convs with at most this many inputs get their depth taps stacked on channels (0: none)")
    p.add_argument("--calibration", default="minmax", choices=sorted(CALIBRATIONS),
                   help="how activation ranges are taken from the calibration pairs (default minmax)")
    p.add_argument("--keep-float", default="",
                   help="comma-separated name fragments of Convs to keep float, or a preset: "
                        + ", ".join(KEEP_FLOAT_PRESETS))
    p.add_argument("--data", type=Path, default=Path(__file__).resolve().parents[3] / "shared" / "data")
    p.add_argument("--compare-only", action="store_true", help="do not quantise; compare DST against SRC")
    p.add_argument("--provider", default="cpu",
                   help="run DST on this provider for the comparison (SRC always on cpu), e.g. openvino-bf16")
    args = p.parse_args(argv)
    if not args.compare_only:  # --compare-only runs both models through the runtime alone: no onnx, no checkout
        require_onnx("rresm-quantize")
        try:
            require_export("synthetic calibration pairs", "quantize")
        except ModuleNotFoundError as e:
            p.exit(2, f"rresm-quantize: {e}\n")
        h, w = (int(v) for v in args.size.lower().split("x"))
        quantize_file(args.src, args.dst, args.pairs, (h, w), tuple(args.ops.split(",")), args.min_out_channels,
                      args.depth_concat_max_in, keep_float_fragments(args.keep_float),
                      args.calibration)
        print(f"wrote {args.dst}")
    rows = disparity_change(args.src, args.dst, args.data, args.provider)
    if not rows:
        print(f"no real pairs under {args.data}: disparity change not measured")
    for r in rows:
        print(f"{r['pair']:<22} mean |change| {r['mean_px']:.3f} px  p99 {r['p99_px']:.3f}  max {r['max_px']:.2f}  "
              f"({r['pixels']} valid px, reference median {r['reference_median_px']:.1f} px)")


if __name__ == "__main__":
    main()
