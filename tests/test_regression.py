"""Disparity regression heads against a float64 numpy reference: soft-argmin, the 1/4 blur, the upsample."""
import cv2
import numpy as np
import pytest
import torch
from torch import nn

from export.regression import DisparityHead, channel_softmax, mode_window_expectation


class _Fixed(nn.Module):
    """Stands in for the 3-D conv head: returns the given logits whatever the cost."""

    def __init__(self, logits: torch.Tensor) -> None:
        super().__init__()
        self.logits = logits

    def forward(self, cost: torch.Tensor) -> torch.Tensor:
        return self.logits


def _quarter_reference(logits: np.ndarray, max_disp: int, size: tuple[int, int]) -> np.ndarray:
    """Per pixel softmax expectation of 4 d, [1 2 1]/4 blur with edge replication by loops, half-pixel bilinear."""
    d, h, w = logits.shape
    e = np.exp(logits - logits.max(0))
    disp = (e * (np.arange(d) * (max_disp / d))[:, None, None]).sum(0) / e.sum(0)
    padded = np.pad(disp, 1, mode="edge")
    taps = np.array([1.0, 2.0, 1.0]) / 4
    blurred = np.zeros_like(disp)
    for y in range(h):
        for x in range(w):
            blurred[y, x] = sum(taps[i] * taps[j] * padded[y + i, x + j] for i in range(3) for j in range(3))
    return cv2.resize(blurred, (size[1], size[0]), interpolation=cv2.INTER_LINEAR)


def _head(logits: np.ndarray, max_disp: int) -> DisparityHead:
    head = DisparityHead(1, max_disp, mode="quarter").eval()
    head.head = _Fixed(torch.from_numpy(logits[None, None].astype(np.float32)))
    return head


def test_quarter_mode_matches_the_reference():
    rng = np.random.default_rng(0)
    logits = rng.normal(0, 2, (12, 6, 9))
    got = _head(logits, 48)(torch.zeros(1), (24, 36))[0, 0].detach().numpy()
    np.testing.assert_allclose(got, _quarter_reference(logits, 48, (24, 36)), atol=1e-4)


def test_quarter_mode_removes_the_quarter_grid_checkerboard():
    # Disparity 20 +- 2 px alternating on the 1/4 grid: what the stride-2 ConvTranspose3d leaves behind.
    d, h, w = 48, 16, 16
    yy, xx = np.mgrid[:h, :w]
    target = 20 + 2 * (-1.0) ** (yy + xx)
    logits = -0.5 * ((np.arange(d)[:, None, None] * 4 - target[None]) / 2.0) ** 2
    out = _head(logits, 4 * d)(torch.zeros(1), (4 * h, 4 * w))[0, 0].detach().numpy()
    inner = out[8:-8, 8:-8]
    assert abs(inner.mean() - 20) < 0.05
    assert np.abs(inner - inner.mean()).max() < 1e-3  # +-2 px in, nothing out: the blur's zero at Nyquist


def test_constant_disparity_survives_exactly():
    logits = np.zeros((8, 5, 7))  # uniform softmax: every pixel at the mean of 0, 4, ..., 28
    out = _head(logits, 32)(torch.zeros(1), (20, 28))[0, 0].detach().numpy()
    np.testing.assert_allclose(out, 14.0, atol=1e-5)


def test_full_mode_has_no_blur_and_no_state_dict_change():
    head = DisparityHead(4, 48, mode="full")
    assert "smooth" not in head.state_dict()
    assert set(DisparityHead(4, 48, mode="quarter").state_dict()) == set(head.state_dict())


def test_centred_carries_the_same_map_minus_its_mean():
    """centred() = (D - m, m) with m the mean of the 1/4 expectation (computed here by numpy), and D - m through
    the blur and the upsample is the reference D minus m exactly: the tail's weights sum to one."""
    rng = np.random.default_rng(3)
    logits = rng.normal(0, 2, (12, 6, 9))
    centred, offset = _head(logits, 48).centred(torch.zeros(1), (24, 36))
    e = np.exp(logits - logits.max(0))
    quarter = (e * (np.arange(12) * 4.0)[:, None, None]).sum(0) / e.sum(0)
    assert offset.shape == (1, 1, 1, 1) and abs(offset.item() - quarter.mean()) < 1e-4
    reference = _quarter_reference(logits, 48, (24, 36))
    np.testing.assert_allclose(centred[0, 0].detach().numpy(), reference - quarter.mean(), atol=1e-4)
    assert abs(float(centred.mean()) - 0.0) < 0.05 * float(np.abs(reference - quarter.mean()).mean())


