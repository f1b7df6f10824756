"""Issue 13's trust cases: no plausible-looking wrong depth without a warning, and no geometry that is not geometry.

Each case runs through the API and through the real command in a subprocess (stderr read as a user sees it).
The real model runs once per case on the 640x512 sample (module-scoped fixtures); the checks that do not depend on
what the network draws (views, tracks, calibration) use a toy constant-disparity model on the real SCARED frames.
"""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from rresm_infer import DepthEstimator
from rresm_infer.calibration import StereoCalibration
from rresm_infer.depth import DARK_LEVEL, depth_and_valid, image_evidence, valid_disparity
from rresm_infer.errors import CalibrationError

from conftest import SHARED_DATA, make_model

REPO = Path(__file__).parents[1]
SAMPLE = REPO / "examples" / "sample"
SAMPLE_CALIB = SAMPLE / "endoscope_calibration.yaml"
D1K1 = SHARED_DATA / "scared_d1k1_raw_rectified"
D1K1_CALIB = D1K1 / "endoscope_calibration_RECONSTRUCTED.yaml"
BIG_INT = "1" + "0" * 400
needs_shared = pytest.mark.skipif(not D1K1.is_dir(), reason=f"real SCARED data not present at {D1K1}")


def command(*args, cwd: Path = REPO) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "rresm_infer", *map(str, args)], cwd=cwd, capture_output=True,
                          text=True, timeout=120)


def refused(proc: subprocess.CompletedProcess, path: Path | None, fragment: str) -> None:
    """Exit 2 and exactly one stderr line, naming the file (where there is one) and the problem."""
    lines = proc.stderr.strip().splitlines()
    assert proc.returncode == 2 and len(lines) == 1, proc.stderr
    start = "rresm-infer: error: " + (f"{path}: " if path is not None else "")
    assert lines[0].startswith(start) and fragment in lines[0], lines[0]


def warned(proc: subprocess.CompletedProcess, fragment: str) -> str:
    """Exit 0 with the warning on its own stderr line; returns that line."""
    assert proc.returncode == 0, proc.stderr
    hits = [line for line in proc.stderr.splitlines() if line.startswith("rresm-infer: warning: ") and fragment in line]
    assert len(hits) == 1, proc.stderr
    return hits[0]


@pytest.fixture(scope="module")
def toy(tmp_path_factory):
    """Constant-disparity toy models (disparity c px everywhere), one file per c."""
    folder = tmp_path_factory.mktemp("toy")
    return lambda c: make_model(folder / f"c{c:g}.onnx", c=float(c))


# ---------------------------------------------------------------------------------------------------------------
# Refused: focal length and baseline that are not geometry.

BAD_NUMBERS = ["nan", "inf", "0", "-4", "1e-300"]


@pytest.mark.parametrize("bad", BAD_NUMBERS)
@pytest.mark.parametrize("which", ["focal", "baseline"])
def test_bad_focal_or_baseline_is_refused(toy, which, bad):
    focal, baseline = (float(bad), 4.1) if which == "focal" else (517.5, float(bad))
    with pytest.raises(ValueError, match=f"{'focal length' if which == 'focal' else 'baseline'} "):
        DepthEstimator(toy(10), focal_px=focal, baseline_mm=baseline)
    proc = command(SAMPLE / "left.png", SAMPLE / "right.png", "--model", toy(10), "--focal-px", focal,
                   "--baseline-mm", baseline, "-o", REPO / "never_written")
    refused(proc, None, "focal length" if which == "focal" else "baseline")
    assert not (REPO / "never_written").exists()


