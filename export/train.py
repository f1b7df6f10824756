"""Train a named RRESM config on a mix of data sources.

    python -m export.train --config rresm_small --data synthetic:20000 --steps 2000 --out ~/runs/small
    torchrun --nproc-per-node 4 -m export.train --config rresm --data scared:/data/scared ...   (DDP)

Checkpoints (``latest.pt``, resumable, and ``model.pt``, weights + config) go to ``--out``, with a CSV log
(``log.csv``: step, losses, learning rate, seconds per step, validation EPE). Loading uses
``torch.load(weights_only=True)`` only.
"""
from __future__ import annotations

import argparse
import csv
import hashlib
import math
import os
import random
import time
from contextlib import nullcontext
from dataclasses import fields
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist
from torch.utils.data import DataLoader, Dataset, DistributedSampler

from .config import RRESMConfig, get_config
from .loss import stage_losses
from .rresm import RRESM


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)


def load_checkpoint(path: str | Path) -> dict:
    """A checkpoint saved by this module: tensors, numbers, strings and the config as a plain dict."""
    return torch.load(path, map_location="cpu", weights_only=True)


def build_model(ckpt_or_config) -> RRESM:
    """RRESM from a config name, a config, or a checkpoint dict (``{"config": ..., "state_dict": ...}``)."""
    if isinstance(ckpt_or_config, str):
        return RRESM(get_config(ckpt_or_config))
    if isinstance(ckpt_or_config, RRESMConfig):
        return RRESM(ckpt_or_config)
    model = RRESM(RRESMConfig.from_dict(ckpt_or_config["config"]))
    model.load_state_dict(ckpt_or_config["state_dict"])
    return model


def file_sha256(path: str | Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def bf16_autocast_helps() -> bool:
    """bf16 autocast on CPUs with native bf16 (AVX512-BF16 / AMX) roughly halves 3D-conv time; elsewhere it is slower."""
    try:
        return torch.backends.cpu.get_cpu_capability() in ("AVX512", "AVX512_BF16", "AMX") and torch.ops.mkldnn._is_mkldnn_bf16_supported()
    except (AttributeError, RuntimeError):
        return False


def autocast_context(device: torch.device, bf16: bool):
    if not bf16:
        return nullcontext()
    return torch.autocast(device.type, dtype=torch.bfloat16)


@torch.no_grad()
def validate(model: RRESM, data: Dataset, device: torch.device, bf16: bool, max_disp: int) -> float:
    """Mean end-point error (px) of the refined output over 0 < gt < max_disp, pixels pooled over the set."""
    was_training = model.training
    model.eval()
    err, count = 0.0, 0
    for i in range(len(data)):
        item = data[i]
        left, right = item["left"][None].to(device), item["right"][None].to(device)
        gt = item["disparity"].to(device)
        with autocast_context(device, bf16):
            pred = model(left, right)[0, 0].float()
        mask = (gt > 0) & (gt < max_disp)
        err += float((pred[mask] - gt[mask]).abs().sum())
        count += int(mask.sum())
    model.train(was_training)
    return err / max(count, 1)


def replica_max_difference(model: torch.nn.Module) -> float:
    """Largest |difference| of any parameter between this process and the others (DDP must keep it at 0)."""
    flat = torch.cat([p.detach().float().flatten() for p in model.parameters()])
    gathered = [torch.empty_like(flat) for _ in range(dist.get_world_size())]
    dist.all_gather(gathered, flat)
    return max(float((g - flat).abs().max()) for g in gathered)


def save_atomic(obj: dict, path: Path) -> None:
    tmp = path.with_suffix(path.suffix + ".part")
    torch.save(obj, tmp)
    os.replace(tmp, path)


class CsvLog:
    """The run's ``log.csv``, one row a step; only the process that writes it (rank 0) opens it.

    Resuming from step ``start_step`` drops the rows a run wrote after its last checkpoint (they are redone); a run
    from step 0 starts the file afresh with the header. Used as a context manager it closes the file however the
    run ends (a non-finite loss raises ``FloatingPointError``).

    Args:
        path: the CSV file.
        start_step: the step the run starts from (0, or the resumed checkpoint's).
        enabled: False for the processes that do not write (DDP ranks other than 0).
    """

    HEADER = ("step", "loss", "loss_pred0", "loss_pred1", "loss_refined", "lr", "sec_per_step", "val_epe")

    def __init__(self, path: Path, start_step: int, enabled: bool = True) -> None:
        self.file = None
        if not enabled:
            return
        fresh = start_step == 0 or not path.exists()
        if not fresh:
            with open(path, newline="") as f:
                rows = list(csv.reader(f))
            kept = rows[:1] + [r for r in rows[1:] if r and int(r[0]) <= start_step]
            with open(path, "w", newline="") as f:
                csv.writer(f).writerows(kept)
        self.file = open(path, "w" if fresh else "a", newline="")
        self.writer = csv.writer(self.file)
        if fresh:
            self.writer.writerow(self.HEADER)

    def write(self, row: list) -> None:
        if self.file is not None:
            self.writer.writerow(row)
            self.file.flush()

    def close(self) -> None:
        if self.file is not None:
            self.file.close()
            self.file = None

    def __enter__(self) -> "CsvLog":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def setup_distributed() -> tuple[bool, int, int, int]:
    """(distributed, rank, world size, local rank): a DDP process group where torchrun's variables are set (NCCL on
    GPUs, gloo on CPUs), else one process."""
    if not ("RANK" in os.environ and "WORLD_SIZE" in os.environ):
        return False, 0, 1, 0
    dist.init_process_group("nccl" if torch.cuda.is_available() else "gloo")
    return True, dist.get_rank(), dist.get_world_size(), int(os.environ.get("LOCAL_RANK", 0))


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", default="rresm_small", help="named config (export/config.py)")
    p.add_argument("--data", default="synthetic:20000", help="data spec, e.g. synthetic:20000,folder:/path,scared:/path")
    p.add_argument("--val", default="synthetic-val:16", help="validation spec (synthetic-val uses a held-out seed)")
    p.add_argument("--steps", type=int, default=1000)
    p.add_argument("--batch", type=int, default=2, help="per process")
    p.add_argument("--crop", default="256x512", help="HxW random crop")
    p.add_argument("--lr", type=float, default=1e-3, help="release 1e-3, paper 1e-4")
    p.add_argument("--out", required=True, help="checkpoint folder (keep it outside the repository)")
    p.add_argument("--resume", default=None, help="latest.pt to continue, or a model.pt to start from")
    p.add_argument("--val-every", type=int, default=200)
    p.add_argument("--save-every", type=int, default=100)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--workers", type=int, default=1)
    p.add_argument("--bf16", choices=("auto", "on", "off"), default="auto")
    p.add_argument("--threads", type=int, default=0, help="torch intra-op threads (0: torch's default)")
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                   help="change a config field of --config or of the resumed checkpoint (e.g. upsample=convex); "
                        "modules the change adds start from their own initialisation, with a fresh optimizer")
    return p.parse_args(argv)


