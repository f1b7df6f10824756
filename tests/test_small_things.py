"""Issue 15's small things a user trips on: warm-up without an image size, a list given as an image, --json paths."""
import json
import logging
from pathlib import Path

import cv2
import numpy as np
import pytest
from click.testing import CliRunner

from rresm_infer import DepthEstimator, ImageError
from rresm_infer.cli import main

SCARED_YAML = Path("scared_d1k1_raw_rectified") / "endoscope_calibration_RECONSTRUCTED.yaml"


def test_warmup_with_the_scared_yaml_is_left_to_the_first_pair(shared_data, constant_model, caplog, monkeypatch):
    """The SCARED yaml records no image size: warmup=True neither fails nor warms at a guessed size; the first pair
    builds the maps of its own size (1280 x 1024) and gives depth."""
    from rresm_infer.session import StereoSession

    runs = []
    real = StereoSession.run_outputs
    monkeypatch.setattr(StereoSession, "run_outputs", lambda self, l, r: runs.append(l.shape) or real(self, l, r))
    with caplog.at_level(logging.INFO, logger="rresm_infer"):
        est = DepthEstimator(constant_model, calibration=shared_data / SCARED_YAML, warmup=True, preset="full")
    assert runs == [] and not est._rectifiers
    assert any("warm-up left to the first pair" in r.getMessage() and "records no image size" in r.getMessage()
               for r in caplog.records)
    rng = np.random.default_rng(0)
    left, right = (rng.integers(0, 256, (1024, 1280, 3), dtype=np.uint8) for _ in range(2))
    result = est.predict(left, right)
    assert runs == [(1, 3, 1024, 1280)] and list(est._rectifiers) == [(1280, 1024)]
    assert np.isfinite(result.depth).any()
    # An explicit size still warms up, at the padded network size, with the maps of that size.
    runs.clear()
    DepthEstimator(constant_model, calibration=shared_data / SCARED_YAML, warmup_size=(1024, 1280))
    assert runs == [(1, 3, 448, 560)]  # the default preset's network, 554x443, padded to the graph's multiple


@pytest.mark.parametrize("given, name", [
    ([[0, 1], [2, 3]], "list"),
    ((1, 2), "tuple"),
    (None, "NoneType"),
    (7, "int"),
    (b"left.png", "bytes"),
    (memoryview(b"abc"), "memoryview"),
])
@pytest.mark.parametrize("side", ["left", "right"])
def test_a_non_image_is_an_image_error_saying_what_was_given(constant_model, given, name, side):
    est = DepthEstimator(constant_model, focal_px=100.0, baseline_mm=4.0)
    image = np.zeros((48, 64, 3), np.uint8)
    pair = (given, image) if side == "left" else (image, given)
    with pytest.raises(ImageError) as info:
        est.predict(*pair)
    text = str(info.value)
    assert "\n" not in text
    assert text.startswith(f"{side} image is a {name}; give a file path (str or pathlib.Path) or a numpy uint8/uint16")
    assert ("np.asarray(x, dtype=np.uint8)" in text) == (name in ("list", "tuple"))


def test_a_list_made_into_an_array_as_the_error_says_is_accepted(constant_model):
    """The advice in the error works: the same pixels as a uint8 array give the same result as the array itself."""
    est = DepthEstimator(constant_model, focal_px=100.0, baseline_mm=4.0)
    image = np.random.default_rng(1).integers(0, 256, (48, 64, 3), dtype=np.uint8)
    as_list = image.tolist()
    result = est.predict(np.asarray(as_list, dtype=np.uint8), image)
    np.testing.assert_array_equal(result.rectified_left, image)


@pytest.mark.parametrize("dtype", [np.float32, np.float64, np.int64, bool])
def test_wrong_pixel_types_are_image_errors(constant_model, dtype):
    est = DepthEstimator(constant_model, focal_px=100.0, baseline_mm=4.0)
    image = np.zeros((48, 64, 3), np.uint8)
    with pytest.raises(ImageError, match=f"unsupported pixel type {np.dtype(dtype).name} .use uint8 or uint16."):
        est.predict(image.astype(dtype), image)


def _pair(folder: Path, stem: str) -> tuple[Path, Path]:
    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(0)
    paths = (folder / f"{stem}_l.png", folder / f"{stem}_r.png")
    for p in paths:
        cv2.imwrite(str(p), rng.integers(0, 256, (48, 64, 3), dtype=np.uint8))
    return paths


def _json_paths(doc: dict) -> list[str]:
    found = [doc["output"], doc["model"]]
    for pair in doc["pairs"]:
        found += [pair["left"].split("#")[0], pair["right"].split("#")[0], *pair["files"]]
    return found


