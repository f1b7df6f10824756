"""Average the weights of checkpoints of one run (stochastic weight averaging over saved steps).

    python -m export.average_checkpoints OUT.pt RUN/keep/model_2200.pt RUN/keep/model_2300.pt ... \
        [--set refine_window=15 --set refine_temperature=0.1 --set snap_radius=12] [--half]

At a constant learning rate the checkpoints of one run scatter around a minimum, and single ones scored far apart
on real frames (Teddy 2.34-2.76 px between steps 100 apart); their mean sits nearer its centre. Float tensors are
averaged (BatchNorm statistics too); integer buffers (batch counters) and the metadata are the last checkpoint's.
``--set`` changes the settings of the photometric refinement and the edge snap in the written config: those
stages have no weights and run in eval mode only, so training never saw them and they can be chosen here, on the
averaged weights. ``--half`` writes the floating-point tensors as float16 (the shipped checkpoint: half the file;
training and export read it back into float32 parameters).
"""
from __future__ import annotations

import argparse
from pathlib import Path

import torch

from .config import RRESMConfig
from .train import config_changes, load_checkpoint, save_atomic

EVAL_ONLY_PREFIXES = ("refine_", "snap_")


def average_checkpoints(checkpoints: list[dict]) -> dict:
    """The last checkpoint with each floating-point tensor of its state dict replaced by the mean over all."""
    if not checkpoints:
        raise ValueError("no checkpoints to average")
    configs = {repr(sorted(c["config"].items())) for c in checkpoints}
    if len(configs) != 1:
        raise ValueError("the checkpoints have different configs")
    last = checkpoints[-1]["state_dict"]
    state = {k: torch.stack([c["state_dict"][k].float() for c in checkpoints]).mean(0).to(v.dtype)
             if v.is_floating_point() else v for k, v in last.items()}
    return {**checkpoints[-1], "state_dict": state}


def half_precision(checkpoint: dict) -> dict:
    """``checkpoint`` with each floating-point tensor of its state dict stored as float16 and no optimizer state.

    ``load_state_dict`` copies into the model's float32 parameters, so a run resumed from it starts from the weights
    rounded to float16's 11-bit mantissa (relative change at most 2^-11) with a fresh Adam."""
    state = {k: v.half() if v.is_floating_point() else v for k, v in checkpoint["state_dict"].items()}
    return {k: v for k, v in checkpoint.items() if k != "optimizer"} | {"state_dict": state}


def with_eval_settings(checkpoint: dict, assignments: list[str]) -> dict:
    """``checkpoint`` with ``FIELD=VALUE`` applied to its config; only the fixed stages' fields (no weights)."""
    config = RRESMConfig.from_dict(checkpoint["config"])
    for item in assignments:
        if not item.startswith(EVAL_ONLY_PREFIXES):
            raise SystemExit(f"--set {item}: only the fixed stages' eval-only fields (refine_*, snap_*) change here")
    changes = config_changes(assignments, config)
    return {**checkpoint, "config": {**checkpoint["config"], **changes}}


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("out", type=Path)
    p.add_argument("checkpoints", type=Path, nargs="+", help="model.pt or latest.pt files of one run, oldest first")
    p.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                   help="a setting of the fixed stages (refine_*, snap_*) for the written config; repeatable")
    p.add_argument("--half", action="store_true", help="store the weights as float16 (the shipped checkpoint)")
    args = p.parse_args(argv)
    averaged = with_eval_settings(average_checkpoints([load_checkpoint(c) for c in args.checkpoints]), args.set)
    averaged.pop("optimizer", None)  # Adam's moments belong to one point, not to the mean
    if args.half:
        averaged = half_precision(averaged)
    save_atomic(averaged, args.out)
    print(f"wrote {args.out}: mean of {len(args.checkpoints)} checkpoints, step {averaged.get('step')}")


if __name__ == "__main__":
    main()