def test_valid_never_holds_a_non_finite_depth():
    """f*B/d overflows float32 for plausible f and B with a tiny disparity: such pixels leave `valid`."""
    d = np.zeros((1, 24), dtype=np.float32)
    d[0, 20:] = [1e-35, 1e-3, 10.0, np.nan]  # at x >= 20, so x - d >= 0 for all of them
    depth, valid = depth_and_valid(d, 1e6, 1000.0, valid_disparity(d))
    np.testing.assert_array_equal(valid[0, 20:], [False, True, True, False])
    assert valid_disparity(d)[0, 20] and not valid[0, :20].any()  # the network's range alone would keep 1e-35
    assert depth[0, 22] == pytest.approx(1e8) and np.isnan(depth[0, 20])
    rng = np.random.default_rng(0)
    d = rng.uniform(-1, 1, (64, 64)).astype(np.float32) ** 9  # many tiny disparities
    depth, valid = depth_and_valid(d, 1e6, 1000.0, valid_disparity(d))
    assert valid.sum() > 1000 and np.isfinite(depth[valid]).all() and np.isnan(depth[~valid]).all()
    with pytest.raises(ValueError, match="baseline"):
        depth_and_valid(d, 500.0, float("inf"), valid)


# ---------------------------------------------------------------------------------------------------------------
# Refused: calibration files whose numbers are not geometry, or are ambiguous.

def _sample_yaml(edit) -> str:
    return edit(SAMPLE_CALIB.read_text())


def _sample_json(**over) -> str:
    K = [[517.5, 0, 319.5], [0, 517.5, 255.5], [0, 0, 1]]
    doc = {"K1": K, "D1": [0] * 5, "K2": K, "D2": [0] * 5, "R": np.eye(3).tolist(), "T": [-4.1, 0, 0],
           "image_width": 640, "image_height": 512}
    doc.update(over)
    return json.dumps(doc)


def _rotated_yaml(axis: int, degrees: float) -> str:
    v = np.zeros(3)
    v[axis] = np.deg2rad(degrees)
    R = cv2.Rodrigues(v)[0]
    data = ", ".join(f"{x:.17g}" for x in R.ravel())
    return _sample_yaml(lambda t: t.replace("data: [ 1., 0., 0., 0., 1., 0., 0., 0., 1. ]", f"data: [ {data} ]"))


def _extra_matrix(name: str, data: str, rows: int = 3, cols: int = 3) -> str:
    return f"{name}: !!opencv-matrix\n   rows: {rows}\n   cols: {cols}\n   dt: d\n   data: [ {data} ]\n"


CALIBRATIONS = {
    "T_huge.yaml": (lambda: _sample_yaml(lambda t: t.replace("-4.0999999999999996", "-1e300")), "longer than"),
    "T_2m.yaml": (lambda: _sample_yaml(lambda t: t.replace("-4.0999999999999996", "-2000.")), "at most 1000 mm"),
    "focal_tiny.yaml": (lambda: _sample_yaml(lambda t: t.replace("517.5, 0., 319.5", "1e-300, 0., 319.5", 1)),
                        "K1 fx: focal length"),
    "K1_and_M1.yaml": (lambda: SAMPLE_CALIB.read_text() + _extra_matrix(
        "K1", "500., 0., 319.5, 0., 500., 255.5, 0., 0., 1."), "K1 and M1 both given and they differ"),
    "K2_and_M2.yaml": (lambda: SAMPLE_CALIB.read_text() + _extra_matrix(
        "K2", "517.5, 0., 300., 0., 517.5, 255.5, 0., 0., 1."), "K2 and M2 both given and they differ"),
    "R_y180.yaml": (lambda: _rotated_yaml(1, 180), "180 degrees"),
    "R_z90.yaml": (lambda: _rotated_yaml(2, 90), "90 degrees"),
    "int401_matrix.yaml": (lambda: _sample_yaml(lambda t: t.replace("517.5, 0., 319.5", f"{BIG_INT}, 0., 319.5", 1)),
                           "too large"),
    "int401_width.yaml": (lambda: _sample_yaml(lambda t: t.replace("image_width: 640", f"image_width: {BIG_INT}")),
                          "too large"),
    "T_twice.yaml": (lambda: SAMPLE_CALIB.read_text() + _extra_matrix("T", "-9., 0., 0.", 3, 1), "'T' appears twice"),
    "int401.json": (lambda: _sample_json(T=[-4.1, 0, 0]).replace("517.5", BIG_INT, 1), "401 digits"),
    "int5000.json": (lambda: _sample_json().replace("517.5", "1" + "0" * 5000, 1), "5001 digits"),
    "T_twice.json": (lambda: _sample_json()[:-1] + ', "T": [-9, 0, 0]}', "'T' appears twice"),
    "width_true.json": (lambda: _sample_json(image_width=True), "'image_width' holds true/false"),
}


