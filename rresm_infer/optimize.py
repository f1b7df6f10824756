"""Graph rewrites that make an RRESM ONNX graph faster on onnxruntime's CPU provider, with the same outputs.

    python -m rresm_infer.optimize IN.onnx OUT.onnx [--verify HxW]

Why: onnxruntime's 3-D ``ConvTranspose`` goes through a generic col2im and runs at ~10 GFLOP/s on an AVX-512
Xeon, about a tenth of its 3-D ``Conv``; the hourglass's last up-sampling (conv6) alone took ~30 % of a
``rresm_small`` pair at 512x640. A stride-2 transposed convolution is exactly 2^n ordinary convolutions with
sub-kernels (one per output parity, "sub-pixel" decomposition) whose outputs interleave; the rewrite emits those
convolutions, a Concat, a block Transpose and a DepthToSpace. Same multiply-adds, same weights, only the summation
order differs (differences are float rounding, ~1e-6 relative).

Only numpy and onnx are needed (no torch); the runtime never rewrites a graph on its own: a user runs this once and
passes the written file, so the graph that runs is always the file named.
"""
from __future__ import annotations

import argparse
import itertools
from pathlib import Path

import numpy as np
import onnx
from onnx import helper, numpy_helper


def _attrs(node: onnx.NodeProto) -> dict:
    return {a.name: helper.get_attribute_value(a) for a in node.attribute}