def test_json_paths_are_all_absolute_and_resolved(tmp_path, constant_model, monkeypatch):
    """Relative inputs, model and output, the output reached through a symlink: every path in the JSON is the
    absolute, resolved one (computed here from the working folder), and the files are where it says."""
    work = tmp_path / "work"
    _pair(work / "in", "a")
    (work / "real_out").mkdir()
    (work / "link_out").symlink_to(work / "real_out", target_is_directory=True)
    (work / "toy.onnx").write_bytes(Path(constant_model).read_bytes())
    monkeypatch.chdir(work)
    res = CliRunner().invoke(main, ["in/a_l.png", "in/./a_r.png", "--model", "toy.onnx", "-o", "link_out",
                                    "--focal-px", "100", "--baseline-mm", "4", "--json"])
    assert res.exit_code == 0, res.output
    doc = json.loads(res.stdout)
    real = work.resolve()
    assert doc["output"] == str(real / "real_out") and doc["model"] == str(real / "toy.onnx")
    (pair,) = doc["pairs"]
    assert pair["left"] == str(real / "in" / "a_l.png") and pair["right"] == str(real / "in" / "a_r.png")
    assert sorted(pair["files"]) == sorted(str(real / "real_out" / f"a_l_{kind}") for kind in
                                           ("depth.png", "depth.tiff", "disparity.png", "depth_color.png"))
    for path in _json_paths(doc):
        assert Path(path).is_absolute() and str(Path(path).resolve()) == path
    assert all(Path(f).is_file() for f in pair["files"])


def test_json_names_video_frames_by_the_absolute_video_path(tmp_path, constant_model, monkeypatch):
    video = tmp_path / "rgb.avi"
    vw = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 10, (64, 96))
    for _ in range(2):
        vw.write(np.random.default_rng(0).integers(0, 256, (96, 64, 3), dtype=np.uint8))
    vw.release()
    monkeypatch.chdir(tmp_path)
    res = CliRunner().invoke(main, ["rgb.avi", "--stacked", "vertical", "--model", str(constant_model), "-o", "out",
                                    "--json"])
    assert res.exit_code == 0, res.output
    doc = json.loads(res.stdout)
    assert [p["left"] for p in doc["pairs"]] == [f"{video.resolve()}#0", f"{video.resolve()}#1"]
    assert all(Path(p).is_absolute() for p in _json_paths(doc))


def test_video_loop_without_a_source_says_so_in_one_line():
    import subprocess
    import sys

    example = Path(__file__).resolve().parents[1] / "examples" / "video_loop.py"
    done = subprocess.run([sys.executable, str(example)], capture_output=True, text=True, timeout=120)
    assert done.returncode == 2
    assert done.stderr.strip() == ("video_loop: error: give one stacked video (with --stacked), a left and a right "
                                   "video, or --demo N")


@pytest.mark.parametrize("command", ["rresm_infer", "rresm_infer.igtl", "rresm_infer.evaluation.evaluate",
                                     "rresm_infer.tools.benchmark", "rresm_infer.tools.quantize"])
def test_every_command_says_its_version(command):
    import subprocess
    import sys
    from importlib.metadata import version

    done = subprocess.run([sys.executable, "-m", command, "--version"], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip().endswith(f"version {version('rresm-infer')}")


def test_the_benchs_fallback_pair_is_not_swapped(monkeypatch):
    """Without the data folder rresm-bench times a shifted texture: the left view must be the left one."""
    from rresm_infer.alignment import check_alignment
    from rresm_infer.tools import benchmark

    monkeypatch.setattr(benchmark, "_scared_views", lambda: None)
    left, right = benchmark.bench_pair(320, 256)
    check = check_alignment(left, right)
    assert check.swapped is False and check.median_dx_px == pytest.approx(16, abs=0.5)


def test_json_without_depth_gives_the_disparitys_valid_fraction(constant_model, tmp_path):
    import subprocess
    import sys

    image = tmp_path / "l.png"
    cv2.imwrite(str(image), np.random.default_rng(3).integers(0, 256, (64, 96, 3), dtype=np.uint8))
    done = subprocess.run([sys.executable, "-m", "rresm_infer", str(image), str(image), "--model", str(constant_model),
                           "--json", "--preset", "full", "-o", str(tmp_path / "out")],
                          capture_output=True, text=True, timeout=120)
    pair = json.loads(done.stdout)["pairs"][0]
    assert pair["depth_mm"]["valid_fraction"] == 0.0 and 0.5 < pair["valid_fraction"] <= 1.0
    # the toy graph has no confidence output
    assert [Path(f).name for f in pair["files"]] == ["l_disparity.png", "l_disparity_color.png"]


def test_a_videos_progress_bar_knows_its_length(constant_model, tmp_path):
    import subprocess
    import sys

    video = tmp_path / "clip.avi"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 10, (96, 128))
    for i in range(4):
        writer.write(np.random.default_rng(i).integers(0, 256, (128, 96, 3), dtype=np.uint8))
    writer.release()
    done = subprocess.run([sys.executable, "-m", "rresm_infer", str(video), "--stacked", "vertical", "--model",
                           str(constant_model), "--preset", "full", "--focal-px", "500", "--baseline-mm", "4",
                           "-o", str(tmp_path / "out")], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert "4/4" in done.stderr


def test_the_row_fit_of_a_2_by_4000_pair_is_no_internal_error():
    """The row fit's corner copy of a very wide pair rounded to 0 rows: cv2.resize failed. The estimator now refuses
    such a shape (beyond 8:1, tests/test_memory.py); the row fit itself still answers: too few tracks, None."""
    from rresm_infer.alignment import fit_rows

    rng = np.random.default_rng(0)
    left, right = (rng.integers(0, 256, (2, 4000, 3), dtype=np.uint8) for _ in range(2))
    assert fit_rows(left, right) is None
