import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import cv2
import numpy as np
import pytest
from click.testing import CliRunner

from rresm_infer.cli import main

REPO = Path(__file__).parents[1]


@pytest.fixture
def calib_file(tmp_path, toy_calibration):
    path = tmp_path / "cam.yaml"
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    c = toy_calibration
    for key, value in (("M1", c.K1), ("D1", c.D1), ("M2", c.K2), ("D2", c.D2), ("R", c.R), ("T", c.T)):
        fs.write(key, value)
    fs.release()
    return path


def write_pair(folder: Path, stem: str, seed: int, h=48, w=64):
    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    paths = []
    for side in ("l", "r"):
        p = folder / f"{stem}_{side}.png"
        cv2.imwrite(str(p), rng.integers(0, 256, (h, w, 3), dtype=np.uint8))
        paths.append(p)
    return paths


def run_cli(args):
    return CliRunner().invoke(main, [str(a) for a in args])


def test_single_pair_json(tmp_path, constant_model, calib_file):
    left, right = write_pair(tmp_path / "in", "a", 0)
    out = tmp_path / "out"
    res = run_cli([left, right, "--calib", calib_file, "--model", constant_model, "-o", out, "--json", "--ply"])
    assert res.exit_code == 0, res.output
    doc = json.loads(res.stdout)
    (pair,) = doc["pairs"]
    assert sorted(Path(f).name for f in pair["files"]) == sorted(
        ["a_l_depth.png", "a_l_depth.tiff", "a_l_disparity.png", "a_l_depth_color.png", "a_l.ply"])
    assert all(Path(f).is_file() for f in pair["files"])
    # Statistics must be those of the depth file on disk, recomputed here.
    depth = cv2.imread(str(out / "a_l_depth.tiff"), cv2.IMREAD_UNCHANGED)
    finite = depth[np.isfinite(depth)]
    stats = pair["depth_mm"]
    assert stats["median"] == pytest.approx(float(np.median(finite)))
    assert stats["min"] == pytest.approx(float(finite.min())) and stats["max"] == pytest.approx(float(finite.max()))
    assert stats["valid_fraction"] == pytest.approx(finite.size / depth.size)
    assert set(pair["timings_ms"]) == {"rectify", "field_stop", "alignment", "rows", "preprocess", "inference", "depth"}
    assert doc["providers"] == ["CPUExecutionProvider"]
    # A 64x48 noise pair: too small for the network and nothing to track (each case: tests/test_trust.py).
    small, unverified = pair["warnings"]
    assert small.startswith("the network runs at 64x48 px") and unverified.startswith("alignment not verifiable")
    assert res.stderr == ""  # no progress bar with --json


def test_target_disparity_reaches_the_estimator(tmp_path, constant_model):
    """The constant model's 10 px on the 64 x 48 pair, with a target of 13 px: a second pass at 83 x 62."""
    left, right = write_pair(tmp_path / "in", "a", 0)
    res = run_cli([left, right, "--model", constant_model, "-o", tmp_path / "out", "--json",
                   "--target-disparity", "13"])
    assert res.exit_code == 0, res.output
    (pair,) = json.loads(res.stdout)["pairs"]
    assert pair["network_size"] == [83, 62]
    disparity = cv2.imread(str(tmp_path / "out" / "a_l_disparity.png"), cv2.IMREAD_UNCHANGED) / 256.0
    known = disparity > 0  # 0: not valid (the columns x < d among them)
    assert known.mean() > 0.8
    np.testing.assert_allclose(disparity[known], 10.0 * 64 / 83, atol=1 / 512)


