"""Average the weights of checkpoints of one run (stochastic weight averaging over saved steps).

    python -m export.average_checkpoints OUT.pt RUN/keep/model_2200.pt RUN/keep/model_2300.pt ...

At a constant learning rate the checkpoints of one run scatter around a minimum, and single ones scored far apart
on real frames (Teddy 2.34-2.76 px between steps 100 apart); their mean sits nearer its centre. Float tensors are
averaged (BatchNorm statistics too); integer buffers (batch counters) and the metadata are the last checkpoint's.
"""
from __future__ import annotations

import argparse
from pathlib import Path

import torch

from .train import load_checkpoint, save_atomic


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


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("out", type=Path)
    p.add_argument("checkpoints", type=Path, nargs="+", help="model.pt or latest.pt files of one run, oldest first")
    args = p.parse_args(argv)
    averaged = average_checkpoints([load_checkpoint(c) for c in args.checkpoints])
    averaged.pop("optimizer", None)  # Adam's moments belong to one point, not to the mean
    save_atomic(averaged, args.out)
    print(f"wrote {args.out}: mean of {len(args.checkpoints)} checkpoints, step {averaged.get('step')}")


if __name__ == "__main__":
    main()