@pytest.fixture(scope="module")
def bad_calibrations(tmp_path_factory) -> dict[str, Path]:
    folder = tmp_path_factory.mktemp("calib")
    paths = {}
    for name, (text, _) in CALIBRATIONS.items():
        paths[name] = folder / name
        paths[name].write_text(text())
    return paths


@pytest.mark.parametrize("name", list(CALIBRATIONS))
def test_bad_calibration_is_refused(bad_calibrations, toy, name):
    path, fragment = bad_calibrations[name], CALIBRATIONS[name][1]
    with pytest.raises(CalibrationError) as e:
        StereoCalibration.from_file(path)
    assert str(e.value).startswith(f"{path}: ") and fragment in str(e.value) and "\n" not in str(e.value)
    assert e.value.path == str(path)
    proc = command(SAMPLE / "left.png", SAMPLE / "right.png", "--calib", path, "--model", toy(10),
                   "-o", path.parent / "out")
    refused(proc, path, fragment)


def test_k1_and_m1_that_agree_are_accepted(tmp_path):
    path = tmp_path / "both.yaml"
    path.write_text(SAMPLE_CALIB.read_text() + _extra_matrix("K1", "517.5, 0., 319.5, 0., 517.5, 255.5, 0., 0., 1."))
    assert StereoCalibration.from_file(path).focal_px == 517.5


# ---------------------------------------------------------------------------------------------------------------
# Warned: the real model on the sample (truth: median ~82 mm).

@pytest.fixture(scope="module")
def sample_estimator():
    return DepthEstimator(calibration=SAMPLE_CALIB, providers="cpu")


@pytest.fixture(scope="module")
def sample_normal(sample_estimator):
    return sample_estimator.predict(SAMPLE / "left.png", SAMPLE / "right.png")


def median(result) -> float:
    return float(np.nanmedian(result.depth))


def test_the_sample_itself_is_not_warned(sample_normal):
    assert sample_normal.warnings == ()
    gt = cv2.imread(str(SAMPLE / "disparity_gt.png"), cv2.IMREAD_UNCHANGED) / 256.0
    assert median(sample_normal) == pytest.approx(float(np.median(517.5 * 4.1 / gt[gt > 0])), abs=1.5)  # 83.5 mm
    assert sample_normal.valid.mean() > 0.88
    a = sample_normal.alignment
    assert a.swapped is False and a.identical is False and a.median_dx_px > 20


def test_swapped_sample_is_warned(sample_estimator, tmp_path):
    r = sample_estimator.predict(SAMPLE / "right.png", SAMPLE / "left.png")
    assert abs(median(r) - 83.5) > 20  # wrong: 23.4 mm with the 2026-12-14 model, 118 mm with the 2026-12-16 one
    assert r.alignment.swapped is True and r.alignment.negative_dx_fraction > 0.9 and r.alignment.median_dx_px < -20
    assert any("left and right look swapped" in w for w in r.warnings)
    proc = command(SAMPLE / "right.png", SAMPLE / "left.png", "--calib", SAMPLE_CALIB, "-o", tmp_path)
    assert "median disparity -2" in warned(proc, "left and right look swapped")


def test_same_image_twice_is_warned(sample_estimator):
    r = sample_estimator.predict(SAMPLE / "left.png", SAMPLE / "left.png")
    assert r.alignment.identical is True and r.alignment.static_fraction > 0.95
    assert any("the two views are nearly identical (mean difference 0.00" in w for w in r.warnings)
    assert any("the two views look identical" in w for w in r.warnings)


