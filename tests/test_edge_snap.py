"""The edge snap (export/edge_snap.py) against a per-pixel float64 loop, and what it is for: a ramped depth edge
moved back to the colour edge."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from export.edge_snap import EdgeSnap


def naive_snap(disparity: np.ndarray, rgb: np.ndarray, radius: int, step: int, sigma: float,
               bandwidths: tuple[float, ...]) -> np.ndarray:
    """Per pixel in float64: the neighbours on the grid (replicated borders), their colour weights, the weighted
    mean, then one mean-shift step per bandwidth."""
    h, w = disparity.shape
    out = np.empty((h, w))
    offsets = range(-radius, radius + 1, step)
    for y in range(h):
        for x in range(w):
            near = [(min(max(y + dy, 0), h - 1), min(max(x + dx, 0), w - 1)) for dy in offsets for dx in offsets]
            v = np.array([disparity[p] for p in near])
            c = np.array([np.exp(-np.sum((rgb[p] - rgb[y, x]) ** 2) / (2 * sigma ** 2)) for p in near])
            m = np.sum(c * v) / np.sum(c)
            for b in bandwidths:
                k = c * np.exp(-(v - m) ** 2 / (2 * b ** 2)) + 1e-12
                m = np.sum(k * v) / np.sum(k)
            out[y, x] = m
    return out


def run(snap: EdgeSnap, disparity: np.ndarray, rgb: np.ndarray) -> np.ndarray:
    return snap(torch.tensor(disparity, dtype=torch.float32)[None, None],
                torch.tensor(np.ascontiguousarray(rgb.transpose(2, 0, 1)), dtype=torch.float32)[None])[0, 0].numpy()


@pytest.mark.parametrize("radius, step", [(2, 1), (6, 3)])
def test_matches_a_float64_loop(radius, step):
    rng = np.random.default_rng(3)
    disparity = rng.uniform(0, 40, (13, 17))
    rgb = rng.uniform(0, 1, (13, 17, 3))
    rgb[:, 9:] *= 0.2  # some neighbours alike, some far apart in colour
    snap = EdgeSnap(radius, step, sigma=0.3, bandwidths=(8.0, 4.0, 2.0))
    np.testing.assert_allclose(run(snap, disparity, rgb),
                               naive_snap(disparity, rgb, radius, step, 0.3, (8.0, 4.0, 2.0)), atol=2e-4)


def test_a_ramped_depth_edge_snaps_to_the_colour_edge():
    # Foreground (40 px, bright) from column 24 on, background (10 px, dark) before; the input ramps over 8 columns
    # the way the network's 1/4-resolution answer does. The shipped grid: 5 x 5 neighbours 6 px apart.
    h, w = 24, 48
    cols = np.arange(w)
    truth = np.where(cols >= 24, 40.0, 10.0)
    ramp = np.interp(cols, [20, 28], [10.0, 40.0])
    rgb = np.where((cols >= 24)[:, None], [0.8, 0.7, 0.6], [0.2, 0.1, 0.1])
    rgb = np.broadcast_to(rgb, (h, w, 3)) + np.random.default_rng(0).normal(0, 0.01, (h, w, 3))
    out = run(EdgeSnap(radius=12, step=6, sigma=0.1), np.broadcast_to(ramp, (h, w)).copy(), rgb)
    before, after = np.abs(ramp - truth), np.abs(out - truth).max(axis=0)  # per column; after: its worst row
    assert before.sum() == pytest.approx(60.0) and before.max() == 15.0
    assert after.sum() < 0.1 * before.sum() and after.max() < 1.0  # every ramp column snapped to its own side


def test_constant_disparity_stays_and_the_grid_must_fit():
    snap = EdgeSnap(radius=4, step=2)
    out = run(snap, np.full((9, 11), 7.25), np.random.default_rng(1).uniform(0, 1, (9, 11, 3)))
    np.testing.assert_allclose(out, 7.25, rtol=1e-6)
    with pytest.raises(ValueError, match="multiple of step"):
        EdgeSnap(radius=5, step=2)
    with pytest.raises(ValueError, match="bandwidths"):
        EdgeSnap(bandwidths=())
