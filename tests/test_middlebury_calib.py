"""Middlebury's calib.txt as a calibration: a rectified pair, depth = baseline * f / (d + doffs)."""
import json
import re
from pathlib import Path

import cv2
import numpy as np
import pytest
from click.testing import CliRunner

from rresm_infer import DepthEstimator
from rresm_infer.calibration import RectifiedCalibration, StereoCalibration, read_calibration
from rresm_infer.cli import main
from rresm_infer.depth import depth_from_disparity, q_matrix, valid_disparity
from rresm_infer.errors import CalibrationError
from rresm_infer.formats import read_pfm

MOTORCYCLE = Path("middlebury2014_motorcycle_Q")
# The test's own rig, in Middlebury's layout: cx1 - cx0 = 340.75 - 300.25 = doffs.
F, CX0, CX1, CY, B, DOFFS, W, H = 1000.5, 300.25, 340.75, 24.0, 150.0, 40.5, 96, 64
CALIB = f"""cam0=[{F} 0 {CX0}; 0 {F} {CY}; 0 0 1]
cam1=[{F} 0 {CX1}; 0 {F} {CY}; 0 0 1]
doffs={DOFFS}
baseline={B}
width={W}
height={H}
ndisp=80
isint=0
vmin=10
vmax=70
"""
# By hand: 150 * 1000.5 = 150075 mm px; the constant model's disparity 10 px + doffs 40.5 = 50.5 px.
DEPTH_AT_10_PX = 150075.0 / 50.5


def write(path: Path, text: str) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)
    return path


@pytest.fixture
def calib_txt(tmp_path) -> Path:
    return write(tmp_path / "scene" / "calib.txt", CALIB)


