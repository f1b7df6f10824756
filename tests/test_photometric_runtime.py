"""The runtime's OpenCV refinement (rresm_infer/photometric.py) against the float64 loop reference and the graph's
PyTorch module (export/photometric.py) it mirrors."""
import numpy as np
import pytest
import torch
from test_photometric import refine_reference, textured_pair

from export.photometric import PhotometricRefinement
from rresm_infer import photometric
from rresm_infer.photometric import RefinementSettings, refine


def as_uint8_bgr(rgb: np.ndarray) -> np.ndarray:
    """[3, H, W] RGB in [0, 1] -> H x W x 3 uint8 BGR, as the estimator holds rectified views."""
    return np.ascontiguousarray(np.round(np.clip(rgb, 0, 1) * 255).astype(np.uint8).transpose(1, 2, 0)[..., ::-1])


def as_unit_rgb(bgr: np.ndarray) -> np.ndarray:
    return bgr[..., ::-1].transpose(2, 0, 1).astype(np.float64) / 255.0


def random_pair(h: int, w: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    return (rng.integers(0, 256, (h, w, 3), dtype=np.uint8), rng.integers(0, 256, (h, w, 3), dtype=np.uint8))


@pytest.mark.parametrize("shift", [1, 3])
def test_refine_matches_the_float64_loop_definition(shift):
    """Random views and disparities that reach past both ends of the row (the clamped reads)."""
    left, right = random_pair(18, 26, seed=3)
    disparity = np.random.default_rng(4).uniform(-8, 34, (18, 26)).astype(np.float32)
    settings = RefinementSettings(radius=2, window=5, temperature=0.1, shift=shift)
    got = refine(left, right, disparity, settings, threads=1)
    want, want_agreement = refine_reference(as_unit_rgb(left), as_unit_rgb(right), disparity.astype(np.float64),
                                            2, 5, 0.1, 1e-3, shift=shift)
    np.testing.assert_allclose(got.disparity, want, atol=2e-3, rtol=0)
    np.testing.assert_allclose(got.agreement, want_agreement, atol=1e-3, rtol=0)
    assert np.abs(want - disparity).max() > 0.5  # the refinement moved something


@pytest.mark.parametrize("window", [15, 11])
def test_refine_matches_the_graph_module_at_the_shipped_settings(window):
    """A textured 64 x 160 pair at disparity 23.4, started from a smooth wrong guess: the runtime's float32 answer
    equals the PyTorch module's float64 one to 1e-4 px."""
    left, right = textured_pair(64, 160, shift=23.4, seed=2)
    start = (23.4 + 2.0 * np.sin(np.arange(160) / 17.0))[None, :].repeat(64, 0)
    settings = RefinementSettings(window=window)
    got = refine(as_uint8_bgr(left), as_uint8_bgr(right), start.astype(np.float32), settings)
    module = PhotometricRefinement(4, window, 0.1, shift=5).double()
    l8, r8 = (torch.from_numpy(as_unit_rgb(as_uint8_bgr(v)))[None] for v in (left, right))
    with torch.no_grad():
        want, want_agreement = module.refine_with_agreement(l8, r8, torch.from_numpy(start)[None, None])
    np.testing.assert_allclose(got.disparity, want[0, 0].numpy(), atol=1e-4, rtol=0)
    np.testing.assert_allclose(got.agreement, want_agreement[0, 0].numpy(), atol=1e-4, rtol=0)
    inner = got.disparity[8:-8, 40:-16]
    assert abs(float(np.median(inner)) - 23.4) < 0.1  # and it found the shift


def test_rgb_order_gives_the_bgr_answer():
    left, right = random_pair(20, 40, seed=5)
    d = np.full((20, 40), 5.0, np.float32)
    bgr = refine(left, right, d)
    rgb = refine(left[..., ::-1].copy(), right[..., ::-1].copy(), d, color_order="RGB")
    np.testing.assert_allclose(rgb.disparity, bgr.disparity, atol=1e-4)  # the grey sum's order of terms differs


def test_strips_and_threads_give_the_whole_image_answer(monkeypatch):
    """The image is cut into strips of rows with a halo: the answer is the whole image's, at any thread count."""
    left, right = random_pair(300, 64, seed=6)
    d = np.random.default_rng(7).uniform(0, 20, (300, 64)).astype(np.float32)
    one = refine(left, right, d, threads=1)
    two = refine(left, right, d, threads=2)
    np.testing.assert_array_equal(one.disparity, two.disparity)
    monkeypatch.setattr(photometric, "_STRIP_ROWS", 10_000)  # one strip: no halo involved
    whole = refine(left, right, d, threads=1)
    np.testing.assert_allclose(one.disparity, whole.disparity, atol=1e-5, rtol=0)
    np.testing.assert_allclose(one.agreement, whole.agreement, atol=1e-5, rtol=0)


def test_refine_refuses_mismatched_shapes_and_bad_settings():
    left, right = random_pair(10, 12, seed=0)
    with pytest.raises(ValueError, match="H x W"):
        refine(left, right, np.zeros((10, 11), np.float32))
    with pytest.raises(ValueError, match="window"):
        RefinementSettings(window=4)
    with pytest.raises(ValueError, match="radius"):
        RefinementSettings(radius=0)
