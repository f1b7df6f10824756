"""Photometric refinement (export/photometric.py) against a float64 reference written with explicit loops."""
import numpy as np
import pytest
import torch

from export.photometric import BoxMean, PhotometricRefinement


def box_reference(a: np.ndarray, size: int) -> np.ndarray:
    """k x k mean with replicated borders: every window position clamped into the image, one term at a time."""
    h, w = a.shape
    r = size // 2
    out = np.zeros_like(a)
    for dy in range(-r, r + 1):
        for dx in range(-r, r + 1):
            ys = np.clip(np.arange(h) + dy, 0, h - 1)
            xs = np.clip(np.arange(w) + dx, 0, w - 1)
            out += a[ys][:, xs]
    return out / size**2


def bilinear_row(row: np.ndarray, x: np.ndarray) -> np.ndarray:
    x = np.clip(x, 0, len(row) - 1)
    x0 = np.floor(x).astype(int)
    x1 = np.minimum(x0 + 1, len(row) - 1)
    t = x - x0
    return row[x0] * (1 - t) + row[x1] * t


def shifted_minimum_reference(a: np.ndarray, size: int) -> np.ndarray:
    """The least value over the size x size neighbours of each pixel that lie inside the image, one pixel at a time."""
    h, w = a.shape
    r = size // 2
    return np.array([[a[max(0, y - r):y + r + 1, max(0, x - r):x + r + 1].min() for x in range(w)] for y in range(h)])


def refine_reference(left, right, disparity, radius, window, temperature, floor, presmooth=3, shift=1):
    """The refinement's definition in float64: grey, smoothed, zero-mean; warp per offset, windowed SAD (the least
    over the shifted windows), then per pixel a parabola vertex per offset and their softmax-weighted mean; the
    agreement from the centred windows' costs."""
    grey = np.array([0.299, 0.587, 0.114], dtype=np.float32).astype(np.float64)  # the module's float32 constants
    gl = box_reference(np.tensordot(grey, left, 1), presmooth)
    gr = box_reference(np.tensordot(grey, right, 1), presmooth)
    gl, gr = gl - box_reference(gl, window), gr - box_reference(gr, window)
    offsets = np.arange(-radius - 1, radius + 2, dtype=np.float64)
    h, w = gl.shape
    costs = []
    for o in offsets:
        warped = np.stack([bilinear_row(gr[y], np.arange(w) - disparity[y] - o) for y in range(h)])
        costs.append(box_reference(np.abs(gl - warped), window))
    texture = box_reference(np.abs(gl), window)
    shifted = [shifted_minimum_reference(cost, shift) for cost in costs]
    move, agreement = np.zeros((h, w)), np.zeros((h, w))
    for y in range(h):
        for x in range(w):
            c = [cost[y, x] for cost in shifted]
            inner = np.array(c[1:-1])
            centred = np.array([cost[y, x] for cost in costs[1:-1]])
            vertices = [min(max(0.5 * (c[k - 1] - c[k + 1]) / max(c[k - 1] - 2 * c[k] + c[k + 1], floor), -0.5), 0.5)
                        for k in range(1, len(c) - 1)]
            scale = temperature * (inner.mean() - inner.min()) + floor
            weights = np.exp((inner.min() - inner) / scale)
            move[y, x] = (weights * (offsets[1:-1] + np.array(vertices))).sum() / weights.sum()
            ratio = (weights * centred).sum() / weights.sum() / (texture[y, x] + 3.0 / 255.0)
            agreement[y, x] = 1.0 / (1.0 + np.exp(-(1.0 - ratio) / 0.1))
    return disparity + move, agreement


def textured_pair(h: int, w: int, shift: float, seed: int = 0):
    """Left/right RGB [3, H, W] float64 of a smooth random texture at disparity ``shift``: right(x) = left(x + shift)."""
    rng = np.random.default_rng(seed)
    xs = np.arange(w + 40, dtype=np.float64)
    waves = [(rng.uniform(0.1, 0.9), rng.uniform(0, 6.3), rng.uniform(0.2, 1.0)) for _ in range(12)]

    def texture(x, y):
        return 0.5 + sum(a * np.sin(f * x + p + 0.37 * f * y) for f, p, a in waves) / 12

    ys = np.arange(h, dtype=np.float64)[:, None]
    left = texture(xs[None, :w], ys)
    right = texture(xs[None, :w] + shift, ys)
    return np.stack([left] * 3), np.stack([right] * 3)


