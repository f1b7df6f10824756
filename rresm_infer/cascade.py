"""Coarse to fine: the network on a smaller copy of the pair, its disparity refined level by level up to the input.

On a CPU the network's time grows with its pixels, and at 1280 x 1024 no kernel brings it near a frame rate. The
cost volume's answer is coarse anyway (1/4 of the network's resolution); what full resolution adds is sub-pixel
detail, which a local block match recovers from the images themselves. So the network runs at a pixel budget (a
*preset*), and the graph's own photometric refinement (``photometric.py``) runs again at each level of a pyramid
up to the input size, each level at most twice the last, so that the error carried up stays inside the
refinement's +-radius. RAFT-Stereo and HITNet reach full resolution the same way: a coarse answer, refined with
local evidence, never the whole network run large.
"""
from __future__ import annotations

import math
import time
from typing import NamedTuple

import cv2
import numpy as np

from .edge_snap import snap
from .padding import resize_disparity, resize_image
from .photometric import RefinementSettings, refine


class Preset(NamedTuple):
    """How many pixels the network runs at, and up to how many the refinement climbs.

    Args:
        network_pixels: the network's input is shrunk (aspect kept) to at most this; None: the input's own size.
        refine_pixels: the largest pyramid level refined; the disparity is only resized from there up to the
            input. None: every level up to the input.
        snap_pixels: the last level is edge-snapped (``edge_snap.py``) where it has at most this many pixels.
    """

    network_pixels: int | None
    refine_pixels: int | None = None
    snap_pixels: int = 0


# The snap's time grows with the edge pixels, which real tissue at 1280 x 1024 has many of (sub-pixel bumps):
# 52 ms on a 640 x 512 endoscopic-look pair, 364 ms on SCARED at 1280 x 1024 (two cores); it runs up to this size.
SNAP_MAX_PIXELS = 640 * 512
# Chosen on the shared real frames and the endoscopic held-out set (docs/speed.md): "balanced" is the fastest
# network size that still beats StereoSGBM on Teddy, Cones and KITTI at full and half size; "fast" fits in
# StereoSGBM's own time at 1280 x 1024 on two cores, so it refines only up to 480 x 384.
PRESETS: dict[str, Preset] = {
    "fast": Preset(160 * 128, 480 * 384),
    "balanced": Preset(640 * 384, snap_pixels=SNAP_MAX_PIXELS),
    "full": Preset(None),
}
DEFAULT_PRESET = "balanced"
# What a latency budget chooses among, fastest first: the presets and the network sizes between them. The second
# rung fills the gap between fast and 320 x 256 at 1280 x 1024 (about 1.5x and 2.2x fast's time there; at 1280 x 1024
# on the endoscopic look it has 0.63x fast's EPE: docs/speed.md).
LATENCY_LADDER: tuple[Preset, ...] = (PRESETS["fast"], Preset(256 * 205, 480 * 384),
                                      Preset(320 * 256, snap_pixels=SNAP_MAX_PIXELS),
                                      Preset(448 * 360, snap_pixels=SNAP_MAX_PIXELS), PRESETS["balanced"],
                                      Preset(640 * 512, snap_pixels=SNAP_MAX_PIXELS), PRESETS["full"])
# The cascade's levels use an 11 x 11 window, where the graph's (at the network's resolution) is 15 x 15: on the
# shared real frames and the endoscopic set the smaller window was better or equal at every frame (docs/speed.md).
CASCADE_REFINEMENT = RefinementSettings(window=11)
# Each pyramid level is at most this much larger than the one below: an error of e px there is 2e px here, which
# the refinement's +-4 px still brackets for the errors a network pass leaves (about 1-2 px).
MAX_LEVEL_RATIO = 2.0


class Cascaded(NamedTuple):
    disparity: np.ndarray  # input-size H x W float32, px
    agreement: np.ndarray  # input-size H x W float32 in [0, 1]: the last level's photometric agreement
    levels: tuple[tuple[int, int], ...]  # (width, height) of every refined level, coarsest first


def check_preset(preset: str) -> str:
    if preset not in PRESETS:
        raise ValueError(f"preset must be one of {', '.join(PRESETS)}; got {preset!r}")
    return preset


def budget_size(size: tuple[int, int], budget_px: int | None) -> tuple[int, int]:
    """``size`` (width, height) shrunk, aspect kept, to at most ``budget_px`` pixels (None: unchanged)."""
    w, h = size
    if budget_px is None or w * h <= budget_px:
        return size
    f = math.sqrt(budget_px / (w * h))
    return max(1, int(round(w * f))), max(1, int(round(h * f)))


def pyramid(network: tuple[int, int], target: tuple[int, int],
            refine_pixels: int | None = None) -> tuple[tuple[int, int], ...]:
    """(width, height) of the levels refined above ``network`` on the way to ``target``: evenly spaced in scale,
    each at most MAX_LEVEL_RATIO times the one below, the last ``target`` itself or, where ``target`` has more than
    ``refine_pixels``, ``target`` shrunk to that; empty where the network ran at least that large."""
    top = budget_size(target, refine_pixels)
    ratio = top[0] / network[0]
    if ratio <= 1.0:
        return ()
    count = max(1, math.ceil(math.log(ratio) / math.log(MAX_LEVEL_RATIO) - 1e-9))
    step = ratio ** (1.0 / count)
    levels = [(max(1, round(network[0] * step ** k)), max(1, round(network[1] * step ** k))) for k in range(1, count)]
    return (*levels, top)


def refine_up(left: np.ndarray, right: np.ndarray, disparity: np.ndarray, levels: tuple[tuple[int, int], ...],
              timings: dict[str, float], settings: RefinementSettings = CASCADE_REFINEMENT,
              color_order: str = "BGR", snap_pixels: int = 0) -> Cascaded:
    """The network's ``disparity`` (its own pixels) brought up ``levels`` (:func:`pyramid`) over the input-size
    rectified pair ``left``, ``right``: at each, resized (values times the width ratio) and refined against the
    pair resized to it; the last level edge-snapped where it has at most ``snap_pixels``; then, where the last level
    is smaller than the input, resized to it. ``timings`` gains ``refine_<w>x<h>`` (ms) per level, ``snap`` and
    ``upsample`` where they run."""
    if not levels:
        raise ValueError("refine_up needs at least one level")
    for size in levels:
        start = time.perf_counter()
        d = resize_disparity(disparity, size)
        level_left = resize_image(left, size)
        disparity, agreement = refine(level_left, resize_image(right, size), d, settings, color_order)
        timings[f"refine_{size[0]}x{size[1]}"] = (time.perf_counter() - start) * 1e3
    top = levels[-1]
    if top[0] * top[1] <= snap_pixels:
        start = time.perf_counter()
        disparity = snap(disparity, level_left)
        timings["snap"] = (time.perf_counter() - start) * 1e3
    size = (left.shape[1], left.shape[0])
    if top != size:
        start = time.perf_counter()
        disparity = resize_disparity(disparity, size)
        agreement = cv2.resize(agreement, size, interpolation=cv2.INTER_LINEAR)
        timings["upsample"] = (time.perf_counter() - start) * 1e3
    return Cascaded(disparity, agreement, tuple(levels))