def test_a_network_below_what_it_handles_is_warned_unless_refined_up(tmp_path):
    """A small input that the network runs at as it is: warned (its fine structure is below the network's
    1/4-resolution grid). A small network whose disparity is refined up to the input (a scale, a preset): not."""
    left, right = (cv2.resize(cv2.imread(str(SAMPLE / n)), (200, 160), interpolation=cv2.INTER_AREA)
                   for n in ("left.png", "right.png"))
    small = DepthEstimator(providers="cpu", preset="full", min_network_side=0, focal_px=161.7,
                           baseline_mm=4.1).predict(left, right)
    assert small.network_size == (200, 160) and small.levels == ()
    (w,) = [w for w in small.warnings if "the network runs at" in w]
    assert "200x160 px" in w and "under the 256 px shorter side" in w
    r = DepthEstimator(calibration=SAMPLE_CALIB, providers="cpu", scale=0.25).predict(
        SAMPLE / "left.png", SAMPLE / "right.png")
    assert r.network_size == (160, 128) and r.levels == ((320, 256), (640, 512))
    assert not any("the network runs at" in w for w in r.warnings)
    proc = command(SAMPLE / "left.png", SAMPLE / "right.png", "--calib", SAMPLE_CALIB, "--scale", 0.25,
                   "-o", tmp_path)
    assert proc.returncode == 0 and "under the 256 px" not in proc.stderr


def test_black_vignette_is_not_valid(sample_estimator):
    """A laparoscope's circular image: the black border has no depth, the circle keeps its depth."""
    left, right = (cv2.imread(str(SAMPLE / n)) for n in ("left.png", "right.png"))
    circle = np.zeros(left.shape[:2], np.uint8)
    cv2.circle(circle, (320, 256), 240, 255, -1)
    border = circle == 0
    for img in (left, right):
        img[border] = 3  # the sensor's dark noise floor, not exact zero
    r = sample_estimator.predict(left, right)
    assert border.mean() > 0.4 and not r.valid[border].any()
    assert r.valid[~border].mean() > 0.8  # 0.85 (the 2026-12-16 model); without the border 0.90
    assert not any("identical" in w or "swapped" in w for w in r.warnings)
    assert not image_evidence(np.full((2, 2, 3), DARK_LEVEL, np.uint8)).any()
    assert not image_evidence(np.array([[[250, 251, 255]]], np.uint8)).any()
    assert image_evidence(np.array([[[250, 249, 255], [9, 0, 0]]], np.uint8)).all()


# ---------------------------------------------------------------------------------------------------------------
# Warned: what the output says, with toy models whose disparity is known.

def _rectified_case(toy, c, tmp_path, **kw):
    left, right = (cv2.imread(str(SAMPLE / n)) for n in ("left.png", "right.png"))
    r = DepthEstimator(toy(c), focal_px=kw.get("focal", 517.5), baseline_mm=4.1, preset="full").predict(left, right)
    proc = command(SAMPLE / "left.png", SAMPLE / "right.png", "--model", toy(c), "--focal-px",
                   kw.get("focal", 517.5), "--baseline-mm", 4.1, "--preset", "full", "-o", tmp_path)
    return r, proc