def config_changes(assignments: list[str], config) -> dict:
    """``FIELD=VALUE`` strings -> {field: value}, each value of the field's current type."""
    known = {f.name for f in fields(config)}
    changes = {}
    for item in assignments:
        name, sep, text = item.partition("=")
        if not sep or name not in known or name == "name":
            raise SystemExit(f"--set {item}: expected FIELD=VALUE with FIELD one of {', '.join(sorted(known - {'name'}))}")
        current = getattr(config, name)
        if isinstance(current, bool):
            if text not in ("true", "false"):
                raise SystemExit(f"--set {item}: {name} is true or false")
            changes[name] = text == "true"
        else:
            try:
                changes[name] = type(current)(text)
            except ValueError:
                raise SystemExit(f"--set {item}: {name} takes {type(current).__name__} values") from None
    return changes


def _model_and_optimizer(args: argparse.Namespace, device: torch.device,
                         distributed: bool) -> tuple[RRESMConfig, RRESM, torch.optim.Optimizer, int]:
    """(config, model, Adam, start step): the config named or the resumed checkpoint's, with ``--set`` applied; a
    latest.pt also brings its step and Adam's moments (the learning rate stays this command's)."""
    config = get_config(args.config)
    start_step, ckpt = 0, None
    if args.resume:
        ckpt = load_checkpoint(args.resume)
        config = type(config).from_dict(ckpt["config"])
    config = config.with_(**config_changes(args.set, config))
    model = RRESM(config).to(device)
    if device.type == "cuda" and distributed:
        model = torch.nn.SyncBatchNorm.convert_sync_batchnorm(model)  # the release's SyncBN
    optimizer = torch.optim.Adam(model.parameter_groups(args.lr), betas=(0.9, 0.999))
    if ckpt is not None:
        missing, unexpected = model.load_state_dict(ckpt["state_dict"], strict=False)
        if unexpected or (missing and not args.set):
            raise SystemExit(f"{args.resume}: does not fit config {config.name} (missing {missing[:3]}, "
                             f"unexpected {unexpected[:3]})")
        if "optimizer" in ckpt:  # a latest.pt: continue where it stopped
            start_step = int(ckpt["step"])
        if "optimizer" in ckpt and not missing:
            optimizer.load_state_dict(ckpt["optimizer"])
            # Adam's moments carry over, the learning rate is this command's: that is how a run is stepped down.
            for group, fresh in zip(optimizer.param_groups, model.parameter_groups(args.lr)):
                group["lr"] = fresh["lr"]
    return config, model, optimizer, start_step


