"""Swapped raw views that the calibration gives away: rectified the other way round, the rows agree.

Synthetic: a random point cloud on a smooth surface, projected through two cameras with distinct intrinsics,
distortion and rotation (always present). Real: the Hamlyn phantom, whose swap the calibration shows (19 px rows),
and SCARED d1k1 raw, whose swap it cannot show (the two orders' rows agree to 0.01 px), both measured here.
"""
import json
import logging
from pathlib import Path

import cv2
import numpy as np
import pytest
from click.testing import CliRunner

from rresm_infer import DepthEstimator
from rresm_infer.alignment import SWAP_FIT_FACTOR, SWAP_FIT_MIN_PX, check_alignment
from rresm_infer.calibration import StereoCalibration
from rresm_infer.cli import main
from rresm_infer.images import load_pair
from rresm_infer.rectification import StereoRectifier

SAMPLE = Path(__file__).parents[1] / "examples" / "sample"
W, H = 640, 480
K1 = np.array([[500.0, 0, 300], [0, 500, 250], [0, 0, 1]])
D1 = np.array([-0.03, 0.01, 0.0005, -0.0005, 0.0])
T = np.array([-5.0, 0.05, 0.1])
# Camera 2's cx is 50 px right of camera 1's, so a swap keeps disparities positive (the SCARED case). "strong"
# differs a lot (swapped, rows 27 px apart: the misalignment warning alone would fire, naming the wrong cause);
# "silent" by 0.2 px in cy, 10 % in distortion and 1 degree (swapped, rows 1.5 px apart: under every other check's
# threshold). Over seeds 0-5: swapped 25.4-28.8 px and 1.12-1.89 px against 0.07-0.13 px the other way round.
CAMERAS_2 = {
    "strong": (np.array([[505.0, 0, 350], [0, 505, 242], [0, 0, 1]]),
               np.array([0.08, -0.02, -0.001, 0.0015, 0.0]), (0.8, -1.5, 0.5)),
    "silent": (np.array([[505.0, 0, 350], [0, 505, 249.8], [0, 0, 1]]), D1 * 0.9, (0.0, -1.0, 0.0)),
}
SWAP_WARNING = "views look swapped: the calibration fits them better the other way round (median vertical error"


def point_cloud(n=6000, seed=0):
    """Points on a smooth curved surface 50-70 mm away (so neighbouring points move together), random grey levels."""
    rng = np.random.default_rng(seed)
    u, v = rng.uniform(-60, W + 60, n), rng.uniform(-60, H + 60, n)
    x, y = (u - K1[0, 2]) / K1[0, 0], (v - K1[1, 2]) / K1[1, 1]
    z = 60 + 10 * np.sin(3 * x) + 8 * y
    return np.column_stack([x * z, y * z, z]), rng.uniform(60, 255, n)


def render(points, levels, K, D, R, t):
    """The cloud as blurred dots seen by a camera; also the exact pixel of each point."""
    px, _ = cv2.projectPoints(points, cv2.Rodrigues(R)[0], t, K, D)
    px = px.reshape(-1, 2)
    img = np.zeros((H, W), np.float32)
    for (x, y), g in zip(px, levels):
        cv2.circle(img, (int(round(x * 16)), int(round(y * 16))), 32, float(g), -1, cv2.LINE_AA, 4)  # 1/16 px
    img = cv2.GaussianBlur(img, (0, 0), 1.0)
    return cv2.cvtColor(np.clip(img, 0, 255).astype(np.uint8), cv2.COLOR_GRAY2BGR), px


def rectified_dy(left_px, right_px, cam_left, cam_right, rect):
    """Median |dy| of exact raw pixels rectified with the given (K, D, R_rect, P) per view: the reference."""
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 20, 1e-9)
    yl, yr = (cv2.undistortPoints(p.reshape(-1, 1, 2), K, D, R=Rr, P=P, criteria=crit).reshape(-1, 2)[:, 1]
              for p, (K, D, Rr, P) in ((left_px, cam_left), (right_px, cam_right)))
    return float(np.median(np.abs(yl - yr)))