def test_folders_paired_by_sorted_name(tmp_path, red_model):
    for i, stem in enumerate(["b", "a", "c"]):
        l, r = write_pair(tmp_path / "tmp", stem, i)
        (tmp_path / "L").mkdir(exist_ok=True)
        (tmp_path / "R").mkdir(exist_ok=True)
        l.rename(tmp_path / "L" / f"{stem}.png")
        r.rename(tmp_path / "R" / f"{stem}_right.png")
    out = tmp_path / "out"
    res = run_cli([tmp_path / "L", tmp_path / "R", "--model", red_model, "-o", out, "--focal-px", 100,
                   "--baseline-mm", 4, "--save-rectified", "--json"])
    assert res.exit_code == 0, res.output
    doc = json.loads(res.stdout)
    assert [Path(p["left"]).name for p in doc["pairs"]] == ["a.png", "b.png", "c.png"]
    assert [Path(p["right"]).name for p in doc["pairs"]] == ["a_right.png", "b_right.png", "c_right.png"]
    # disparity = 100 * red / 255 of the left image: check pair b's disparity file against its own left image.
    from rresm_infer.formats import read_uint16_png

    left_b = cv2.imread(str(tmp_path / "L" / "b.png"))
    disp = read_uint16_png(out / "b_disparity.png")
    ok = np.isfinite(disp)
    np.testing.assert_allclose(disp[ok], (100.0 * left_b[..., 2] / 255.0)[ok], atol=0.5 / 256 + 1e-4)
    assert (out / "c_rect_right.png").is_file()


def test_progress_bar_on_stderr_without_json(tmp_path, constant_model):
    for stem in ("a", "b"):
        l, r = write_pair(tmp_path / "tmp", stem, 1)
        (tmp_path / "L").mkdir(exist_ok=True)
        (tmp_path / "R").mkdir(exist_ok=True)
        l.rename(tmp_path / "L" / f"{stem}.png")
        r.rename(tmp_path / "R" / f"{stem}.png")
    res = run_cli([tmp_path / "L", tmp_path / "R", "--model", constant_model, "-o", tmp_path / "out"])
    assert res.exit_code == 0, res.output
    assert "2/2" in res.stderr
    assert "a: no depth" in res.stdout and "warning: a: no calibration" in res.stderr


def test_stacked_video(tmp_path, constant_model, calib_file):
    video = tmp_path / "rgb.avi"
    vw = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 10, (64, 96))
    rng = np.random.default_rng(0)
    for _ in range(3):
        vw.write(rng.integers(0, 256, (96, 64, 3), dtype=np.uint8))
    vw.release()
    res = run_cli([video, "--stacked", "vertical", "--calib", calib_file, "--model", constant_model,
                   "-o", tmp_path / "out", "--json"])
    assert res.exit_code == 0, res.output
    doc = json.loads(res.stdout)
    assert len(doc["pairs"]) == 3
    assert (tmp_path / "out" / "rgb_000002_depth.png").is_file()


@pytest.mark.parametrize("case", ["missing_image", "bad_model", "bad_calib", "no_right", "bad_option", "size"])
def test_errors_are_one_line_exit_2(tmp_path, constant_model, calib_file, case):
    left, right = write_pair(tmp_path / "in", "a", 0)
    out = tmp_path / "out"
    args = {
        "missing_image": [tmp_path / "nope.png", right, "--model", constant_model],
        "bad_model": [left, right, "--model", left],
        "bad_calib": [left, right, "--model", constant_model, "--calib", left],
        "no_right": [left, "--model", constant_model],
        "bad_option": [left, right, "--frobnicate"],
        "size": [left, write_pair(tmp_path / "in", "small", 1, h=40)[1], "--model", constant_model,
                 "--calib", calib_file],
    }[case]
    res = run_cli([*args, "-o", out])
    assert res.exit_code == 2
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("rresm-infer: error: "), res.stderr
    assert "Traceback" not in res.output
    assert not out.exists() or list(out.iterdir()) == []