def test_depth_clipped_by_the_png_is_warned(toy, tmp_path):
    """Every valid pixel at 424 mm, beyond the PNG's 255.99 mm at mm x 256: the warning says all of them (not a
    share of every pixel) and names the scale that holds them; --depth-scale writes it, the PNG records it."""
    from rresm_infer.formats import png_text, read_uint16_png
    from rresm_infer.writers import depth_png_warning

    r, proc = _rectified_case(toy, 5, tmp_path)  # 517.5 * 4.1 / 5 = 424 mm everywhere valid
    n = int(r.valid.sum())
    assert n > 300_000 and np.nanmin(r.depth) == pytest.approx(424.35, abs=0.01)
    assert not [w for w in r.warnings if "depth PNG" in w]  # the writer's business, at the scale it writes
    w = depth_png_warning(r.depth)
    assert w.startswith("all valid pixels lie beyond 255.99 mm") and "float TIFF" in w
    assert "--depth-scale 128 " in w  # 65535 / 424.35 = 154: the largest power of two below
    assert warned(proc, "depth PNG").endswith(w)
    png = cv2.imread(str(tmp_path / "left_depth.png"), cv2.IMREAD_UNCHANGED)
    assert not png.any() and np.isfinite(cv2.imread(str(tmp_path / "left_depth.tiff"), -1)).sum() == n
    assert png_text((tmp_path / "left_depth.png").read_bytes()) == {"scale": "256"}

    out = tmp_path / "scaled"
    proc = command(SAMPLE / "left.png", SAMPLE / "right.png", "--model", toy(5), "--focal-px", 517.5,
                   "--baseline-mm", 4.1, "--preset", "full", "--depth-scale", 128, "--json", "-o", out)
    assert proc.returncode == 0 and "depth PNG" not in proc.stderr, proc.stderr
    (entry,) = json.loads(proc.stdout)["pairs"]
    assert entry["depth_png_scale"] == 128 and not [w for w in entry["warnings"] if "depth PNG" in w]
    path = out / "left_depth.png"
    assert png_text(path.read_bytes()) == {"scale": "128"}
    raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    np.testing.assert_array_equal(raw[r.valid], np.rint(r.depth[r.valid].astype(np.float64) * 128))
    np.testing.assert_allclose(read_uint16_png(path)[r.valid], r.depth[r.valid], atol=0.5 / 128)


def test_a_partly_clipped_depth_png_says_which_share_of_the_valid_pixels():
    from rresm_infer.writers import depth_png_warning

    depth = np.full((10, 10), np.nan, np.float32)
    depth[:4] = 100.0
    depth[4, :5] = 300.0
    assert depth_png_warning(depth).startswith("5 of the 45 valid pixels (11.1%) lie beyond 255.99 mm")
    assert depth_png_warning(depth, 128) is None and depth_png_warning(None) is None


@pytest.mark.parametrize("c, fragment", [(1.0, "disparity 1.00 px"), (200.0, "disparity 200.00 px")])
def test_median_depth_outside_what_the_calibration_measures_is_warned(toy, tmp_path, c, fragment):
    r, proc = _rectified_case(toy, c, tmp_path)
    (w,) = [w for w in r.warnings if w.startswith("median depth")]
    assert fragment in w and "11.1..1061 mm" in w  # f*B = 2121.75: /192 px and /2 px
    warned(proc, "is outside what this calibration measures")


def test_valid_fraction_far_below_real_pairs_is_warned(toy, tmp_path):
    r, proc = _rectified_case(toy, -3.0, tmp_path)
    assert not r.valid.any()
    assert any("only 0% of the pixels with image content have a valid disparity" in w for w in r.warnings)
    warned(proc, "have a valid disparity")


def test_alignment_not_verifiable_is_warned(toy, tmp_path):
    flat = np.full((512, 640, 3), 128, np.uint8)
    flat[:, ::2] = 140  # content, but no corner to track
    r = DepthEstimator(toy(10), focal_px=517.5, baseline_mm=4.1, preset="full").predict(flat, flat[:, ::-1].copy())
    assert r.alignment.misaligned is None and r.alignment.matches < 20
    assert any(w.startswith("alignment not verifiable: only") for w in r.warnings)
    cv2.imwrite(str(tmp_path / "l.png"), flat)
    cv2.imwrite(str(tmp_path / "r.png"), flat[:, ::-1])
    proc = command(tmp_path / "l.png", tmp_path / "r.png", "--model", toy(10), "--focal-px", 517.5,
                   "--baseline-mm", 4.1, "-o", tmp_path / "out", "--json")
    (pair,) = json.loads(proc.stdout)["pairs"]
    assert proc.returncode == 0 and any("alignment not verifiable" in w for w in pair["warnings"])


# ---------------------------------------------------------------------------------------------------------------
# Warned: the real SCARED dataset 1 keyframe 1 frames. These checks look at the views and the tracks, not at what
# the network draws, so a toy model stands in for it (the real model's numbers are in the commit that added them).

