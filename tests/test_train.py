"""One training step for each named config, checkpoint/resume, and DDP over two CPU processes (gloo)."""
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from export.config import CONFIGS, get_config
from export.loss import stage_losses
from export.rresm import Predictions, RRESM
from export.train import CsvLog, config_changes, load_checkpoint, main as train_main

REPO = Path(__file__).resolve().parents[1]


def test_loss_masks_and_weights_each_stage():
    gt = torch.tensor([[[0.0, 10.0, 200.0, 20.0]]])  # 0 and >= 192 are not supervised
    p0 = torch.tensor([[[[5.0, 10.5, 0.0, 20.0]]]])
    p1 = torch.tensor([[[[5.0, 13.0, 0.0, 20.0]]]])
    p2 = torch.tensor([[[[5.0, 10.0, 0.0, 22.0]]]])
    total, parts = stage_losses(Predictions(p0, p1, p2), gt, 192)
    # smooth-L1 (beta 1) by hand: stage 0 (0.125 + 0) / 2, stage 1 (2.5 + 0) / 2, stage 2 (0 + 1.5) / 2
    expected = [0.0625, 1.25, 0.75]
    assert [float(p) for p in parts] == pytest.approx(expected)
    assert float(total) == pytest.approx(sum(expected) / 3)


@pytest.mark.parametrize("name", list(CONFIGS))
def test_one_training_step_changes_the_weights(name):
    torch.manual_seed(0)
    model = RRESM(get_config(name)).train()
    opt = torch.optim.Adam(model.parameter_groups(1e-3))
    before = {k: v.clone() for k, v in model.state_dict().items()}
    left, right = torch.rand(1, 3, 64, 128), torch.rand(1, 3, 64, 128)
    gt = torch.full((1, 64, 128), 12.0)
    loss, _ = stage_losses(model(left, right), gt, 192)
    loss.backward()
    assert all(p.grad is not None and torch.isfinite(p.grad).all() for p in model.parameters() if p.requires_grad)
    opt.step()
    after = model.state_dict()
    assert torch.isfinite(loss)
    for prefix in ("feature.encoder.conv_stem", "aggregation.hourglass.mca1.mamba.fwd.mixer.A_log", "hfdo.proj", "head0"):
        key = next(k for k in after if k.startswith(prefix))
        assert not torch.equal(before[key], after[key]), key


def _train_args(out: Path, steps: int) -> list[str]:
    return ["--config", "rresm_small", "--data", "synthetic:8", "--val", "synthetic-val:1", "--steps", str(steps),
            "--batch", "1", "--crop", "64x128", "--out", str(out), "--save-every", "1", "--val-every", "2",
            "--workers", "0", "--no-progress", "--bf16", "off"]


def test_checkpoint_resume_and_log(tmp_path):
    train_main(_train_args(tmp_path, 2))
    ckpt = load_checkpoint(tmp_path / "latest.pt")
    assert ckpt["step"] == 2 and "optimizer" in ckpt
    with open(tmp_path / "log.csv", "a") as f:  # a row a killed run wrote after its last checkpoint
        f.write("3,9.0,9.0,9.0,9.0,0.001,1.0,\n")
    train_main(_train_args(tmp_path, 3) + ["--resume", str(tmp_path / "latest.pt"), "--lr", "2.5e-4"])
    resumed = load_checkpoint(tmp_path / "latest.pt")
    assert resumed["step"] == 3 and load_checkpoint(tmp_path / "model.pt")["step"] == 3
    # The resuming command's learning rate wins over the checkpoint's (encoder group at its 0.3 x scale).
    lrs = [g["lr"] for g in resumed["optimizer"]["param_groups"]]
    assert lrs[0] == pytest.approx(2.5e-4) and lrs[1] == pytest.approx(2.5e-4 * get_config("rresm_small").encoder_lr_scale)
    rows = (tmp_path / "log.csv").read_text().strip().splitlines()
    assert rows[-1].split(",")[5] == "0.00025"
    assert rows[0].startswith("step,loss") and [r.split(",")[0] for r in rows[1:]] == ["1", "2", "3"]
    assert rows[2].split(",")[-1] != ""  # validation EPE at step 2


def test_csv_log_is_written_by_one_process_and_closed_however_the_run_ends(tmp_path):
    path = tmp_path / "log.csv"
    path.write_text("step,loss\n1,0.5\n2,0.4\n3,0.3\n")
    with CsvLog(path, start_step=0, enabled=False) as other_rank:  # a DDP rank other than 0: never opens it
        other_rank.write([9, 9.0])
    assert path.read_text() == "step,loss\n1,0.5\n2,0.4\n3,0.3\n"
    with pytest.raises(FloatingPointError):
        with CsvLog(path, start_step=2) as log:  # resumed at step 2: row 3 is redone
            log.write([3, 0.25])
            raise FloatingPointError("loss became nan")
    assert log.file is None
    assert path.read_text().splitlines() == ["step,loss", "1,0.5", "2,0.4", "3,0.25"]
    with CsvLog(path, start_step=0) as fresh:
        fresh.write([1, 0.9])
    assert path.read_text().splitlines() == [",".join(CsvLog.HEADER), "1,0.9"]


def test_ddp_two_cpu_processes_keep_weights_equal(tmp_path):
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(REPO)}
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc-per-node", "2", "--master-port", "29533",
           "-m", "export.train", *_train_args(tmp_path, 2)]
    result = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr[-2000:]
    ckpt = load_checkpoint(tmp_path / "model.pt")
    assert ckpt["step"] == 2 and ckpt["batch"] == 2
    assert ckpt["replica_max_abs_diff"] == 0.0