def test_real_subprocess_and_no_torch(tmp_path, constant_model, calib_file):
    """A fresh interpreter: the CLI as a module, then the SDK API, with torch never imported."""
    left, right = write_pair(tmp_path / "in", "a", 0)
    env = {**os.environ, "PYTHONPATH": str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    proc = subprocess.run(
        [sys.executable, "-m", "rresm_infer.cli", str(left), str(right), "--calib", str(calib_file),
         "--model", str(constant_model), "-o", str(tmp_path / "out"), "--json"],
        capture_output=True, text=True, env=env, timeout=120,
    )
    assert proc.returncode == 0, proc.stderr
    assert json.loads(proc.stdout)["pairs"][0]["depth_mm"]["valid_fraction"] > 0.5

    bad = subprocess.run([sys.executable, "-m", "rresm_infer.cli", str(left), str(right), "--model", "/nope.onnx"],
                         capture_output=True, text=True, env=env, timeout=120)
    assert bad.returncode == 2 and bad.stderr.strip() == "rresm-infer: error: /nope.onnx: model file not found"

    script = textwrap.dedent(f"""
        import sys
        import rresm_infer
        from rresm_infer import DepthEstimator
        r = DepthEstimator({str(constant_model)!r}, {str(calib_file)!r}).predict({str(left)!r}, {str(right)!r})
        r.depth_original(); r.points()
        import rresm_infer.cli, rresm_infer.writers, rresm_infer.stream
        print("torch" in sys.modules, float(r.disparity.mean()))
    """)
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, env=env, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.split() == ["False", "10.0"]


# --- folders pair by name


def _names(paths):
    return [p.name for p in paths]


@pytest.mark.parametrize("lefts, rights, expected", [
    (["b.png", "a.png"], ["a.png", "b.png"], [("a.png", "a.png"), ("b.png", "b.png")]),
    (["Left_Image.png"], ["Right_Image.png"], [("Left_Image.png", "Right_Image.png")]),
    (["001_L.png", "002_L.png"], ["001_R.png", "002_R.png"], [("001_L.png", "001_R.png"), ("002_L.png", "002_R.png")]),
    (["scene_0.png"], ["scene_1.png"], [("scene_0.png", "scene_1.png")]),
    (["piano_im0.png"], ["piano_im1.png"], [("piano_im0.png", "piano_im1.png")]),
    # sorted order differs between the folders: pairing by position would match b with a
    (["b_left.png", "left_a.png"], ["a_right.png", "b_right.png"],
     [("b_left.png", "b_right.png"), ("left_a.png", "a_right.png")]),
    # both folders hold x_0 and x_1: equal names win over the 0/1 token
    (["x_0.png", "x_1.png"], ["x_0.png", "x_1.png"], [("x_0.png", "x_0.png"), ("x_1.png", "x_1.png")]),
])
def test_pair_by_name(tmp_path, lefts, rights, expected):
    from rresm_infer.cli import pair_by_name

    pairs = pair_by_name(sorted(tmp_path / "L" / n for n in lefts), sorted(tmp_path / "R" / n for n in rights))
    assert [(l.name, r.name) for l, r in pairs] == expected


@pytest.mark.parametrize("lefts, rights, unmatched", [
    (["a.png", "b.png"], ["a.png", "c.png"], "L/b.png"),
    (["a.png", "b.png"], ["a.png"], "L/b.png"),
    (["a.png"], ["a.png", "z.png"], "R/z.png"),
    (["a_left.png", "b_left.png"], ["a_right.png", "b_right.png", "c_right.png"], "R/c_right.png"),
])
def test_unmatched_file_is_one_line_naming_it(tmp_path, constant_model, lefts, rights, unmatched):
    for folder, names in (("L", lefts), ("R", rights)):
        (tmp_path / folder).mkdir()
        for n in names:
            cv2.imwrite(str(tmp_path / folder / n), np.zeros((48, 64, 3), np.uint8))
    out = tmp_path / "out"
    res = run_cli([tmp_path / "L", tmp_path / "R", "--model", constant_model, "-o", out])
    assert res.exit_code == 2
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"rresm-infer: error: {tmp_path / unmatched}: "), res.stderr
    assert "matching name" in lines[0] and not out.exists()


