"""Where an RRESM graph spends its time on onnxruntime: the per-node profile, grouped by op type and by model part.

    python -m rresm_infer.tools.profile MODEL.onnx [--size 512x640] [--runs 3] [--threads N]

Parts are read off the exporter's node names (``/model/<module>/...``): feature net, 3-D hourglass convs,
MCA/Mamba2, regression head, convex upsampling, HFDO, photometric refinement, edge snap, and "layout" for
onnxruntime's own NCHWc reorders. Ops of RRESM's own methods carry no module name; where they sit in the graph
says what they are (:func:`unscoped_parts`). Each Conv-like node's GFLOP/s joins the profile with
``rresm_infer.tools.flops`` (nodes onnxruntime fused or renamed keep their share under their op type).
"""
from __future__ import annotations

import argparse
import json
import tempfile
from collections import Counter
from pathlib import Path

import numpy as np

from . import require_onnx

# Node-name prefixes of each part, after an optional "/model" (graphs traced through RRESM.forward have it, those
# traced through forward_with_confidence do not). The box means and pre-smoothing are the refinement's submodules.
PARTS = (
    ("mca/mamba2", "/mca"),
    ("regression", "/head"),
    ("convex upsampling", "/upsample/"),
    ("hfdo", "/hfdo/"),
    ("photometric refinement", "/refine/"),
    ("photometric refinement", "/box"),
    ("photometric refinement", "/presmooth"),
    ("edge snap", "/snap/"),
    ("3-D hourglass", "/aggregation/"),
    ("feature net", "/feature/"),
)


def _local(node: str) -> str:
    return node[len("/model"):] if node.startswith("/model/") else node


def unscoped_parts(names: list[str]) -> dict[str, str]:
    """{name: part} for the graph's nodes (in graph order) that no module names: RRESM's own ops. The trace keeps
    the order of execution, so those before the 3-D hourglass are the correlation loop, those after HFDO (or after
    the last head node, without HFDO) the photometric refinement's arithmetic, and those between the regression's
    (soft-argmin, confidence)."""
    local = [_local(n) for n in names]
    first_hourglass = next((i for i, n in enumerate(local) if n.startswith("/aggregation/")), len(local))
    last_scoped = [i for i, n in enumerate(local) if n.startswith(("/hfdo/", "/head", "/upsample/"))]
    after = max(last_scoped, default=len(local))
    out: dict[str, str] = {}
    for i, (name, n) in enumerate(zip(names, local)):
        if n.startswith("/") and n.count("/") == 1:
            out[name] = ("cost volume" if i < first_hourglass else
                         "photometric refinement" if i > after else "regression")
    return out


def part_of(node: str, op: str, unscoped: dict[str, str] | None = None) -> str:
    """The model part of a profiled node, by its name (``unscoped``: :func:`unscoped_parts` of the graph)."""
    name = _local(node)
    for part, key in PARTS:
        if key == "/mca" and key in name or name.startswith(key):
            return part
    if op in ("ReorderInput", "ReorderOutput"):
        return "layout"
    if unscoped and node in unscoped:
        return unscoped[node]
    if name.startswith("/") and name.count("/") == 1:  # a node onnxruntime made: no graph position to go by
        return "cost volume" if unscoped is None else "other"
    return "other"


def profile(model: str | Path, height: int, width: int, runs: int = 3, threads: int | None = None) -> dict:
    """Mean ms per run by op type, by part, and for the 15 slowest nodes (with GFLOP/s where counted)."""
    import onnxruntime as ort

    from .flops import node_flops

    with tempfile.TemporaryDirectory() as tmp:
        options = ort.SessionOptions()
        options.enable_profiling = True
        options.profile_file_prefix = str(Path(tmp) / "ort")
        options.log_severity_level = 3
        if threads:
            options.intra_op_num_threads = threads
        session = ort.InferenceSession(str(model), options, providers=["CPUExecutionProvider"])
        rng = np.random.default_rng(0)
        feeds = {k: rng.random((1, 3, height, width), dtype=np.float32) for k in ("left", "right")}
        session.run(None, feeds)  # warm-up, excluded below by counting only the last ``runs`` runs' events
        for _ in range(runs):
            session.run(None, feeds)
        events = json.loads(Path(session.end_profiling()).read_text())
    graph = require_onnx().load(str(model))
    unscoped = unscoped_parts([n.name for n in graph.graph.node])
    run_starts = sorted(e["ts"] for e in events if e.get("cat") == "Session" and e["name"] == "model_run")
    first = run_starts[-runs] if len(run_starts) >= runs else 0
    by_op: Counter[str] = Counter()
    by_part: Counter[str] = Counter()
    by_node: Counter[str] = Counter()
    ops: dict[str, str] = {}
    for e in events:
        if e.get("cat") != "Node" or not e["name"].endswith("_kernel_time") or e["ts"] < first:
            continue
        node, op = e["name"][: -len("_kernel_time")], e["args"].get("op_name", "?")
        ms = e["dur"] / 1e3 / runs
        by_op[op] += ms
        by_part[part_of(node, op, unscoped)] += ms
        by_node[node] += ms
        ops[node] = op
    flops = node_flops(graph, height, width)
    total = sum(by_op.values())
    top = []
    for node, ms in by_node.most_common(15):
        f = flops.get(node, (None, None))[1]
        top.append({"node": node, "op": ops[node], "ms": ms, "gflops_per_s": f / ms / 1e6 if f else None})
    share = lambda c: {k: {"ms": v, "share": v / total} for k, v in c.most_common()}  # noqa: E731
    return {"size": [height, width], "kernel_ms": total, "by_op": share(by_op), "by_part": share(by_part), "top_nodes": top}


def format_profile(p: dict) -> str:
    lines = [f"{p['size'][0]}x{p['size'][1]}: {p['kernel_ms']:.0f} ms of kernels per run"]
    for title, key in (("by part", "by_part"), ("by op type", "by_op")):
        lines.append(f"  {title}:")
        lines += [f"    {k:<24} {v['ms']:8.1f} ms {100 * v['share']:5.1f} %" for k, v in list(p[key].items())[:12]]
    lines.append("  slowest nodes:")
    for n in p["top_nodes"]:
        g = f"{n['gflops_per_s']:6.1f} GFLOP/s" if n["gflops_per_s"] else ""
        lines.append(f"    {n['node'][-70:]:<70} {n['op']:<14} {n['ms']:7.1f} ms {g}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("model")
    ap.add_argument("--size", default="512x640", help="HxW[,HxW...]")
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--json", type=Path)
    args = ap.parse_args(argv)
    require_onnx("python -m rresm_infer.tools.profile")
    out = []
    for s in args.size.split(","):
        h, w = (int(v) for v in s.lower().split("x"))
        out.append(profile(args.model, h, w, args.runs, args.threads))
        print(format_profile(out[-1]))
    if args.json:
        args.json.write_text(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
