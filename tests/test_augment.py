"""Augmentations: geometric ones keep the ground truth exact (checked by warping a clean synthetic pair), the
photometric one leaves it untouched, and all are deterministic in the Generator."""
from __future__ import annotations

import dataclasses

import cv2
import numpy as np
import pytest

from export.augment import (Augmentation, StereoSample, centre_crop, crop, flip_vertical, photometric,
                            random_crop, swap_and_mirror)
from export.synthetic import render_pair

# Seeds whose 96x128 scenes hold an instrument or a flap: disparity jumps and occlusions to keep consistent.
SEEDS = (1, 4, 7)


def _sample(seed: int) -> StereoSample:
    p = render_pair(seed, 96, 128, focal_px=517.5, clean=True)
    return StereoSample(p.left.astype(np.float32) / 255, p.right.astype(np.float32) / 255, p.disparity_left,
                        p.occlusion_left, p.disparity_right)


@pytest.fixture(scope="module")
def samples() -> list[StereoSample]:
    return [_sample(s) for s in SEEDS]


def _sample_rows(image: np.ndarray, xs: np.ndarray) -> np.ndarray:
    ys = np.ascontiguousarray(np.broadcast_to(np.arange(xs.shape[0], dtype=np.float32)[:, None], xs.shape))
    return cv2.remap(image.astype(np.float32), xs.astype(np.float32), ys, cv2.INTER_LINEAR)


def _smooth(disparity: np.ndarray, radius: int = 6) -> np.ndarray:
    jump = np.zeros(disparity.shape, bool)
    jump[:, 1:] |= np.abs(np.diff(disparity, axis=1)) > 0.5
    jump[1:, :] |= np.abs(np.diff(disparity, axis=0)) > 0.5
    return ~cv2.dilate(jump.astype(np.uint8), np.ones((2 * radius + 1,) * 2, np.uint8)).astype(bool)


def _visible_by_consistency(s: StereoSample) -> np.ndarray:
    """Reference visibility without the occlusion map: the right view sees the same disparity at the match."""
    xs = np.arange(s.shape[1])[None, :] - s.disparity
    back = _sample_rows(s.disparity_right, xs)
    return (np.abs(back - s.disparity) < 0.05) & (xs >= 0) & (xs <= s.shape[1] - 1)


def _assert_views_correspond(s: StereoSample) -> None:
    """right warped by disparity reproduces left wherever the point is seen by both and the surface is smooth."""
    # Away from depth edges in both views: a soft tissue border blends with what is behind it, view by view.
    match = np.clip(np.rint(np.arange(s.shape[1])[None, :] - s.disparity).astype(int), 0, s.shape[1] - 1)
    smooth_at_match = _smooth(s.disparity_right)[np.arange(s.shape[0])[:, None], match]
    ok = (s.disparity > 0) & ~s.occlusion & _visible_by_consistency(s) & _smooth(s.disparity) & smooth_at_match
    assert ok.mean() > 0.05

    def error(shift: float) -> np.ndarray:
        warped = _sample_rows(s.right, np.arange(s.shape[1])[None, :] - s.disparity - shift)
        return np.abs(warped - s.left).max(axis=-1)[ok]

    err = error(0.0)
    assert err.mean() < 1.5 / 255 and np.percentile(err, 98) < 5 / 255
    # Control: a correspondence one pixel off is clearly worse, so the check can tell.
    assert error(1.0).mean() > 2 * err.mean()


def test_the_unaugmented_pairs_correspond(samples):
    for s in samples:
        _assert_views_correspond(s)


def test_crop_cuts_the_same_window_everywhere_and_pads_outside(samples):
    s = samples[0]
    c = crop(s, 10, 20, 40, 60)
    for name in ("left", "right", "disparity", "occlusion", "disparity_right"):
        np.testing.assert_array_equal(getattr(c, name), getattr(s, name)[10:50, 20:80])
    assert c.occlusion_right is None
    padded = crop(s, -4, 120, 20, 16)
    assert padded.shape == (20, 16)
    np.testing.assert_array_equal(padded.disparity[4:, :8], s.disparity[:16, 120:])
    assert (padded.disparity[:4] == 0).all() and (padded.left[:, 8:] == 0).all()
    assert not padded.occlusion[:4].any()