def test_two_files_pairing_alike_is_an_error(tmp_path):
    from rresm_infer.cli import pair_by_name
    from rresm_infer.errors import ImageError

    with pytest.raises(ImageError, match="a_left.png: would pair under the same name 'a' as a.png"):
        pair_by_name([tmp_path / "a.png", tmp_path / "a_left.png"], [tmp_path / "a_right.png"])


# --- option values


@pytest.mark.parametrize("alpha", ["2", "-0.5", "1.01", "nan", "inf"])
def test_alpha_outside_its_range_is_one_line_exit_2(tmp_path, constant_model, calib_file, alpha):
    left, right = write_pair(tmp_path / "in", "a", 0)
    res = run_cli([left, right, "--calib", calib_file, "--model", constant_model, "-o", tmp_path / "out",
                   "--alpha", alpha])
    assert res.exit_code == 2
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("rresm-infer: error: ") and "--alpha" in lines[0], res.stderr


@pytest.mark.parametrize("alpha", ["-1", "0", "0.5", "1"])
def test_alpha_in_range_is_accepted(tmp_path, constant_model, calib_file, alpha):
    left, right = write_pair(tmp_path / "in", "a", 0)
    res = run_cli([left, right, "--calib", calib_file, "--model", constant_model, "-o", tmp_path / "out",
                   "--alpha", alpha, "--json"])
    assert res.exit_code == 0, res.output


# --- rresm-bench counts FLOPs at the size the runtime feeds the graph


@pytest.mark.parametrize("pad_multiple, expected", [("8", (40, 56)), ("16", (48, 64))])
def test_benchmark_flops_use_the_models_pad_multiple(model_factory, monkeypatch, pad_multiple, expected):
    import rresm_infer.tools.flops
    from rresm_infer.tools.benchmark import RowSpec, run_benchmark

    sizes = []
    monkeypatch.setattr(rresm_infer.tools.flops, "count_flops",
                        lambda model, h, w: sizes.append((h, w)) or {"total": 1000})
    monkeypatch.setattr("rresm_infer.tools.benchmark.matmul_gflops", lambda: 1.0)
    model = model_factory(c=10.0, metadata={"pad_multiple": pad_multiple})
    run_benchmark([RowSpec("ort-fp32", "onnx", str(model))], ((40, 52),), repeats=1, warmup=0, memory=False)
    assert sizes == [expected]  # a hard-coded 32 gives (64, 64) for both


def test_every_command_names_itself_and_documents_its_options():
    """Issue 15's small things: usage lines name the installed commands, --provider has help, bench keeps its table."""

    def helptext(*module_args):
        return subprocess.run([sys.executable, "-m", *module_args, "--help"], capture_output=True, text=True,
                              check=True).stdout

    assert helptext("rresm_infer.tools.quantize").startswith("usage: rresm-quantize ")
    bench = helptext("rresm_infer.tools.benchmark")
    assert "\n    ort-fp32          the model on onnxruntime" in bench  # one row per line, not one paragraph
    infer = CliRunner().invoke(main, ["--help"]).output
    assert "Where the network runs" in infer.split("--provider", 1)[1].split("--alpha", 1)[0]


def test_rresm_eval_defaults_to_the_installed_model(tmp_path):
    """Like rresm-infer, rresm-eval needs no --model: the summary names the shipped file."""
    from rresm_infer.evaluation.evaluate import main as eval_main
    from rresm_infer.session import default_model_path

    scene = tmp_path / "scene"
    scene.mkdir()
    rng = np.random.default_rng(0)
    texture = rng.integers(0, 256, (64, 96 + 8, 3), dtype=np.uint8)
    cv2.imwrite(str(scene / "left.png"), texture[:, 8:])
    cv2.imwrite(str(scene / "right.png"), texture[:, :-8])
    cv2.imwrite(str(scene / "disp_left.tif"), np.full((64, 96), 8.0, np.float32))
    res = CliRunner().invoke(eval_main, [str(scene), "--out", str(tmp_path / "out"), "--provider", "cpu"])
    assert res.exit_code == 0, res.output
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert summary["model"] == str(default_model_path()) and summary["methods"]["model"]["pairs"] == 1