@needs_shared
def test_scared_same_raw_frame_twice_is_warned(toy, tmp_path):
    left = D1K1 / "raw" / "Left_Image.png"
    r = DepthEstimator(toy(20), D1K1_CALIB, scale=0.5).predict(left, left)
    # Rectified with both cameras' maps the copy is shifted by the principal points' difference (91 px): only the
    # inputs show that it is one picture.
    assert r.alignment.median_dx_px == pytest.approx(91.4, abs=2.0)
    assert any("the two views are nearly identical" in w for w in r.warnings)
    proc = command(left, left, "--calib", D1K1_CALIB, "--model", toy(20), "--scale", 0.5, "-o", tmp_path)
    warned(proc, "the two views are nearly identical")


@needs_shared
def test_scared_gross_distortion_is_warned(toy, tmp_path):
    path = tmp_path / "d1_gross.yaml"
    path.write_text(D1K1_CALIB.read_text().replace(
        "data: [ -5.95157442e-04, -5.46629308e-04, 0., 0., 1.82959007e-03 ]", "data: [ -5., 20., 0., 0., -100. ]"))
    r = DepthEstimator(toy(20), path, scale=0.5).predict(D1K1 / "raw" / "Left_Image.png",
                                                         D1K1 / "raw" / "Right_Image.png")
    assert StereoCalibration.from_file(path).D1[0, 0] == -5.0
    a = r.alignment
    assert (a.misaligned is True and a.median_abs_dy_px > 3) or a.misaligned is None  # measured 5.7 px, 26 tracks
    assert any(w.startswith(("rectified rows disagree", "alignment not verifiable")) for w in r.warnings)
    proc = command(D1K1 / "raw" / "Left_Image.png", D1K1 / "raw" / "Right_Image.png", "--calib", path,
                   "--model", toy(20), "--scale", 0.5, "-o", tmp_path / "out")
    assert proc.returncode == 0 and ("rectified rows disagree" in proc.stderr
                                     or "alignment not verifiable" in proc.stderr), proc.stderr


@needs_shared
def test_scared_swapped_rectified_pair_is_warned(toy, tmp_path):
    rect = D1K1 / "rectified_sttr"
    left, right = rect / "img_left_dataset_1_keyframe_1.png", rect / "img_right_dataset_1_keyframe_1.png"
    est = DepthEstimator(toy(20), focal_px=1035.03, baseline_mm=4.1435, scale=0.5)
    good, bad = est.predict(left, right), est.predict(right, left)
    assert good.alignment.swapped is False and good.alignment.median_dx_px > 50
    assert bad.alignment.swapped is True and bad.alignment.median_dx_px < -50
    assert not any("swapped" in w for w in good.warnings)
    assert any("left and right look swapped" in w for w in bad.warnings)
    proc = command(right, left, "--model", toy(20), "--focal-px", 1035.03, "--baseline-mm", 4.1435, "--scale", 0.5,
                   "-o", tmp_path)
    warned(proc, "left and right look swapped")


@needs_shared
def test_scared_calibration_rotated_is_refused(tmp_path, toy):
    for axis, degrees in ((1, 180), (2, 90)):
        v = np.zeros(3)
        v[axis] = np.deg2rad(degrees)
        c = StereoCalibration.from_file(D1K1_CALIB)
        R = cv2.Rodrigues(v)[0] @ c.R
        path = tmp_path / f"rot{degrees}.yaml"
        fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
        for key, value in (("M1", c.K1), ("D1", c.D1), ("M2", c.K2), ("D2", c.D2), ("R", R), ("T", c.T)):
            fs.write(key, value)
        fs.release()
        with pytest.raises(CalibrationError, match=f"{degrees} degrees"):
            StereoCalibration.from_file(path)
        proc = command(D1K1 / "raw" / "Left_Image.png", D1K1 / "raw" / "Right_Image.png", "--calib", path,
                       "--model", toy(20), "-o", tmp_path / "out")
        refused(proc, path, f"{degrees} degrees")