@pytest.fixture(scope="module", params=sorted(CAMERAS_2))
def synthetic(request):
    K2, D2, degrees = CAMERAS_2[request.param]
    R = cv2.Rodrigues(np.deg2rad(degrees))[0]
    points, levels = point_cloud()
    img_1, px_1 = render(points, levels, K1, D1, np.eye(3), np.zeros(3))
    img_2, px_2 = render(points, levels, K2, D2, R, T)
    rect = StereoRectifier(StereoCalibration(K1, D1, K2, D2, R, T, (W, H), "synthetic"), (W, H))
    seen = np.all((px_1 > 0) & (px_1 < (W, H)) & (px_2 > 0) & (px_2 < (W, H)), axis=1)
    cam_1, cam_2 = (K1, D1, rect.R1, rect.P1), (K2, D2, rect.R2, rect.P2)
    # Camera 2's picture passed as the left view: rectified with camera 1's model, and camera 1's with camera 2's.
    swapped_ref = rectified_dy(px_2[seen], px_1[seen], cam_1, cam_2, rect)
    checks = {}
    for order, (left, right) in {"given": (img_1, img_2), "swapped": (img_2, img_1)}.items():
        left_r, right_r = rect.rectify(left, right)
        checks[order] = check_alignment(left_r, right_r, rect.valid_left(), rectifier=rect)
    return request.param, checks, swapped_ref


def test_synthetic_in_order_is_not_warned(synthetic):
    name, checks, swapped_ref = synthetic
    a = checks["given"]
    assert a.matches >= 30 and a.median_abs_dy_px < 0.3  # exact renders: only tracking noise
    assert a.fits_swapped is False and a.swapped is False
    # The same tracks rectified the other way round land where the cloud's exact pixels do, rows apart.
    assert a.other_order_abs_dy_px == pytest.approx(swapped_ref, rel=0.25)  # strong 27.1 vs 28.4, silent 1.53 vs 1.51
    assert not any("swapped" in w or "rows disagree" in w for w in a.warnings())


def test_synthetic_swapped_is_warned(synthetic):
    name, checks, swapped_ref = synthetic
    a = checks["swapped"]
    assert a.median_abs_dy_px == pytest.approx(swapped_ref, rel=0.25)  # strong 27.3 vs 28.4 px, silent 1.46 vs 1.51
    assert a.other_order_abs_dy_px < 0.3 and a.median_abs_dy_px > SWAP_FIT_FACTOR * a.other_order_abs_dy_px
    assert a.negative_dx_fraction == 0 and a.median_dx_px > 20  # the sign check alone sees a pair in order
    assert a.misaligned is (name == "strong")
    assert a.fits_swapped is True and a.swapped is True and a.as_dict()["swapped"] is True
    (w,) = a.warnings()  # the swap replaces "rows disagree": the calibration is fine, the order is not
    assert w.startswith(SWAP_WARNING) and f"{a.median_abs_dy_px:.1f} px vs {a.other_order_abs_dy_px:.1f} px)" in w


def test_identical_cameras_and_rectified_inputs_say_nothing():
    """The sample's calibration has two identical cameras and no distortion or rotation: both orders measure the
    same rows, so the fit cannot tell and does not guess (the disparity sign check still catches that swap)."""
    calib = StereoCalibration.from_file(SAMPLE / "endoscope_calibration.yaml")
    rect = StereoRectifier(calib, (640, 512))
    left, right = load_pair(SAMPLE / "left.png", SAMPLE / "right.png")
    for a_img, b_img in ((left, right), (right, left)):
        lr, rr = rect.rectify(a_img, b_img)
        a = check_alignment(lr, rr, rect.valid_left(), rectifier=rect)
        assert a.other_order_abs_dy_px == pytest.approx(a.median_abs_dy_px, abs=1e-3)
        assert a.fits_swapped is False and not any(SWAP_WARNING in w for w in a.warnings())
        bare = check_alignment(a_img, b_img)  # no calibration: nothing to refit
        assert bare.other_order_abs_dy_px is None and bare.fits_swapped is None


