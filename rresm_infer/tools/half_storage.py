"""Store an ONNX graph's large float32 initializers as float16, each read back through a ``Cast`` to float32.

    python -m rresm_infer.tools.half_storage IN.onnx OUT.onnx

The file halves; the arithmetic does not change precision. onnxruntime's and OpenVINO's constant folding replace
each ``Cast`` of an initializer by its float32 result when the graph loads, so the graph that runs is the float32 one,
with weights rounded to float16's 11-bit mantissa (a relative change of at most 2^-11). Small initializers (biases,
shapes, scalars) stay as they are: they weigh nothing and some are read as shapes.

``export.export_onnx`` applies this to the graphs it writes (metadata ``initializer_storage``); a second run finds
nothing to convert. Only numpy and onnx are needed.
"""
from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from . import require_onnx

onnx = require_onnx("python -m rresm_infer.tools.half_storage" if __name__ == "__main__" else None)
helper, numpy_helper = onnx.helper, onnx.numpy_helper

# Initializers with fewer elements stay float32: below this the savings are bytes, and shape-like tensors live there.
MIN_ELEMENTS = 1024
SUFFIX = "_float16"
# The Casts' node names start here, outside every module's scope ("/feature/...", "/aggregation/..."), so tools that
# place nodes by their scope (rresm_infer.tools.profile) do not take them for the stage whose weight they cast.
CAST_PREFIX = "float16_storage:"
METADATA_KEY = "initializer_storage"


def half_storage(model: onnx.ModelProto, min_elements: int = MIN_ELEMENTS) -> tuple[onnx.ModelProto, int]:
    """``model`` with every float32 initializer of at least ``min_elements`` stored as float16 and cast back to
    float32 by a ``Cast`` at the head of the graph (the rest of the graph reads the same names); returns the model and
    how many it converted. Values that float16 cannot hold (over 65504 in magnitude) leave their tensor float32."""
    graph = model.graph
    kept, casts = [], []
    for tensor in graph.initializer:
        if tensor.data_type != onnx.TensorProto.FLOAT or int(np.prod(tensor.dims)) < min_elements:
            kept.append(tensor)
            continue
        values = numpy_helper.to_array(tensor)
        if not np.isfinite(values).all() or np.abs(values).max() > np.finfo(np.float16).max:
            kept.append(tensor)
            continue
        kept.append(numpy_helper.from_array(values.astype(np.float16), tensor.name + SUFFIX))
        casts.append(helper.make_node("Cast", [tensor.name + SUFFIX], [tensor.name], to=onnx.TensorProto.FLOAT,
                                      name=CAST_PREFIX + tensor.name))
    if casts:
        nodes = [*casts, *graph.node]
        del graph.node[:]
        graph.node.extend(nodes)
        del graph.initializer[:]
        graph.initializer.extend(kept)
        _set_metadata(model, f"float16 ({len(casts)} initializers of >= {min_elements} elements, cast to float32)")
    return model, len(casts)


def _set_metadata(model: onnx.ModelProto, value: str) -> None:
    for prop in model.metadata_props:
        if prop.key == METADATA_KEY:
            prop.value = value
            return
    model.metadata_props.append(onnx.StringStringEntryProto(key=METADATA_KEY, value=value))


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("src", type=Path)
    p.add_argument("dst", type=Path)
    args = p.parse_args(argv)
    model, count = half_storage(onnx.load(str(args.src)))
    onnx.save(model, str(args.dst))
    print(f"wrote {args.dst}: {count} initializers as float16, {args.src.stat().st_size / 1e6:.1f} -> "
          f"{args.dst.stat().st_size / 1e6:.1f} MB")


if __name__ == "__main__":
    main()