def _loader(args: argparse.Namespace, train_set, start_step: int, world: int, rank: int,
            distributed: bool) -> tuple[DataLoader, DistributedSampler | None]:
    # The data order's seed moves with the start step: a resumed run draws new samples instead of replaying the
    # first ones of the original order, and is still deterministic for (seed, checkpoint).
    order_seed = args.seed + start_step
    sampler = DistributedSampler(train_set, num_replicas=world, rank=rank, seed=order_seed) if distributed else None
    loader = DataLoader(
        train_set, batch_size=args.batch, shuffle=sampler is None, sampler=sampler, num_workers=args.workers,
        drop_last=True, generator=torch.Generator().manual_seed(order_seed), persistent_workers=args.workers > 0,
    )
    return loader, sampler


def train(args: argparse.Namespace) -> Path:
    distributed, rank, world, local_rank = setup_distributed()
    device = torch.device(f"cuda:{local_rank}" if torch.cuda.is_available() else "cpu")
    if args.threads:
        torch.set_num_threads(args.threads)
    seed_everything(args.seed + rank)
    out = Path(args.out).expanduser()
    out.mkdir(parents=True, exist_ok=True)

    from .datasets import build_dataset  # torch + data deps only when training

    crop = tuple(int(v) for v in args.crop.lower().split("x"))
    config, model, optimizer, start_step = _model_and_optimizer(args, device, distributed)
    ddp = (torch.nn.parallel.DistributedDataParallel(model, device_ids=[local_rank] if device.type == "cuda" else None)
           if distributed else model)

    bf16 = args.bf16 == "on" or (args.bf16 == "auto" and device.type == "cpu" and bf16_autocast_helps())
    train_set = build_dataset(args.data, crop=crop, seed=args.seed, train=True)
    val_set = build_dataset(args.val, crop=crop, seed=args.seed, train=False) if args.val and rank == 0 else None
    loader, sampler = _loader(args, train_set, start_step, world, rank, distributed)

    progress = None
    if rank == 0 and not args.no_progress:
        from tqdm import tqdm

        progress = tqdm(total=args.steps, initial=start_step, unit="step", dynamic_ncols=True)

    def checkpoint(step: int, **extra) -> None:
        state = {"config": config.to_dict(), "state_dict": model.state_dict(), "step": step, **extra}
        save_atomic({**state, "optimizer": optimizer.state_dict()}, out / "latest.pt")
        save_atomic({**state, "training_data": args.data, "crop": list(crop), "batch": args.batch * world}, out / "model.pt")

    with CsvLog(out / "log.csv", start_step, enabled=rank == 0) as log:
        step, epoch = start_step, 0
        ddp.train()
        while step < args.steps:
            if sampler is not None:
                sampler.set_epoch(epoch)
            for batch in loader:
                if step >= args.steps:
                    break
                t0 = time.perf_counter()
                left, right = batch["left"].to(device), batch["right"].to(device)
                gt = batch["disparity"].to(device)
                with autocast_context(device, bf16):
                    pred = ddp(left, right)
                loss, parts = stage_losses(pred, gt, config.max_disparity)
                optimizer.zero_grad(set_to_none=True)
                loss.backward()
                optimizer.step()
                step += 1
                dt = time.perf_counter() - t0
                if rank == 0:
                    val_epe = ""
                    if val_set is not None and (step % args.val_every == 0 or step == args.steps):
                        val_epe = f"{validate(model, val_set, device, bf16, config.max_disparity):.4f}"
                    log.write([step, f"{float(loss.detach()):.4f}", *(f"{float(p.detach()):.4f}" for p in parts),
                               optimizer.param_groups[0]["lr"], f"{dt:.3f}", val_epe])
                    if step % args.save_every == 0 or step == args.steps:
                        checkpoint(step)
                    if progress is not None:
                        progress.set_postfix(loss=f"{float(loss.detach()):.3f}",
                                             **({"val_epe": val_epe} if val_epe else {}))
                        progress.update(1)
                if not math.isfinite(float(loss.detach())):
                    raise FloatingPointError(f"loss became {float(loss.detach())} at step {step}")
            epoch += 1
        extra = {"replica_max_abs_diff": replica_max_difference(model)} if distributed else {}
        if rank == 0:
            checkpoint(step, **extra)
    if progress is not None:
        progress.close()
    if distributed:
        dist.barrier()
        dist.destroy_process_group()
    return out / "model.pt"


def main(argv: list[str] | None = None) -> None:
    train(parse_args(argv))


if __name__ == "__main__":
    main()
