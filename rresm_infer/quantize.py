"""Static int8 (QDQ) quantisation of an RRESM ONNX graph, calibrated on synthetic endoscope pairs.

    python -m rresm_infer.quantize IN.onnx OUT.int8.onnx [--pairs 8] [--size 256x320] [--ops Conv]
    python -m rresm_infer.quantize IN.onnx OUT.int8.onnx --compare-only    # the change on the real pairs only

After writing, it reports the mean |disparity change| (px) of OUT against IN on the real pairs of ../shared/data
(Middlebury Motorcycle as given, the SCARED ds1 kf1 raw pair rectified by the SDK), where that folder exists.

The written file is a separate model: the runtime runs it only when a user passes it (``DepthEstimator(model=...)``
or ``rresm-bench --int8``); nothing switches precision silently. Quantisation is limited to ``--ops`` (default Conv,
where the time goes); the Mamba2 scan, softmax regression and normalisations stay float, because their dynamic
ranges (exp of cumulated decays, softmax logits) do not survive 8 bits. Weights are per-channel symmetric int8,
activations uint8 with MinMax ranges over the calibration pairs (U8S8 is the pairing MLAS's VNNI/AMX kernels take).

Calibration pairs come from ``export.synthetic.render_pair`` (numpy/OpenCV only, no torch) and are fed as the graph
expects: RGB / 255, N x 3 x H x W float32.
"""
from __future__ import annotations

import argparse
import tempfile
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import onnx


def calibration_pairs(count: int, height: int, width: int, seed: int = 1000) -> Iterator[dict[str, np.ndarray]]:
    """Graph feeds for ``count`` synthetic scenes (seeds ``seed`` ...), RGB in [0, 1], 1 x 3 x H x W."""
    from export.synthetic import render_pair  # repo-only helper; the installed SDK never needs it

    for i in range(count):
        pair = render_pair(seed + i, height, width)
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
    op_types: tuple[str, ...] = ("Conv",),
    min_out_channels: int = 8,
) -> None:
    """Write the int8 QDQ version of ``src`` to ``dst``, calibrated on ``pairs`` synthetic pairs of ``size`` (h, w).

    Convs with fewer than ``min_out_channels`` outputs stay float: onnxruntime's QLinearConv has no blocked kernel
    for them (the 3-D 16 -> 1 regression conv took 3x its float time), and they are the ones that write the
    disparity logits and the refinement residual, where 8 bits cost the most accuracy.
    """
    from onnxruntime.quantization import CalibrationMethod, QuantFormat, QuantType, quantize_static
    from onnxruntime.quantization.shape_inference import quant_pre_process

    feeds = list(calibration_pairs(pairs, *size))
    with tempfile.TemporaryDirectory() as tmp:
        # Shape inference and the basic fusions first (Conv+BN folded), as onnxruntime recommends: ranges are then
        # taken on the tensors that will actually be quantised.
        pre = Path(tmp) / "pre.onnx"
        quant_pre_process(str(src), str(pre), skip_symbolic_shape=True)
        graph = onnx.load(str(pre))
        for i, node in enumerate(graph.graph.node):  # exclusion goes by node name: every node needs one
            node.name = node.name or f"{node.op_type}_{i}"
        onnx.save(graph, str(pre))
        kept_float = narrow_convs(graph, min_out_channels)
        quantize_static(
            str(pre), str(dst), _Reader(feeds),
            quant_format=QuantFormat.QDQ, op_types_to_quantize=list(op_types), per_channel=True,
            activation_type=QuantType.QUInt8, weight_type=QuantType.QInt8, calibrate_method=CalibrationMethod.MinMax,
            extra_options={"ActivationSymmetric": False, "WeightSymmetric": True}, nodes_to_exclude=kept_float,
        )
    model = onnx.load(str(dst))
    source = {p.key: p.value for p in onnx.load(str(src), load_external_data=False).metadata_props}
    del model.metadata_props[:]
    for key, value in {**source, "precision": "int8-qdq", "quantized_ops": ",".join(op_types),
                       "calibration": f"{pairs} synthetic pairs {size[0]}x{size[1]}",
                       "float_convs": str(len(kept_float))}.items():
        model.metadata_props.append(onnx.StringStringEntryProto(key=key, value=value))
    onnx.save(model, str(dst))


