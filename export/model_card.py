"""Write the model card (``models/<name>.json``) of a trained, exported model.

    python -m export.model_card --checkpoint models/rresm_default.pt --onnx models/rresm_default.onnx \
        --log ~/runs/small/log.csv --eval synthetic=eval/synth/summary.json --eval middlebury=eval/mb/summary.json \
        --out models/rresm_default.json [--note "..."]

The card records what the runtime checks (each file's sha256 and size) and what a reader needs to trust the
numbers: config, parameter counts, training data and steps, wall time and machine, metrics beside SGBM's from the
same run, and the commands that reproduce them.
"""
from __future__ import annotations

import argparse
import csv
import json
import platform
from pathlib import Path

from .config import RRESMConfig
from .export_onnx import deployed_parameter_count
from .rresm import RRESM
from .train import file_sha256, load_checkpoint

# Where the paper and the release differ, what this project builds, and why (docs/model.md: "Paper vs release").
CHOICES = {
    "encoder": "trained at 0.3 x lr (release); the paper freezes it, but no pretrained MobileNetV4 file can be "
               "loaded here, so a frozen random encoder would be useless. freeze_encoder=True gives the paper's.",
    "groups": "release 32 for `rresm` (paper 16); 8 for `rresm_small`.",
    "mca": "release form: instance norm, max pooling + per-axis Linear, no sigmoid before the concat, two "
           "separate Mamba2 blocks (forward, backward) summed, sigmoid, split, sigmoid; no residual inside MCA.",
    "mamba2_scan": "exact single-chunk SSD closed form in plain tensor ops instead of the CUDA/Triton kernels "
                   "(identical maths; tested against the step-by-step recurrence).",
    "regression": "`rresm`: full-resolution trilinear upsample + softmax over 192 (release); `rresm_small`: "
                  "softmax at 1/4, the expectation within the most probable +-2 planes (+-8 px, a soft choice: no "
                  "pull towards the middle of the range by the tails, one surface and not their mean at a two-peaked "
                  "fuzzy boundary), a fixed [1 2 1]/4 blur at 1/4 (removes the period-8 checkerboard of the release's "
                  "k3 stride-2 ConvTranspose3d), then a learned convex upsampling (export/upsample.py, RAFT-Stereo's, "
                  "initialised as bilinear); 16x less memory than the release's (1 GB -> 63 MB of probabilities at "
                  "1024x1280).",
    "hfdo": "Haar filters are fixed buffers (release: frozen parameters, hence its 30.6 k count); omega = 0.3.",
    "loss": "each stage supervised on its own output (the release's in-place add put stage 2's loss on the "
            "refined map).",
    "pad_multiple": "32 (the encoder's stride); the release asks for multiples of 64.",
    "lr": "1e-3 constant (release); the paper says 1e-4.",
    "photometric_refinement": "beyond both: after HFDO a fixed full-resolution refinement (export/photometric.py): "
                              "15x15 zero-mean SAD of the 3x3-smoothed grey views at integer offsets -5..5 around d, "
                              "the least over the 5x5 window positions around each pixel, the softmax-weighted mean "
                              "of the per-offset parabola vertices (temperature 0.1 of each pixel's cost spread); "
                              "eval mode only, no weights.",
    "edge_snap": "beyond both: after the refinement a fixed edge snap (export/edge_snap.py): each disparity moves to "
                 "the mode of its neighbours' on a 5x5 grid 6 px apart, weighted by RGB similarity (sigma 0.1), by "
                 "the weighted mean and three mean-shift steps (8, 4, 2 px); eval mode only.",
    "training_disparities": "beyond both: focal lengths 130-1035 px in the synthetic data (disparities from ~3 px).",
}


def _log_rows(log_csv: Path) -> list[dict]:
    with open(log_csv, newline="") as f:
        return list(csv.DictReader(f))


def training_summary(log_csv: Path) -> dict:
    rows = _log_rows(log_csv)
    val = [(int(r["step"]), float(r["val_epe"])) for r in rows if r.get("val_epe")]
    return {
        "steps_logged": len(rows),
        "compute_seconds": round(sum(float(r["sec_per_step"]) for r in rows), 1),
        "final_loss_mean_last_100": round(sum(float(r["loss"]) for r in rows[-100:]) / max(len(rows[-100:]), 1), 4),
        "validation_epe_px": val,
    }