def test_small_misfit_is_not_a_swap():
    """Under SWAP_FIT_MIN_PX the rows are tracking noise, however much better the other order does."""
    from rresm_infer.alignment import AlignmentCheck

    ok = AlignmentCheck(SWAP_FIT_MIN_PX * 0.99, 0.0, 50, other_order_abs_dy_px=0.01, other_order_dx_px=30.0,
                        negative_dx_fraction=0.0, median_dx_px=30.0)
    assert ok.fits_swapped is False and ok.swapped is False
    backward = AlignmentCheck(5.0, 0.0, 50, other_order_abs_dy_px=0.1, other_order_dx_px=-30.0,
                              negative_dx_fraction=0.0, median_dx_px=30.0)
    assert backward.fits_swapped is False  # the other order would need disparities pointing the wrong way


# ---------------------------------------------------------------------------------------------------------------
# The shared real pairs.

HAMLYN = "hamlyn_phantom_f7_0100"
D1K1 = "scared_d1k1_raw_rectified"


def hamlyn_calibration(root) -> StereoCalibration:
    l2r = np.loadtxt(root / "calib.l2r.4x4")
    return StereoCalibration(
        np.loadtxt(root / "calib.left.intrinsic.txt"), np.loadtxt(root / "calib.left.distortion.txt"),
        np.loadtxt(root / "calib.right.intrinsic.txt"), np.loadtxt(root / "calib.right.distortion.txt"),
        l2r[:3, :3], l2r[:3, 3], (360, 288), str(root),
    )


def write_yaml(calib: StereoCalibration, path) -> None:
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    for key, value in (("M1", calib.K1), ("D1", calib.D1), ("M2", calib.K2), ("D2", calib.D2), ("R", calib.R),
                       ("T", calib.T)):
        fs.write(key, np.asarray(value))
    fs.write("image_width", calib.image_size[0])
    fs.write("image_height", calib.image_size[1])
    fs.release()


def test_hamlyn_swapped_is_warned(shared_data, model_factory, caplog, tmp_path):
    root = shared_data / HAMLYN
    left, right = root / "f7_dynamic_deint_L_0100.png", root / "f7_dynamic_deint_R_0100.png"
    est = DepthEstimator(model_factory(c=10.0), hamlyn_calibration(root))
    caplog.set_level(logging.WARNING, logger="rresm_infer")
    good, bad = est.predict(left, right), est.predict(right, left)
    assert good.alignment.fits_swapped is False and not any("swapped" in w for w in good.warnings)
    assert good.alignment.median_abs_dy_px < 1.0  # measured 0.48 px
    # Two independent track sets, one geometry: each order's rows as given are the other's rectified back.
    assert bad.alignment.median_abs_dy_px == pytest.approx(good.alignment.other_order_abs_dy_px, rel=0.1)  # ~19.1
    assert bad.alignment.other_order_abs_dy_px == pytest.approx(good.alignment.median_abs_dy_px, abs=0.3)
    assert bad.alignment.fits_swapped is True and bad.alignment.median_dx_px > 0  # dx alone looks in order
    (w,) = [w for w in bad.warnings if w.startswith(SWAP_WARNING)]
    assert f"{bad.alignment.median_abs_dy_px:.1f} px vs {bad.alignment.other_order_abs_dy_px:.1f} px)" in w
    assert not any("rows disagree" in w for w in bad.warnings)
    assert any(SWAP_WARNING in rec.getMessage() and "f7_dynamic_deint_R_0100.png" in rec.getMessage()
               for rec in caplog.records)

    calib = tmp_path / "hamlyn.yaml"
    write_yaml(hamlyn_calibration(root), calib)
    args = [str(right), str(left), "--calib", str(calib), "--model", str(model_factory(c=10.0))]
    res = CliRunner().invoke(main, [*args, "-o", str(tmp_path / "json"), "--json"])
    assert res.exit_code == 0, res.output
    (pair,) = json.loads(res.stdout)["pairs"]
    assert pair["alignment"]["swapped"] is True and pair["alignment"]["other_order_median_abs_dy_px"] < 1.0
    assert any(w.startswith(SWAP_WARNING) for w in pair["warnings"])
    res = CliRunner().invoke(main, [*args, "-o", str(tmp_path / "plain")])
    assert res.exit_code == 0, res.output
    assert len([line for line in res.stderr.splitlines() if SWAP_WARNING in line]) == 1, res.stderr


