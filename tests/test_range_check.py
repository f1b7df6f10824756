"""Issue 31, item 2: disparities beyond the network's range are not valid, with a warning; within it, nothing changes.

A textured fronto-parallel plane at a known disparity: 250 px is beyond the shipped network's 192 px at 640 x 384
(the balanced preset runs that size as it is). Before, about a thousand of its pixels came back valid at 60-170 px
with confidence 0.84, and no warning fired.
"""
from __future__ import annotations

import json
import re
import subprocess
import sys

import cv2
import numpy as np
import pytest

from rresm_infer import DepthEstimator
from rresm_infer.range_check import (LOW_CONFIDENCE_SHARE, TOP_OF_RANGE, TOP_SHARE, beyond_range, probe_size,
                                     range_symptom)

W, H = 640, 384
BEYOND = "beyond the network's"


def plane(d: float, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """A BGR pair of multi-scale noise whose every left pixel x matches right pixel x - d."""
    rng = np.random.default_rng(seed)
    texture = np.zeros((H, W + int(np.ceil(d)) + 2), np.float32)
    for sigma, weight in ((1.0, 1.0), (3.0, 0.8), (8.0, 0.5)):
        texture += weight * cv2.GaussianBlur(rng.random(texture.shape).astype(np.float32), (0, 0), sigma)
    grey = cv2.normalize(texture, None, 30, 225, cv2.NORM_MINMAX)
    xs, ys = np.meshgrid(np.arange(W, dtype=np.float32), np.arange(H, dtype=np.float32))
    left = cv2.remap(grey, xs, ys, cv2.INTER_LINEAR)
    right = cv2.remap(grey, xs + np.float32(d), ys, cv2.INTER_LINEAR)
    return tuple(np.repeat(v.astype(np.uint8)[..., None], 3, 2) for v in (left, right))  # type: ignore[return-value]


@pytest.fixture(scope="module")
def estimators():
    return {check: DepthEstimator(focal_px=1000.0, baseline_mm=5.0, range_check=check) for check in (True, False)}


def wrong_valid(result, d: float) -> int:
    """Valid pixels more than 3 px from the truth, among those whose match lies in the right view (x >= d): the
    others have nothing to match, at any range."""
    matchable = np.arange(W)[None, :] >= d + 4
    return int(np.count_nonzero(result.valid & matchable & (np.abs(result.disparity - d) > 3)))


def test_a_plane_beyond_the_range_has_no_wrong_valid_pixel(estimators):
    left, right = plane(250.0)
    before = estimators[False].predict(left, right)
    assert before.network_size == (W, H) and before.beyond_range_fraction is None
    assert wrong_valid(before, 250.0) > 100 and not any(BEYOND in w for w in before.warnings)
    result = estimators[True].predict(left, right)
    assert wrong_valid(result, 250.0) == 0
    assert result.beyond_range_fraction > 0.5 and "range_check" in result.timings
    assert sum(BEYOND in w for w in result.warnings) == 1
    # The warning names the scale whose network reaches 250 px, and at that scale the plane is found, not dropped.
    # The model enlarges a 384 px tall input to its min_network_side (512) before the scale: 192 px put 250 at 0.8
    # of the range at a network of 0.614 of the input's width, a scale of 0.614 * 384 / 512 = 0.46.
    warning = next(w for w in result.warnings if BEYOND in w)
    scale = float(re.search(r"scale=(\d\.\d\d)", warning).group(1))
    assert 0.40 <= scale <= 0.8 * 192 / 250 * 384 / 512
    reached = DepthEstimator(focal_px=1000.0, baseline_mm=5.0, scale=scale).predict(left, right)
    matchable = np.arange(W)[None, :] >= 254
    assert reached.beyond_range_fraction in (None, 0.0)
    assert np.mean(reached.valid[:, 254:]) > 0.8 and wrong_valid(reached, 250.0) < 0.01 * matchable.sum() * H


def test_a_plane_just_inside_the_range_keeps_its_pixels():
    """A plane at 0.88 of the range (244 of 277 px, the network at 444 x 266): the probe at a quarter of that size
    put a fifth of it at about 450 px, confidently, and the check took 21 % of the plane's right pixels out of
    ``valid``. The views match far better at the first pass's 244 px, so the plane stays."""
    left, right = plane(244.0, seed=1)
    on = DepthEstimator(focal_px=1000.0, baseline_mm=5.0, scale=0.52).predict(left, right)
    off = DepthEstimator(focal_px=1000.0, baseline_mm=5.0, scale=0.52, range_check=False).predict(left, right)
    assert on.network_size == (444, 266) and "range_check" in on.timings  # the symptom fired and the probe ran
    right_pixels = off.valid & (np.arange(W)[None, :] >= 248) & (np.abs(off.disparity - 244.0) <= 3)
    assert right_pixels.sum() > 0.5 * H * W
    assert np.count_nonzero(right_pixels & ~on.valid) < 0.001 * right_pixels.sum()


def test_matched_better_keeps_the_regions_the_views_agree_with():
    """Two candidate regions on a plane at 30 px: where the probe says 30 (the first pass 12) the region is beyond
    the first pass; where it says 60 (the first pass 30) it is not; a region whose probe match leaves the view
    cannot be compared and stays."""
    from rresm_infer.range_check import matched_better

    left, right = plane(30.0)
    first = np.full((H, W), 30.0, np.float32)
    probe = np.full((H, W), 30.0, np.float32)
    first[:, 100:200] = 12.0
    probe[:, 300:400] = 60.0
    probe[:, 0:20] = 60.0
    candidate = np.zeros((H, W), bool)
    candidate[:, 100:200] = candidate[:, 300:400] = candidate[:, 0:20] = True
    kept = matched_better(candidate, probe, first, left, right)
    assert kept[:, 100:200].all() and not kept[:, 300:400].any() and kept[:, 0:20].all()


@pytest.mark.parametrize("d", [40.0, 150.0])
def test_planes_within_the_range_are_unchanged(estimators, d):
    left, right = plane(d)
    on, off = estimators[True].predict(left, right), estimators[False].predict(left, right)
    assert np.array_equal(on.valid, off.valid) and np.array_equal(on.disparity, off.disparity)
    assert on.beyond_range_fraction in (None, 0.0)
    assert on.valid.mean() > 0.5 and wrong_valid(on, d) == 0


def test_the_command_reports_it_and_can_turn_it_off(tmp_path):
    left, right = plane(250.0)
    cv2.imwrite(str(tmp_path / "left.png"), left)
    cv2.imwrite(str(tmp_path / "right.png"), right)
    fractions = []
    for extra in ([], ["--no-range-check"]):
        proc = subprocess.run(
            [sys.executable, "-m", "rresm_infer", tmp_path / "left.png", tmp_path / "right.png", "-o",
             tmp_path / "out", "--json", "--focal-px", "1000", "--baseline-mm", "5", *extra],
            capture_output=True, text=True, timeout=300)
        assert proc.returncode == 0, proc.stderr
        entry = json.loads(proc.stdout)["pairs"][0]
        fractions.append(entry["beyond_range_fraction"])
        assert any(BEYOND in w for w in entry["warnings"]) == (not extra)
    assert fractions[0] > 0.5 and fractions[1] is None


def test_range_check_must_be_a_bool():
    with pytest.raises(ValueError, match="range_check"):
        DepthEstimator(range_check="yes")  # type: ignore[arg-type]


def test_the_symptom_thresholds():
    content = np.ones((10, 100), bool)
    confidence = np.ones((10, 100), np.float32)
    disparity = np.full((10, 100), 10.0, np.float32)
    low = int(LOW_CONFIDENCE_SHARE * content.size)
    confidence.flat[:low] = 0.5
    assert not range_symptom(disparity, confidence, content, 100.0, 0.8)  # exactly the share: not over it
    confidence.flat[low] = 0.5
    assert range_symptom(disparity, confidence, content, 100.0, 0.8)
    confidence[:] = 1.0
    top = int(TOP_SHARE * content.size)
    disparity.flat[:top + 1] = TOP_OF_RANGE * 100.0
    assert range_symptom(disparity, confidence, content, 100.0, 0.8)
    content.flat[:top + 1] = False  # outside the content the same values do not count
    assert not range_symptom(disparity, confidence, content, 100.0, 0.8)


def test_the_probe_size():
    assert probe_size((640, 384)) == (160, 96)
    assert probe_size((160, 128)) == (80, 64)  # no smaller than 64 px: twice the range, not four times
    assert probe_size((100, 80)) is None  # 1.25 times the range is not worth a pass


def test_beyond_is_each_region_the_probe_is_sure_of_somewhere():
    disparity = np.zeros((20, 30), np.float32)
    disparity[2:8, 2:10] = 300.0  # a region beyond, sure at one pixel
    disparity[12:18, 15:25] = 300.0  # a region beyond, nowhere sure
    disparity[2:8, 20:28] = 150.0  # sure, within the range
    confidence = np.full((20, 30), 0.5, np.float32)
    confidence[4, 5] = 0.9
    confidence[2:8, 20:28] = 0.9
    expected = np.zeros((20, 30), bool)
    expected[2:8, 2:10] = True
    assert np.array_equal(beyond_range(disparity, confidence, 192.0, 0.8), expected)