def validation_curve(log_csv: Path) -> dict:
    """A run's validation EPE against both steps and step time (cumulative ``sec_per_step``), for comparing configs
    trained by the same command on the same machine: at equal steps and at equal compute."""
    rows, seconds, curve = _log_rows(log_csv), 0.0, []
    for r in rows:
        seconds += float(r["sec_per_step"])
        if r.get("val_epe"):
            curve.append({"step": int(r["step"]), "compute_seconds": round(seconds, 1), "val_epe_px": float(r["val_epe"])})
    times = sorted(float(r["sec_per_step"]) for r in rows)
    return {"steps_logged": len(rows), "median_sec_per_step": times[len(times) // 2] if times else None,
            "validation": curve}


def build_card(ckpt_path: Path, onnx_path: Path | list[Path], log_csv: Path | None, evals: dict[str, Path], note: str,
               reproduce: dict[str, str] | None = None, wall_seconds: float | None = None,
               compare: dict[str, Path] | None = None, image_statistics: Path | None = None) -> dict:
    onnx_paths = onnx_path if isinstance(onnx_path, list) else [onnx_path]  # the graph for each runtime
    ckpt = load_checkpoint(ckpt_path)
    config = RRESMConfig.from_dict(ckpt["config"])
    model = RRESM(config)
    card = {
        "model_name": "RRESM",
        "config": config.to_dict(),
        "parameters": {"total": sum(p.numel() for p in model.parameters()), "deployed": deployed_parameter_count(model)},
        "training": {
            "data": ckpt.get("training_data"),
            "steps": ckpt.get("step"),
            "batch": ckpt.get("batch"),
            "crop": ckpt.get("crop"),
            "machine": f"{platform.processor() or platform.machine()}, {platform.system()}",
            "wall_seconds": wall_seconds,
            **(training_summary(log_csv) if log_csv else {}),
        },
        "graph_contract": {
            "inputs": "left, right: float32 [N, 3, H, W], RGB in [0, 1], H and W multiples of pad_multiple",
            "output": "disparity: float32 [N, 1, H, W], pixels, left view",
        },
        "files": {p.name: {"sha256": file_sha256(p), "bytes": p.stat().st_size} for p in (*onnx_paths, ckpt_path)},
        "metrics": {name: json.loads(Path(path).read_text()) for name, path in evals.items()},
        # Which config ships: the other configs' runs under the same command, beside this one's curve.
        "config_comparison": {name: validation_curve(path) for name, path in {
            **({config.name: log_csv} if log_csv and compare else {}), **(compare or {})}.items()},
        # How far the training images look from real frames (python -m export.image_statistics --json).
        "synthetic_vs_real": json.loads(image_statistics.read_text()) if image_statistics else None,
        "reproduce": reproduce or {},
        "paper_vs_release": CHOICES,
        "note": note,
    }
    return card


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--checkpoint", required=True, type=Path)
    p.add_argument("--onnx", required=True, type=Path, action="append",
                   help="an exported graph of the checkpoint (repeatable: one per runtime)")
    p.add_argument("--log", type=Path, default=None)
    p.add_argument("--eval", action="append", default=[], help="name=path/to/summary.json (rresm-eval output)")
    p.add_argument("--reproduce", action="append", default=[], help="name=command that reproduces a metric or file")
    p.add_argument("--wall-seconds", type=float, default=None, help="training wall time, measured by the caller")
    p.add_argument("--compare", action="append", default=[],
                   help="config=path/to/log.csv of another config trained by the same command (which config ships)")
    p.add_argument("--image-statistics", type=Path, default=None,
                   help="JSON of python -m export.image_statistics: rendered vs real image statistics")
    p.add_argument("--note", default="")
    p.add_argument("--out", required=True, type=Path)
    args = p.parse_args(argv)
    evals = dict(e.split("=", 1) for e in args.eval)
    card = build_card(args.checkpoint, args.onnx, args.log, {k: Path(v) for k, v in evals.items()}, args.note,
                      dict(r.split("=", 1) for r in args.reproduce), args.wall_seconds,
                      {k: Path(v) for k, v in (c.split("=", 1) for c in args.compare)}, args.image_statistics)
    args.out.write_text(json.dumps(card, indent=2) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