def test_scared_d1k1_raw_swap_cannot_be_told(shared_data, model_factory):
    """SCARED dataset 1's cameras differ in cx by 91 px and in almost nothing else a row can show: rectified either
    way round the same tracks' rows agree to 0.01 px, both ~0.5 px (the calibration's own error). So the swap,
    which maps d to ~183 - d (a consistent scene at 38.9 mm, truth 58.7), is not caught, and no good pair is
    called swapped."""
    root = shared_data / D1K1
    est = DepthEstimator(model_factory(c=20.0), root / "endoscope_calibration_RECONSTRUCTED.yaml", scale=0.5)
    left, right = root / "raw" / "Left_Image.png", root / "raw" / "Right_Image.png"
    for result in (est.predict(left, right), est.predict(right, left)):
        a = result.alignment
        assert a.matches >= 50 and a.median_abs_dy_px < 1.0
        assert a.other_order_abs_dy_px == pytest.approx(a.median_abs_dy_px, abs=0.05)
        assert a.fits_swapped is False and a.swapped is False and a.median_dx_px > 50
        assert not any("swapped" in w for w in result.warnings)


def left_right_agreement(result, back: DepthEstimator) -> float:
    """Share of the valid pixels whose disparity the pair run the other way round (the rectified views mirrored
    and exchanged, which gives the right view's disparity) meets within 1 px at the matched pixel."""
    mirrored = back.predict(np.ascontiguousarray(result.rectified_right[:, ::-1]),
                            np.ascontiguousarray(result.rectified_left[:, ::-1]))
    right_disparity = mirrored.disparity[:, ::-1]
    ys, xs = np.nonzero(result.valid)
    d = result.disparity[ys, xs]
    xr = np.rint(xs - d).astype(int)
    inside = (xr >= 0) & (xr < right_disparity.shape[1])
    return float(np.mean(np.abs(d[inside] - right_disparity[ys[inside], xr[inside]]) <= 1.0))


def test_scared_d1k1_raw_swap_is_as_consistent_to_the_network(shared_data):
    """The network's own signals do not tell the swap either (docs/robustness.md has the numbers): swapped, the
    pair is about as valid, as confident and as left-right consistent as in its true order."""
    root = shared_data / D1K1
    est = DepthEstimator(calibration=root / "endoscope_calibration_RECONSTRUCTED.yaml", preset="fast")
    back = DepthEstimator(preset="fast", align_rows=False, alignment_check=False)
    left, right = root / "raw" / "Left_Image.png", root / "raw" / "Right_Image.png"
    good, bad = est.predict(left, right), est.predict(right, left)
    assert np.nanmedian(good.depth) == pytest.approx(59, abs=2) and np.nanmedian(bad.depth) == pytest.approx(39, abs=2)
    assert abs(good.valid.mean() - bad.valid.mean()) < 0.05  # measured 0.923 / 0.906
    assert abs(good.confidence.mean() - bad.confidence.mean()) < 0.02  # 0.969 / 0.964
    agree_good, agree_bad = left_right_agreement(good, back), left_right_agreement(bad, back)
    assert agree_good > 0.8 and agree_bad > 0.8 and abs(agree_good - agree_bad) < 0.05  # 0.862 / 0.893