def random_pair(h: int, w: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(0)
    return tuple(rng.integers(0, 256, (h, w, 3), dtype=np.uint8) for _ in range(2))


def test_written_calib_txt_reads_as_a_rectified_pair(calib_txt):
    c = read_calibration(calib_txt)
    assert isinstance(c, RectifiedCalibration)
    assert (c.focal_px, c.baseline_mm, c.doffs_px, c.cx, c.cy) == (F, B, DOFFS, CX0, CY)
    assert c.image_size == (W, H) and c.source == str(calib_txt)
    with pytest.raises(CalibrationError, match="already-rectified pair.*read_calibration"):
        StereoCalibration.from_file(calib_txt)


def test_depth_at_a_pixel_is_baseline_f_over_d_plus_doffs(calib_txt, constant_model):
    left, right = random_pair(H, W)
    r = DepthEstimator(constant_model, calibration=calib_txt).predict(left, right)
    np.testing.assert_array_equal(r.rectified_left, left)  # rectified already: the images are not resampled
    assert r.disparity[30, 50] == pytest.approx(10.0)
    assert r.depth[30, 50] == pytest.approx(DEPTH_AT_10_PX, rel=1e-6)
    assert (r.focal_px, r.baseline_mm, r.doffs_px) == (F, B, DOFFS)
    # 3-D points: Z as above, X = (x - cx0) * Z / f, Y = (y - cy) * Z / f with the file's left principal point.
    ys, xs = np.nonzero(r.valid)
    pts = r.points()
    i = int(np.flatnonzero((ys == 30) & (xs == 50))[0])
    np.testing.assert_allclose(pts[i], [(50 - CX0) * DEPTH_AT_10_PX / F, (30 - CY) * DEPTH_AT_10_PX / F,
                                        DEPTH_AT_10_PX], rtol=1e-5)


def test_q_matrix_with_doffs_is_opencvs_for_distinct_principal_points():
    """cv2.stereoRectify without CALIB_ZERO_DISPARITY keeps the principal points apart: its Q is the reference."""
    K0 = np.array([[F, 0, CX0], [0, F, CY], [0, 0, 1]])
    K1 = np.array([[F, 0, CX1], [0, F, CY], [0, 0, 1]])
    *_, Q, _, _ = cv2.stereoRectify(K0, np.zeros((1, 5)), K1, np.zeros((1, 5)), (W, H), np.eye(3),
                                    np.array([[-B], [0.0], [0.0]]), flags=0)
    np.testing.assert_allclose(q_matrix(F, B, CX0, CY, DOFFS), Q, rtol=1e-6, atol=1e-4)  # OpenCV's cx is float32
    d = np.full((H, W), 10.0, np.float32)
    z = cv2.reprojectImageTo3D(d, Q)[..., 2]
    np.testing.assert_allclose(z, DEPTH_AT_10_PX, rtol=1e-5)
    np.testing.assert_allclose(depth_from_disparity(d, F, B, np.ones_like(d, bool), DOFFS), z, rtol=1e-5)


def test_estimator_doffs_px_equals_the_calib_txt(calib_txt, constant_model):
    left, right = random_pair(H, W)
    given = DepthEstimator(constant_model, focal_px=F, baseline_mm=B, doffs_px=DOFFS).predict(left, right)
    assert given.depth[30, 50] == pytest.approx(DEPTH_AT_10_PX, rel=1e-6)
    no_doffs = DepthEstimator(constant_model, focal_px=F, baseline_mm=B).predict(left, right)
    assert no_doffs.depth[30, 50] == pytest.approx(150075.0 / 10.0, rel=1e-6) and no_doffs.doffs_px == 0.0
    for kwargs, message in [
        (dict(doffs_px=DOFFS), "doffs_px needs focal_px and baseline_mm"),
        (dict(focal_px=F, baseline_mm=B, doffs_px=float("nan")), "doffs must be a finite number"),
        (dict(calibration=calib_txt, doffs_px=1.0), "with a calibration they come from it"),
    ]:
        with pytest.raises(ValueError, match=message):
            DepthEstimator(constant_model, **kwargs)


def test_warmup_at_the_files_size_without_rectification(calib_txt, constant_model, monkeypatch):
    from rresm_infer.session import StereoSession

    seen = []
    monkeypatch.setattr(StereoSession, "warmup", lambda self, h, w: seen.append((h, w)))
    est = DepthEstimator(constant_model, calibration=calib_txt, warmup=True)
    assert seen == [(H, W)]  # 64 x 96: multiples of the toy model's 8 already
    with pytest.raises(CalibrationError, match="rectified pair: nothing to rectify"):
        est.rectifier((W, H))
    with pytest.raises(Exception, match=f"images are 64x48 but the calibration {calib_txt} is for {W}x{H}"):
        est.predict(*random_pair(48, 64))


def test_motorcycle_calib_txt(shared_data, constant_model):
    """The real file: values copied by hand from its text, and depth from its ground-truth disparity and from a
    run on its images, both against baseline * f / (d + doffs) computed here."""
    root = shared_data / MOTORCYCLE
    c = read_calibration(root / "calib.txt")
    assert (c.focal_px, c.baseline_mm, c.doffs_px) == (999.421, 193.001, 32.778)
    assert (c.cx, c.cy, c.image_size) == (294.182, 252.932, (741, 497))
    gt = read_pfm(root / "disp0GT.pfm")
    assert 9 < float(np.nanmin(gt[np.isfinite(gt)])) < 10  # the README's range 9.2..62.9 px: read the right way
    ok = valid_disparity(gt) & np.isfinite(gt)
    z = depth_from_disparity(gt, c.focal_px, c.baseline_mm, ok, c.doffs_px)
    np.testing.assert_allclose(z[ok], 193.001 * 999.421 / (gt[ok].astype(np.float64) + 32.778), rtol=1e-6)
    assert 1000 < float(np.median(z[ok])) < 10000  # the motorcycle stands 2-5 m from the rig
    r = DepthEstimator(constant_model, calibration=root / "calib.txt", preset="full").predict(root / "im0.png",
                                                                                              root / "im1.png")
    assert r.depth[200, 400] == pytest.approx(193.001 * 999.421 / (10 + 32.778), rel=1e-6)


def test_command_reads_calib_txt_and_doffs_px(calib_txt, constant_model, tmp_path):
    left, right = random_pair(H, W)
    cv2.imwrite(str(tmp_path / "im0.png"), left)
    cv2.imwrite(str(tmp_path / "im1.png"), right)
    for name, options in (("calib", ["--calib", calib_txt]),
                          ("numbers", ["--focal-px", F, "--baseline-mm", B, "--doffs-px", DOFFS])):
        out = tmp_path / name
        res = CliRunner().invoke(main, [str(a) for a in [tmp_path / "im0.png", tmp_path / "im1.png", "--model",
                                                         constant_model, "-o", out, "--json", *options]])
        assert res.exit_code == 0, res.output
        assert json.loads(res.stdout)["pairs"][0]["depth_mm"]["median"] == pytest.approx(DEPTH_AT_10_PX, rel=1e-6)
        depth = cv2.imread(str(out / "im0_depth.tiff"), cv2.IMREAD_UNCHANGED)
        assert depth[30, 50] == pytest.approx(DEPTH_AT_10_PX, rel=1e-6)
    res = CliRunner().invoke(main, [str(tmp_path / "im0.png"), str(tmp_path / "im1.png"), "--model",
                                    str(constant_model), "--doffs-px", "3"])
    assert res.exit_code == 2 and res.stderr == "rresm-infer: error: --doffs-px needs --focal-px and --baseline-mm\n"


MALFORMED = [
    (CALIB.replace("doffs=40.5\n", ""), "not a Middlebury calib.txt: missing doffs"),
    (CALIB + "some words\n", r"line 11 is not key=value"),
    (CALIB.replace("; 0 0 1]\ncam1", "]\ncam1"), r"line 1: cam0 must be a camera matrix \[f 0 cx; 0 f cy; 0 0 1\]"),
    (CALIB.replace("doffs=40.5", "doffs=forty"), r"line 3: doffs must be a finite number, got 'forty'"),
    (CALIB.replace("baseline=150.0", "baseline=nan"), r"line 4: baseline must be a finite number"),
    (CALIB + "width=97\n", r"key 'width' appears twice \(lines 5 and 11\)"),
    (CALIB.replace("doffs=40.5", "doffs=12"), r"doffs 12 is not cam1's cx minus cam0's \(340.75 - 300.25 = 40.5\)"),
    (CALIB.replace(f"[{F} 0 {CX1}; 0 {F}", f"[{F + 3} 0 {CX1}; 0 {F + 3}"), "cam0 and cam1 differ in focal length"),
    (CALIB.replace("height=64", "height=64.5"), "image size must be two positive integers"),
    (CALIB.replace("baseline=150.0", "baseline=0.15"), "baseline 0.15 mm is outside the plausible range"),
    ("", "calibration file is empty"),
    ("\xff\xfe binary", "not a readable calibration: byte 0 is not text"),
]


@pytest.mark.parametrize("text, message", MALFORMED)
def test_malformed_calib_txt_is_refused_in_one_line_naming_it(tmp_path, text, message):
    path = tmp_path / "calib.txt"
    path.write_bytes(text.encode("latin-1"))
    with pytest.raises(CalibrationError, match=message) as info:
        read_calibration(path)
    assert str(info.value).startswith(f"{path}: ") and "\n" not in str(info.value)


def test_command_refuses_a_malformed_calib_txt_in_one_line(tmp_path, constant_model):
    bad = write(tmp_path / "calib.txt", CALIB.replace("width=96\n", ""))
    left, right = random_pair(H, W)
    cv2.imwrite(str(tmp_path / "im0.png"), left)
    cv2.imwrite(str(tmp_path / "im1.png"), right)
    res = CliRunner().invoke(main, [str(tmp_path / "im0.png"), str(tmp_path / "im1.png"), "--calib", str(bad),
                                    "--model", str(constant_model), "-o", str(tmp_path / "out")])
    assert res.exit_code == 2
    assert res.stderr == f"rresm-infer: error: {bad}: not a Middlebury calib.txt: missing width\n"


def test_median_depth_warning_quotes_depths_with_doffs(calib_txt, model_factory):
    """A median disparity under 2 px is warned about; the depths it quotes are f * B / (d + doffs)."""
    r = DepthEstimator(model_factory(c=1.0), calibration=calib_txt).predict(*random_pair(H, W))
    (w,) = [w for w in r.warnings if w.startswith("median depth")]
    # 150075 / 41.5, / (192 + 40.5) and / (2 + 40.5), by hand.
    assert w.startswith("median depth 3616.3 mm (disparity 1.00 px)") and "645.5..3531 mm" in w


def test_the_package_exports_the_calibration_reader():
    import rresm_infer
    from rresm_infer import calibration

    assert rresm_infer.read_calibration is calibration.read_calibration
    assert rresm_infer.RectifiedCalibration is calibration.RectifiedCalibration
    assert {"read_calibration", "RectifiedCalibration"} <= set(rresm_infer.__all__)


@pytest.mark.parametrize("cam0, message", [
    (f"[{F} 50 {CX0}; 0 {F} {CY}; 0 0 1]", "has skew or shear (50, 0)"),
    (f"[{F} 0 {CX0}; 3 {F} {CY}; 0 0 1]", "has skew or shear (0, 3)"),
    (f"[{F} 0 {CX0}; 0 900 {CY}; 0 0 1]", f"has fx {F:g} and fy 900; the format has one focal length"),
    (f"[{F} 0 1e9; 0 {F} {CY}; 0 0 1]", "principal point (1e+09, 24) lies far outside the 96x64 image"),
    (f"[0.5 0 {CX0}; 0 0.5 {CY}; 0 0 1]", "focal length"),
])
def test_camera_matrices_the_format_cannot_mean_are_refused(tmp_path, cam0, message):
    """Only the last row was checked: skew, fy against fx, shear and an absurd principal point were accepted (the
    PLY then held x from -8e8 mm). cam1 follows cam0 where the test bends it, so only the bent term differs."""
    cam1 = cam0.replace(f"{CX0}", f"{CX1}") if "1e9" not in cam0 else f"[{F} 0 {CX1}; 0 {F} {CY}; 0 0 1]"
    text = CALIB.replace(f"cam0=[{F} 0 {CX0}; 0 {F} {CY}; 0 0 1]", f"cam0={cam0}").replace(
        f"cam1=[{F} 0 {CX1}; 0 {F} {CY}; 0 0 1]", f"cam1={cam1}")
    path = write(tmp_path / "calib.txt", text)
    with pytest.raises(CalibrationError, match=re.escape(message)):
        read_calibration(path)
    out = tmp_path / "out"
    result = CliRunner().invoke(main, [str(path), str(path), "--calib", str(path), "-o", str(out)])
    assert result.exit_code == 2 and "calib.txt" in result.output and message.split(" (")[0] in result.output