def narrow_convs(model: onnx.ModelProto, min_out_channels: int) -> list[str]:
    """Names of the Conv nodes whose weight initializer has fewer than ``min_out_channels`` output channels."""
    shapes = {t.name: tuple(t.dims) for t in model.graph.initializer}
    return [n.name for n in model.graph.node
            if n.op_type == "Conv" and len(n.input) > 1 and n.input[1] in shapes and shapes[n.input[1]][0] < min_out_channels]


def real_pairs(data: Path) -> list[tuple[str, Path, Path, Path | None]]:
    """(name, left, right, calibration or None) of the real pairs present under ``data``."""
    candidates = [
        ("middlebury-motorcycle", data / "middlebury2014_motorcycle_Q" / "im0.png", data / "middlebury2014_motorcycle_Q" / "im1.png", None),
        ("scared-d1k1-raw", data / "scared_d1k1_raw_rectified" / "raw" / "Left_Image.png",
         data / "scared_d1k1_raw_rectified" / "raw" / "Right_Image.png",
         data / "scared_d1k1_raw_rectified" / "endoscope_calibration_RECONSTRUCTED.yaml"),
    ]
    return [c for c in candidates if c[1].is_file() and c[2].is_file()]


def disparity_change(reference: str | Path, candidate: str | Path, data: Path) -> list[dict]:
    """Per real pair: mean / p99 / max |disparity(candidate) - disparity(reference)| in px over valid pixels.

    Both models run through the SDK's own DepthEstimator (rectification, padding, resizing as in production);
    pixels count where the reference's disparity is valid.
    """
    from .estimator import DepthEstimator

    rows = []
    for name, left, right, calib in real_pairs(data):
        ref = DepthEstimator(reference, calib, providers="cpu").predict(left, right)
        got = DepthEstimator(candidate, calib, providers="cpu").predict(left, right)
        diff = np.abs(got.disparity - ref.disparity)[ref.valid]
        rows.append({"pair": name, "pixels": int(diff.size), "mean_px": float(diff.mean()),
                     "p99_px": float(np.percentile(diff, 99)), "max_px": float(diff.max()),
                     "reference_median_px": float(np.median(ref.disparity[ref.valid]))})
    return rows


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("src")
    p.add_argument("dst")
    p.add_argument("--pairs", type=int, default=8, help="calibration pairs (default 8)")
    p.add_argument("--size", default="256x320", help="calibration size HxW, multiples of 32 (default 256x320)")
    p.add_argument("--ops", default="Conv", help="comma-separated op types to quantise (default Conv)")
    p.add_argument("--min-out-channels", type=int, default=8, help="Convs with fewer outputs stay float (default 8)")
    p.add_argument("--data", type=Path, default=Path(__file__).resolve().parents[2] / "shared" / "data")
    p.add_argument("--compare-only", action="store_true", help="do not quantise; compare DST against SRC")
    args = p.parse_args(argv)
    if not args.compare_only:
        h, w = (int(v) for v in args.size.lower().split("x"))
        quantize_file(args.src, args.dst, args.pairs, (h, w), tuple(args.ops.split(",")), args.min_out_channels)
        print(f"wrote {args.dst}")
    rows = disparity_change(args.src, args.dst, args.data)
    if not rows:
        print(f"no real pairs under {args.data}: disparity change not measured")
    for r in rows:
        print(f"{r['pair']:<22} mean |change| {r['mean_px']:.3f} px  p99 {r['p99_px']:.3f}  max {r['max_px']:.2f}  "
              f"({r['pixels']} valid px, reference median {r['reference_median_px']:.1f} px)")


if __name__ == "__main__":
    main()