def test_shifted_minimum_is_the_least_over_the_neighbouring_windows_in_the_image():
    a = np.random.default_rng(4).random((9, 13))
    module = PhotometricRefinement(shift=5).double()
    got = module.shifted_minimum(torch.from_numpy(a)[None, None])[0, 0].numpy()
    np.testing.assert_array_equal(got, shifted_minimum_reference(a, 5))
    x = torch.rand(1, 1, 4, 4)
    assert PhotometricRefinement().shifted_minimum(x) is x  # shift 1: no op reaches the graph
    with pytest.raises(ValueError, match="shift"):
        PhotometricRefinement(shift=4)


def test_box_mean_is_the_clamped_window_average():
    a = np.random.default_rng(0).random((9, 13))
    got = BoxMean(5)(torch.from_numpy(a)[None, None])[0, 0].numpy()
    np.testing.assert_allclose(got, box_reference(a, 5), atol=1e-12)
    with pytest.raises(ValueError):
        BoxMean(4)


@pytest.mark.parametrize("temperature, shift", [(0.2, 1), (0.1, 3)])
def test_refinement_matches_the_float64_definition(temperature, shift):
    rng = np.random.default_rng(1)
    left, right = rng.random((3, 20, 28)), rng.random((3, 20, 28))
    disparity = rng.uniform(0, 6, (20, 28))
    module = PhotometricRefinement(radius=2, window=5, temperature=temperature, shift=shift).double()
    with torch.no_grad():
        got, agreement = module.refine_with_agreement(torch.from_numpy(left)[None], torch.from_numpy(right)[None],
                                                      torch.from_numpy(disparity)[None, None])
    want, want_agreement = refine_reference(left, right, disparity, 2, 5, temperature, 1e-3, shift=shift)
    np.testing.assert_allclose(got[0, 0].numpy(), want, atol=1e-9, rtol=0)
    np.testing.assert_allclose(agreement[0, 0].numpy(), want_agreement, atol=1e-9, rtol=0)
    assert np.abs(want - disparity).max() > 0.5  # the refinement moved something
    assert want_agreement.min() < 0.2 < 0.8 < want_agreement.max()  # two random views: mostly, not always, apart


def test_agreement_is_high_on_a_matching_pair_and_low_on_unrelated_views():
    left, right = textured_pair(48, 96, shift=7.3)
    # A right view that shows something else: independent noise in 4x4 blocks, nothing of it matches the left view
    # at any shift. (Pixel-wise noise would not do: the 3x3 presmoothing flattens it to a near-textureless view,
    # which neither agrees nor disagrees: median 0.47.)
    other = np.repeat(np.kron(np.random.default_rng(6).random((12, 24)), np.ones((4, 4)))[None], 3, axis=0)
    start = torch.full((1, 1, 48, 96), 7.3 + 0.4, dtype=torch.float64)
    module = PhotometricRefinement().double()
    with torch.no_grad():
        _, match = module.refine_with_agreement(torch.from_numpy(left)[None], torch.from_numpy(right)[None], start)
        _, mismatch = module.refine_with_agreement(torch.from_numpy(left)[None], torch.from_numpy(other)[None], start)
    inner = (slice(None), slice(None), slice(8, -8), slice(16, -16))
    assert float(match[inner].min()) > 0.95 and float(mismatch[inner].median()) < 0.1


def test_refinement_pulls_a_wrong_disparity_to_the_true_shift():
    """A pair whose right view is the left moved by 7.3 px: starting 1.6 px off, the answer comes back within 0.1 px."""
    left, right = textured_pair(48, 96, shift=7.3)
    start = np.full((48, 96), 7.3 + 1.6)
    module = PhotometricRefinement().double()
    with torch.no_grad():
        got = module(torch.from_numpy(left)[None], torch.from_numpy(right)[None], torch.from_numpy(start)[None, None])
    inner = got[0, 0, 8:-8, 16:-16].numpy()  # away from the border the warp clamps at
    assert abs(np.median(inner) - 7.3) < 0.1, np.median(inner)
    assert abs(np.median(start) - 7.3) > 1.5


def test_a_flat_image_keeps_the_network_disparity():
    """No texture, no evidence: the costs are all equal and the symmetric offsets average to zero."""
    flat = torch.full((1, 3, 24, 40), 0.4, dtype=torch.float64)
    disparity = torch.linspace(2, 9, 40, dtype=torch.float64).expand(1, 1, 24, 40)
    with torch.no_grad():
        got = PhotometricRefinement().double()(flat, flat, disparity)
    assert float((got - disparity).abs().max()) < 1e-9
