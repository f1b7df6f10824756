"""A moving stereo endoscope over one synthetic scene: consecutive frames with exact ground truth, for video.

The scene is built once (``synthetic.py``); frame t sees it from a rig whose left camera sits ``c_t`` mm along the
baseline from where the scene was built (the right camera a baseline further), so the surfaces move with true
parallax: near tissue and instruments more than far, occlusions opening and closing. The ray of a camera displaced
along the baseline meets a tissue surface in closed form, as the right camera's does (``synthetic._tissue_view``),
so the disparity stays exact. On top, the image window pans by whole pixels across a larger render: a camera
whose principal point moves, the image-plane counterpart of a small rotation, exact because no pixel is resampled.
A translation along the optical axis (zoom in) has no closed form here and is left out.
"""
from __future__ import annotations

import math
from collections.abc import Iterator

import numpy as np

from . import synthetic
from .synthetic import SyntheticPair


def render_sequence(seed: int, frames: int, height: int, width: int, focal_px: float = 1035.0,
                    baseline_mm: float = 4.1, *, step_mm: float = 0.05, pan_px: tuple[float, float] = (-2.0, 1.0),
                    look: synthetic.Look = synthetic.ENDOSCOPIC, max_instruments: int = 2,
                    clean: bool = False) -> Iterator[SyntheticPair]:
    """``frames`` consecutive ``height`` x ``width`` stereo pairs of scene ``seed``, with exact ground truth.

    The rig moves ``step_mm`` to the left per frame (in all less than the baseline: beyond it a camera would sit
    where the scene gives no closed form), and the window pans ``pan_px`` (x, y) px per frame, rounded to whole
    pixels. One exposure, vignetting and blur for the whole sequence; the sensor noise is new each frame.
    Raises ValueError where the scene (``seed``) folds over itself as seen from one of the positions.
    """
    if frames < 1:
        raise ValueError(f"frames must be >= 1, got {frames}")
    travel_mm = step_mm * (frames - 1)
    if step_mm < 0.0 or travel_mm >= baseline_mm:
        raise ValueError(f"step_mm must be >= 0 and step_mm * (frames - 1) below the baseline {baseline_mm} mm, got "
                         f"{step_mm} over {frames} frames")
    offsets = [(int(round(abs(pan_px[0]) * t)), int(round(abs(pan_px[1]) * t))) for t in range(frames)]
    canvas_w, canvas_h = width + offsets[-1][0], height + offsets[-1][1]
    rng = np.random.default_rng(seed)
    canvas = synthetic._Camera(canvas_h, canvas_w, float(focal_px), float(baseline_mm))
    # A camera c mm left of the scene's sees grid columns up to f c / (nearest depth) left of the image.
    margin = int(math.ceil(focal_px * travel_mm / synthetic.DEPTH_RANGE_MM[0])) + 2
    scene = synthetic._make_scene(rng, canvas, synthetic.DEPTH_RANGE_MM, max_instruments, look, margin_px=margin)
    window = synthetic._Camera(height, width, float(focal_px), float(baseline_mm))
    response = None
    for t, (ox, oy) in enumerate(offsets):
        # Panning right or down: the window moves with the sign of pan_px across the canvas.
        x0 = ox if pan_px[0] >= 0 else offsets[-1][0] - ox
        y0 = oy if pan_px[1] >= 0 else offsets[-1][1] - oy
        views = synthetic._render_views(scene, -step_mm * t)
        crop = (slice(y0, y0 + height), slice(x0, x0 + width))
        if response is None:
            response = synthetic._camera_response(rng, window, views.colour_left[crop], look, clean)
        finish, gain, veil = response
        left = synthetic._finish(rng, views.colour_left[crop], views.spec_left[crop], gain, finish, clean, veil)
        right = synthetic._finish(rng, views.colour_right[crop], views.spec_right[crop], gain, finish, clean, veil)
        disparity = (canvas.fb / views.depth_left[crop]).astype(np.float32)
        # A left pixel whose match lies beyond the window is unseen in this frame, though the canvas holds it.
        xr = np.arange(width, dtype=np.float32)[None, :] - disparity
        occluded = views.occluded[crop] | (xr < 0.0) | (xr > width - 1)
        yield SyntheticPair(left, right, disparity, (canvas.fb / views.depth_right[crop]).astype(np.float32),
                            occluded, views.depth_left[crop].astype(np.float32), canvas.focal, canvas.baseline)
