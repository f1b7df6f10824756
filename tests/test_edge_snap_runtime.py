"""The runtime's edge snap (rresm_infer/edge_snap.py) against the graph's PyTorch module (export/edge_snap.py)."""
import numpy as np
import pytest
import torch

from export.edge_snap import EdgeSnap
from rresm_infer.edge_snap import SnapSettings, edge_pixels, snap


def step_scene(h: int = 60, w: int = 90, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """A slanted background (disparity 10 + x / 30) and a square in front (disparity 30) whose colour differs,
    with a ramp of 6 px across the square's edge in the disparity, as an upsampled network answer has."""
    rng = np.random.default_rng(seed)
    y, x = np.mgrid[0:h, 0:w].astype(np.float32)
    inside = (abs(x - 45) < 18) & (abs(y - 30) < 15)
    image = np.where(inside[..., None], [40, 160, 200], [180, 90, 60]).astype(np.float32)
    image = np.clip(image + rng.normal(0, 4, image.shape), 0, 255).astype(np.uint8)
    truth = np.where(inside, 30.0, 10.0 + x / 30.0).astype(np.float32)
    ramp = np.ones((1, 7), np.float32) / 7
    import cv2

    blurred = cv2.filter2D(truth, -1, ramp, borderType=cv2.BORDER_REPLICATE)
    return image, blurred


def torch_snap(disparity: np.ndarray, image: np.ndarray) -> np.ndarray:
    rgb = torch.from_numpy(image[..., ::-1].astype(np.float64) / 255.0).permute(2, 0, 1)[None]
    with torch.no_grad():
        return EdgeSnap(12, 6, 0.1).double()(torch.from_numpy(disparity.astype(np.float64))[None, None], rgb)[0, 0]


def test_edge_pixels_follow_bends_not_slopes():
    y, x = np.mgrid[0:40, 0:80].astype(np.float32)
    plane = edge_pixels(3.0 + 0.4 * x + 0.2 * y)
    # A steep plane does not bend; within 12 px of the border the replicated border does, for the module too.
    assert not plane[12:-12, 12:-12].any() and plane[:, :6].all()
    step = np.where(x < 40, 5.0, 15.0).astype(np.float32)
    edges = edge_pixels(step)
    assert edges[:, 28:52].all() and not edges[:, :27].any() and not edges[:, 53:].any()  # within 12 px of it


def test_snap_equals_the_graph_module_at_the_edge_pixels_and_keeps_the_rest():
    image, disparity = step_scene()
    got = snap(disparity, image)
    want = torch_snap(disparity, image).numpy()
    edges = edge_pixels(disparity)
    assert 0.1 < edges.mean() < 0.9
    np.testing.assert_allclose(got[edges], want[edges], atol=1e-4, rtol=0)
    np.testing.assert_array_equal(got[~edges], disparity[~edges])
    # Off the edges the module moves a pixel by at most the bend the mask allows.
    assert np.abs(want[~edges] - disparity[~edges]).max() <= SnapSettings().min_spread + 1e-4


def test_snap_sharpens_the_ramp_towards_the_true_edge():
    image, disparity = step_scene()
    y, x = np.mgrid[0:60, 0:90]
    inside = (abs(x - 45) < 18) & (abs(y - 30) < 15)
    truth = np.where(inside, 30.0, 10.0 + x / 30.0)
    before, after = np.abs(disparity - truth).mean(), np.abs(snap(disparity, image) - truth).mean()
    assert after < 0.5 * before, (before, after)


def test_threads_and_chunks_do_not_change_the_answer(monkeypatch):
    import rresm_infer.edge_snap as module

    image, disparity = step_scene(seed=3)
    one = snap(disparity, image, threads=1)
    monkeypatch.setattr(module, "_CHUNK", 97)
    np.testing.assert_array_equal(snap(disparity, image, threads=2), one)


def test_snap_refuses_bad_shapes_and_settings():
    image, disparity = step_scene()
    with pytest.raises(ValueError, match="H x W"):
        snap(disparity[:, :-1], image)
    with pytest.raises(ValueError, match="multiple"):
        SnapSettings(radius=10, step=6)