def test_hfdo_adds_the_offset_after_the_residual():
    from export.hfdo import HFDO

    torch.manual_seed(0)
    hfdo = HFDO(8, 4).eval().double()
    context = torch.randn(1, 8, 4, 6, dtype=torch.float64)
    d = 30 + 5 * torch.randn(1, 1, 16, 24, dtype=torch.float64)
    m = d.mean((2, 3), keepdim=True)
    with torch.no_grad():
        eq10 = torch.relu(d + hfdo.act(hfdo.proj(torch.nn.functional.interpolate(
            hfdo.filter(hfdo.inproj(context)), size=(16, 24), mode="bilinear", align_corners=False))))
        assert torch.allclose(hfdo(d - m, context, m), eq10, atol=1e-12)
        assert torch.allclose(hfdo(d, context), eq10, atol=1e-12)


def _window_reference(prob: np.ndarray, values: np.ndarray, radius: int, sharpness: float) -> float:
    """mode_window_expectation for one pixel, by loops in float64."""
    planes = len(prob)
    mass = np.array([sum(prob[i] for i in range(j - radius, j + radius + 1) if 0 <= i < planes) for j in range(planes)])
    choice = np.exp(sharpness * (mass - mass.max()))
    choice /= choice.sum()
    cover = np.array([sum(choice[j] for j in range(i - radius, i + radius + 1) if 0 <= j < planes)
                      for i in range(planes)])
    return float((prob * cover * values).sum() / (prob * cover).sum())


def test_channel_softmax_matches_a_per_pixel_loop_and_never_overflows():
    rng = np.random.default_rng(4)
    logits = rng.normal(0, 3, (2, 7, 3, 5))
    logits[0, 3, 1, 2] = 1000.0  # exp(1000) overflows float64: a softmax written as exp / sum without the max would
    logits[1, :, 0, 0] = -1000.0  # give inf / inf or 0 / 0 here
    got = channel_softmax(torch.from_numpy(logits).float()).double().numpy()
    want = np.empty_like(logits)
    for n, y, x in np.ndindex(2, 3, 5):
        z = logits[n, :, y, x] - logits[n, :, y, x].max()
        want[n, :, y, x] = np.exp(z) / np.exp(z).sum()
    np.testing.assert_allclose(got, want, atol=1e-6)
    assert got[0, 3, 1, 2] == 1.0 and np.allclose(got[1, :, 0, 0], 1 / 7)
    half = channel_softmax(torch.from_numpy(logits).bfloat16())  # autocast's input: computed and returned in float32
    assert half.dtype == torch.float32
    np.testing.assert_allclose(half.sum(1).numpy(), 1.0, atol=1e-6)


def test_mode_window_matches_the_loop_reference():
    rng = np.random.default_rng(5)
    logits = rng.normal(0, 2, (1, 12, 3, 4))
    prob = torch.softmax(torch.from_numpy(logits), 1)
    values = torch.arange(12, dtype=torch.float64).view(1, -1, 1, 1) * 4
    got = mode_window_expectation(prob, values, 2, 20.0)[0, 0].numpy()
    p = prob[0].numpy()
    want = np.array([[_window_reference(p[:, y, x], values.flatten().numpy(), 2, 20.0) for x in range(4)]
                     for y in range(3)])
    np.testing.assert_allclose(got, want, atol=1e-9)


def test_mode_window_takes_the_stronger_peak_and_drops_the_tail():
    values = torch.arange(48, dtype=torch.float64).view(1, -1, 1, 1) * 4
    two = torch.zeros(1, 48, 1, 1, dtype=torch.float64)
    two[0, 5], two[0, 30] = 0.7, 0.3  # a fuzzy boundary: 20 px and 120 px
    assert abs(float(mode_window_expectation(two, values, 2, 20.0)) - 20.0) < 0.1
    assert abs(float((two * values).sum()) - 50.0) < 1e-9  # the plain expectation: on neither surface
    two[0, 5], two[0, 30] = 0.5, 0.5  # a tie: the midpoint, and no jump on either side of it
    assert abs(float(mode_window_expectation(two, values, 2, 20.0)) - 70.0) < 1e-6
    tail = torch.full((1, 48, 1, 1), 0.2 / 47, dtype=torch.float64)
    tail[0, 2] = 0.8  # 8 px with a uniform tail: the plain expectation is pulled up by 17 px
    assert abs(float(mode_window_expectation(tail, values, 2, 20.0)) - 8.0) < 0.1
    assert float((tail * values).sum()) > 25.0


def test_window_needs_quarter_mode():
    with pytest.raises(ValueError, match="quarter"):
        DisparityHead(4, 48, mode="full", window=2)