def test_random_crop_is_some_window_of_the_sample(samples):
    s = samples[1]
    rng = np.random.default_rng(0)
    for _ in range(5):
        c = random_crop(s, (48, 64), rng)
        # Reference: search every window position for the one the crop reproduces.
        hits = [(y, x) for y in range(96 - 48 + 1) for x in range(128 - 64 + 1)
                if np.array_equal(s.disparity[y:y + 48, x:x + 64], c.disparity)]
        assert len(hits) == 1
        y, x = hits[0]
        np.testing.assert_array_equal(c.right, s.right[y:y + 48, x:x + 64])
        _assert_views_correspond(c)
    assert random_crop(s, (128, 160), rng).shape == (128, 160)
    np.testing.assert_array_equal(centre_crop(s, (32, 32)).left, s.left[32:64, 48:80])


def test_vertical_flip_keeps_correspondence(samples):
    for s in samples:
        f = flip_vertical(s)
        np.testing.assert_array_equal(f.left, s.left[::-1])
        np.testing.assert_array_equal(f.disparity, s.disparity[::-1])
        _assert_views_correspond(f)


def test_swap_and_mirror_keeps_correspondence(samples):
    for s in samples:
        m = swap_and_mirror(s)
        np.testing.assert_array_equal(m.left, s.right[:, ::-1])
        assert not m.occlusion.any()  # the source has no right-view occlusion map: unknown
        _assert_views_correspond(m)
        back = swap_and_mirror(m)
        for name in ("left", "right", "disparity", "disparity_right", "occlusion"):
            np.testing.assert_array_equal(getattr(back, name), getattr(s, name))
    with pytest.raises(ValueError):
        swap_and_mirror(dataclasses.replace(samples[0], disparity_right=None))


def test_photometric_changes_the_images_a_little_and_not_the_truth(samples):
    s = samples[0]
    out = photometric(s, np.random.default_rng(3))
    np.testing.assert_array_equal(out.disparity, s.disparity)
    np.testing.assert_array_equal(out.occlusion, s.occlusion)
    for before, after in ((s.left, out.left), (s.right, out.right)):
        assert after.dtype == np.float32 and after.min() >= 0 and after.max() <= 1
        assert 0.005 < np.abs(after - before).mean() < 0.3
    # The two views change nearly alike: their mean intensities move by about the same factor.
    ratio_left = out.left.mean() / s.left.mean()
    ratio_right = out.right.mean() / s.right.mean()
    assert abs(ratio_left - ratio_right) < 0.1 * ratio_left
    again = photometric(s, np.random.default_rng(3))
    np.testing.assert_array_equal(again.left, out.left)


def test_augmentation_is_deterministic_and_keeps_the_truth(samples):
    aug = Augmentation(crop=(64, 96), p_photometric=0.0)
    for i, s in enumerate(samples * 3):
        a = aug(s, np.random.default_rng(i))
        b = aug(s, np.random.default_rng(i))
        for name in ("left", "right", "disparity", "occlusion"):
            np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
        assert a.shape == (64, 96)
        _assert_views_correspond(a)
    with_photo = Augmentation(crop=(64, 96))(samples[0], np.random.default_rng(1))
    assert with_photo.left.shape == (64, 96, 3)


def test_swap_only_where_the_right_truth_is_known(samples):
    always_swap = Augmentation(p_flip_vertical=0.0, p_swap=1.0, p_photometric=0.0)
    s = samples[2]
    np.testing.assert_array_equal(always_swap(s, np.random.default_rng(0)).left, swap_and_mirror(s).left)
    no_right = dataclasses.replace(s, disparity_right=None)
    np.testing.assert_array_equal(always_swap(no_right, np.random.default_rng(0)).left, s.left)