def _axis_taps(kernel: int, stride: int, pad: int, residue: int) -> tuple[list[tuple[int, int]], int]:
    """For outputs o = stride * j + residue along one axis: (tap k, input offset) pairs with y[j] += w[k] x[j + off].

    ConvTranspose maps input i and tap k to output o = stride * i - pad + k, so i = j + (residue + pad - k) / stride
    for the taps k that make that an integer. Returns the pairs and the smallest offset.
    """
    taps = [(k, (residue + pad - k) // stride) for k in range(kernel) if (residue + pad - k) % stride == 0]
    return taps, min(off for _, off in taps)


def _decomposable(node: onnx.NodeProto, weight: np.ndarray) -> bool:
    """Handled case: group 1, no dilation, each axis giving exactly stride x the input length, non-negative pads."""
    a = _attrs(node)
    nd = weight.ndim - 2
    strides = a.get("strides", [1] * nd)
    pads = a.get("pads", [0] * 2 * nd)
    out_pad = a.get("output_padding", [0] * nd)
    if a.get("group", 1) != 1 or any(d != 1 for d in a.get("dilations", [1] * nd)) or "output_shape" in a:
        return False
    if a.get("auto_pad", b"NOTSET") not in (b"NOTSET", "NOTSET") or pads[:nd] != pads[nd:]:
        return False
    if nd < 2 or strides[-1] != strides[-2]:  # DepthToSpace interleaves the last two axes with one block size
        return False
    for k, s, p, op in zip(weight.shape[2:], strides, pads[:nd], out_pad):
        # Output length s * (n - 1) - 2p + k + op must be s * n, so every parity has n outputs.
        if s < 2 or k - 2 * p + op != s:
            return False
        for r in range(s):
            taps, lo = _axis_taps(k, s, p, r)
            if not taps or lo > 0:  # a positive smallest offset would need a negative pad
                return False
    return True


def _subpixel_nodes(node: onnx.NodeProto, weight: np.ndarray, bias: str | None, prefix: str) -> tuple[list, list]:
    """Nodes and initialisers that compute ``node`` (a decomposable ConvTranspose) from ordinary Convs."""
    a = _attrs(node)
    nd = weight.ndim - 2
    strides, pads = a["strides"], a.get("pads", [0] * 2 * nd)
    cout = weight.shape[1]
    x, y = node.input[0], node.output[0]
    nodes, inits, parts = [], [], []
    for residues in itertools.product(*(range(s) for s in strides)):
        axes = [_axis_taps(k, s, p, r) for k, s, p, r in zip(weight.shape[2:], strides, pads[:nd], residues)]
        size = [max(off for _, off in taps) - lo + 1 for taps, lo in axes]
        sub = np.zeros((cout, weight.shape[0], *size), dtype=weight.dtype)  # Conv layout [Cout, Cin, t...]
        for combo in itertools.product(*(taps for taps, _ in axes)):
            src = (slice(None), slice(None), *(k for k, _ in combo))
            dst = (slice(None), slice(None), *(off - lo for (_, off), (_, lo) in zip(combo, axes)))
            sub[dst] = weight[src].T  # ConvTranspose stores [Cin, Cout], Conv wants [Cout, Cin]
        name = f"{prefix}_w{''.join(map(str, residues))}"
        inits.append(numpy_helper.from_array(sub, name))
        out = f"{prefix}_y{''.join(map(str, residues))}"
        begin = [-lo for _, lo in axes]
        end = [t - 1 - b for t, b in zip(size, begin)]  # keeps each parity's output at the input length
        inputs = [x, name] + ([bias] if bias else [])
        nodes.append(helper.make_node("Conv", inputs, [out], name=out, kernel_shape=size, pads=begin + end))
        parts.append(out)
    # Interleave [N, prod(s) * Cout, *n] into [N, Cout, *(s * n)]. The last two axes go through DepthToSpace, which
    # onnxruntime runs ~2x faster than the equivalent element-wise 8-D Transpose; the leading axes (D of a 3-D
    # volume) through a Transpose whose innermost H x W block stays contiguous, i.e. a strided block copy.
    #   [N, s_1..s_L, sh*sw, C, n_1..n_L, H, W] -> [N, C, n_1, s_1, .., n_L, s_L, sh*sw, H, W]
    #   -> [-1, sh*sw, H, W] -> DepthToSpace -> [N, C, s*n ...]
    lead = nd - 2
    p = lambda n: f"{prefix}_{n}"  # noqa: E731
    const = lambda n, v: inits.append(numpy_helper.from_array(np.asarray(v, dtype=np.int64), p(n)))  # noqa: E731
    const("mid", [*strides[:lead], strides[-2] * strides[-1], cout])
    const("cout", [cout])
    const("strides", strides)
    const("block", [-1, strides[-2] * strides[-1]])
    for n, v in (("zero", 0), ("one", 1), ("two", 2), ("hw", 2 + lead), ("end", 2 + nd)):
        const(n, [v])
    perm = [0, lead + 2] + [v for i in range(lead) for v in (lead + 3 + i, 1 + i)] + [lead + 1, nd + 2 + lead - 1, nd + 2 + lead]
    nodes += [
        helper.make_node("Concat", parts, [p("cat")], axis=1),
        helper.make_node("Shape", [x], [p("shape")]),
        helper.make_node("Slice", [p("shape"), p("zero"), p("one")], [p("n")]),
        helper.make_node("Slice", [p("shape"), p("two"), p("end")], [p("sp")]),
        helper.make_node("Slice", [p("shape"), p("hw"), p("end")], [p("hw_in")]),
        helper.make_node("Mul", [p("sp"), p("strides")], [p("sp_out")]),
        helper.make_node("Concat", [p("n"), p("mid"), p("sp")], [p("shape_mid")], axis=0),
        helper.make_node("Concat", [p("block"), p("hw_in")], [p("shape_block")], axis=0),
        helper.make_node("Concat", [p("n"), p("cout"), p("sp_out")], [p("shape_out")], axis=0),
        helper.make_node("Reshape", [p("cat"), p("shape_mid")], [p("mid_t")]),
        helper.make_node("Transpose", [p("mid_t")], [p("lead_done")], perm=perm),
        helper.make_node("Reshape", [p("lead_done"), p("shape_block")], [p("blocks")]),
        helper.make_node("DepthToSpace", [p("blocks")], [p("d2s")], blocksize=strides[-1], mode="DCR"),
        helper.make_node("Reshape", [p("d2s"), p("shape_out")], [y]),
    ]
    for n in nodes:  # named after their outputs, so a profile attributes them to the layer they came from
        n.name = n.name or n.output[0]
    return nodes, inits


def rewrite_conv_transpose(model: onnx.ModelProto, min_rank: int = 3) -> tuple[onnx.ModelProto, int]:
    """Replace every decomposable ConvTranspose with >= ``min_rank`` spatial axes; returns (model, count).

    2-D ConvTranspose is left alone by default: onnxruntime runs it well enough (a few ms here).
    """
    graph = model.graph
    inits = {t.name: t for t in graph.initializer}
    new_nodes, added, count = [], [], 0
    for node in graph.node:
        w = inits.get(node.input[1]) if node.op_type == "ConvTranspose" and len(node.input) > 1 else None
        weight = numpy_helper.to_array(w) if w is not None else None
        if weight is None or weight.ndim - 2 < min_rank or not _decomposable(node, weight):
            new_nodes.append(node)
            continue
        bias = node.input[2] if len(node.input) > 2 and node.input[2] else None
        nodes, extra = _subpixel_nodes(node, weight, bias, f"{node.name or node.output[0]}_subpixel")
        new_nodes += nodes
        added += extra
        count += 1
    used = {i for n in new_nodes for i in n.input}
    keep = [t for t in graph.initializer if t.name in used]
    del graph.node[:]
    graph.node.extend(new_nodes)
    del graph.initializer[:]
    graph.initializer.extend(keep + added)
    return model, count


def optimize_file(src: str | Path, dst: str | Path) -> int:
    """Rewrite ``src`` into ``dst`` (metadata kept, plus ``graph_rewrites``); returns the number of nodes rewritten."""
    model = onnx.load(str(src))
    model, count = rewrite_conv_transpose(model)
    model.metadata_props.append(onnx.StringStringEntryProto(key="graph_rewrites", value=f"conv_transpose_subpixel:{count}"))
    onnx.checker.check_model(model)
    onnx.save(model, str(dst))
    return count


def max_difference(a: str | Path, b: str | Path, height: int, width: int, seed: int = 0) -> float:
    """max |disparity(a) - disparity(b)| in px on one random pair, both on onnxruntime's CPU provider."""
    import onnxruntime as ort

    rng = np.random.default_rng(seed)
    feeds = {k: rng.random((1, 3, height, width), dtype=np.float32) for k in ("left", "right")}
    outs = [ort.InferenceSession(str(p), providers=["CPUExecutionProvider"]).run(None, feeds)[0] for p in (a, b)]
    return float(np.abs(outs[0] - outs[1]).max())


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("src")
    p.add_argument("dst")
    p.add_argument("--verify", metavar="HxW", help="compare both graphs on a random pair of this size")
    args = p.parse_args(argv)
    count = optimize_file(args.src, args.dst)
    print(f"wrote {args.dst}: {count} ConvTranspose node(s) rewritten as sub-pixel Convs")
    if args.verify:
        h, w = (int(v) for v in args.verify.lower().split("x"))
        print(f"max |disparity difference| at {h}x{w}: {max_difference(args.src, args.dst, h, w):.2e} px")


if __name__ == "__main__":
    main()