def test_resumed_run_draws_new_samples(tmp_path, monkeypatch):
    """A resumed run continues the data stream: it must not replay the samples the run started with."""
    import export.datasets as datasets

    seen: list[int] = []
    build = datasets.build_dataset

    class Recording(torch.utils.data.Dataset):
        def __init__(self, inner):
            self.inner = inner

        def __len__(self):
            return len(self.inner)

        def __getitem__(self, i):
            seen.append(int(i))
            return self.inner[i]

    monkeypatch.setattr(datasets, "build_dataset",
                        lambda spec, **kw: Recording(build(spec, **kw)) if kw.get("train") else build(spec, **kw))
    # 1000 samples (rendered on demand): with 8, seeds 0 and 2 happen to start alike.
    args = lambda out, steps: [("synthetic:1000" if a == "synthetic:8" else a) for a in _train_args(out, steps)]  # noqa: E731
    train_main(args(tmp_path / "a", 2))
    first = seen[:2]  # the loop fetches one batch more than it trains on before it stops
    seen.clear()
    train_main(args(tmp_path / "a", 4) + ["--resume", str(tmp_path / "a" / "latest.pt")])
    assert len(first) == 2 and seen[:2] != first
    seen.clear()
    train_main(args(tmp_path / "b", 2))
    assert seen[:2] == first  # and the order is still deterministic for a seed


def test_config_changes_take_each_fields_type():
    config = get_config("rresm_small")
    assert config_changes(["upsample=bilinear", "regression_window=0", "omega=0.5", "use_mca=false"], config) == {
        "upsample": "bilinear", "regression_window": 0, "omega": 0.5, "use_mca": False}
    for bad in ("upsample", "nonsense=1", "name=x", "regression_window=two", "use_mca=yes"):
        with pytest.raises(SystemExit, match="--set"):
            config_changes([bad], config)


def test_resume_with_a_new_module_keeps_the_trained_weights(tmp_path):
    """A bilinear checkpoint resumed with upsample=convex: the old weights carry over, the upsampler starts as
    bilinear interpolation, the step count goes on and the optimizer starts afresh."""
    start = tmp_path / "bilinear"
    train_main(_train_args(start, 1) + ["--set", "upsample=bilinear"])
    old = load_checkpoint(start / "latest.pt")
    assert old["config"]["upsample"] == "bilinear"
    grown = tmp_path / "convex"
    train_main(_train_args(grown, 2) + ["--resume", str(start / "latest.pt"), "--set", "upsample=convex", "--lr", "0"])
    new = load_checkpoint(grown / "latest.pt")
    assert new["step"] == 2 and new["config"]["upsample"] == "convex"
    assert any(k.startswith("head1.upsample.") for k in new["state_dict"])
    shared = [k for k in old["state_dict"] if "num_batches_tracked" not in k and "running_" not in k]
    assert all(torch.equal(old["state_dict"][k], new["state_dict"][k]) for k in shared)  # lr 0: nothing moved
    with pytest.raises(SystemExit, match="does not fit"):  # weights the config has no place for
        train_main(_train_args(tmp_path / "strict", 3) + ["--resume", str(grown / "latest.pt"), "--set",
                                                          "upsample=bilinear"])


def test_averaged_checkpoint_is_the_elementwise_mean(tmp_path):
    from export.average_checkpoints import average_checkpoints, main as average_main

    config = get_config("rresm_small").to_dict()
    a = {"config": config, "step": 1, "state_dict": {"w": torch.tensor([1.0, 2.0]), "n": torch.tensor(3)}}
    b = {"config": config, "step": 2, "state_dict": {"w": torch.tensor([3.0, 6.0]), "n": torch.tensor(5)}}
    mean = average_checkpoints([a, b])
    assert torch.equal(mean["state_dict"]["w"], torch.tensor([2.0, 4.0])) and int(mean["state_dict"]["n"]) == 5
    assert mean["step"] == 2
    with pytest.raises(ValueError, match="configs"):
        average_checkpoints([a, {**b, "config": {**config, "upsample": "bilinear"}}])
    for name, ck in (("a.pt", a), ("b.pt", {**b, "optimizer": {"state": {}}})):
        torch.save(ck, tmp_path / name)
    average_main([str(tmp_path / "m.pt"), str(tmp_path / "a.pt"), str(tmp_path / "b.pt")])
    written = load_checkpoint(tmp_path / "m.pt")
    assert "optimizer" not in written and torch.equal(written["state_dict"]["w"], torch.tensor([2.0, 4.0]))
    assert written["config"] == config


def test_averaging_sets_only_the_fixed_stages_eval_settings(tmp_path):
    from export.average_checkpoints import main as average_main

    old = {k: v for k, v in get_config("rresm_small").to_dict().items()
           if k not in ("refine_temperature", "snap_radius")}  # older runs
    torch.save({"config": old, "step": 1, "state_dict": {"w": torch.tensor([1.0])}}, tmp_path / "a.pt")
    average_main([str(tmp_path / "m.pt"), str(tmp_path / "a.pt"), "--set", "refine_window=15",
                  "--set", "refine_temperature=0.1", "--set", "snap_radius=12"])
    written = load_checkpoint(tmp_path / "m.pt")["config"]
    assert written == {**old, "refine_window": 15, "refine_temperature": 0.1, "snap_radius": 12}
    assert isinstance(written["refine_window"], int)
    with pytest.raises(SystemExit, match="refine_"):
        average_main([str(tmp_path / "n.pt"), str(tmp_path / "a.pt"), "--set", "groups=4"])
    with pytest.raises(SystemExit, match="refine_window takes int values"):
        average_main([str(tmp_path / "n.pt"), str(tmp_path / "a.pt"), "--set", "refine_window=wide"])
