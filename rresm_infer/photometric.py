"""The graph's photometric refinement (``export/photometric.py``) in OpenCV and numpy, for any resolution.

The graph ends by block-matching around the network's disparity at the network's own resolution. The coarse-to-fine
path (``cascade.py``) runs the network smaller and then needs that same refinement at each finer level; as graph
operators it costs ~4x the time at 1280 x 1024 that it costs at 640 x 512 (gathers), while OpenCV's box filter and
erosion are SIMD running sums. The arithmetic is the graph's, step for step (``tests/test_photometric_runtime.py``
holds it to the PyTorch module in float64): zero-mean grey views, the right view read at ``d + o`` for the integer
offsets ``o``, windowed mean absolute differences, the least cost over shifted windows, a parabola per offset and a
softmax over offsets whose temperature follows each pixel's cost spread.
"""
from __future__ import annotations

import threading
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import NamedTuple, TypeVar

import cv2
import numpy as np

T = TypeVar("T")
# ITU-R BT.601 luma weights, as the graph's (export/photometric.GREY_WEIGHTS), in OpenCV's B, G, R order.
_GREY_BGR = np.array([[0.114, 0.587, 0.299]], dtype=np.float32)
# Rows per strip that the work is split into for threads: large enough that a strip's halo (window + shift) is a
# small share of it, small enough that both cores get several strips at 640 x 512.
_STRIP_ROWS = 128


@dataclass(frozen=True)
class RefinementSettings:
    """The refinement's constants; the defaults are the shipped graph's (``rresm_small``'s ``refine_*``).

    Args:
        radius: offsets -radius..radius px around the given disparity.
        window: side of the square window of absolute differences (odd).
        temperature: softmax temperature as a fraction of each pixel's cost spread.
        floor: added to the scaled spread, and the least curvature a parabola may have.
        shift: side of the square of window centres whose least cost each offset takes (odd; 1: centred only).
        presmooth: side of the box the grey views are smoothed by first (odd; 1: not at all).
        texture_floor: grey level added to the window's texture before the residual is divided by it.
        agreement_centre, agreement_width: the agreement is sigmoid((centre - ratio) / width).
    """

    radius: int = 4
    window: int = 15
    temperature: float = 0.1
    floor: float = 1e-3
    shift: int = 5
    presmooth: int = 3
    texture_floor: float = 3.0 / 255.0
    agreement_centre: float = 1.0
    agreement_width: float = 0.1

    def __post_init__(self) -> None:
        if self.radius < 1:
            raise ValueError(f"radius must be >= 1, got {self.radius}")
        for name in ("window", "shift", "presmooth"):
            value = getattr(self, name)
            if value < 1 or value % 2 == 0:
                raise ValueError(f"{name} must be odd and >= 1, got {value}")

    @property
    def halo(self) -> int:
        """Rows a strip needs beyond its own for its costs to be the whole image's (window, then shifted minimum)."""
        return self.window // 2 + self.shift // 2


class Refined(NamedTuple):
    disparity: np.ndarray  # H x W float32, px
    agreement: np.ndarray  # H x W float32 in [0, 1]


def zero_mean_grey(image: np.ndarray, settings: RefinementSettings, color_order: str = "BGR") -> np.ndarray:
    """uint8 H x W x 3 -> float32 H x W: grey in [0, 1], pre-smoothed, minus its windowed mean."""
    weights = _GREY_BGR if color_order == "BGR" else np.ascontiguousarray(_GREY_BGR[:, ::-1])
    grey = cv2.transform(image.astype(np.float32), weights * np.float32(1.0 / 255.0)).reshape(image.shape[:2])
    grey = _box(grey, settings.presmooth)
    return grey - _box(grey, settings.window)


def refine(left: np.ndarray, right: np.ndarray, disparity: np.ndarray,
           settings: RefinementSettings = RefinementSettings(), color_order: str = "BGR",
           threads: int | None = None) -> Refined:
    """Refined disparity and photometric agreement of a rectified uint8 pair (H x W x 3 each, ``color_order``) around
    ``disparity`` (H x W px, left view), as the graph's ``PhotometricRefinement.refine_with_agreement``.

    The image is cut into strips of rows, each computed with the rows its windows reach (``settings.halo``) and run
    on ``threads`` threads (None: OpenCV's thread count): numpy's arithmetic is single-threaded.
    """
    if left.shape != right.shape or left.shape[:2] != disparity.shape or left.ndim != 3 or left.shape[2] != 3:
        raise ValueError(f"refine needs two H x W x 3 views and an H x W disparity, got {left.shape}, {right.shape}, "
                         f"{disparity.shape}")
    gl, gr = zero_mean_grey(left, settings, color_order), zero_mean_grey(right, settings, color_order)
    d = np.ascontiguousarray(disparity, dtype=np.float32)
    h = d.shape[0]
    strips = [(a, min(a + _STRIP_ROWS, h)) for a in range(0, h, _STRIP_ROWS)]
    out_d, out_a = np.empty_like(d), np.empty_like(d)

    def run(strip: tuple[int, int]) -> None:
        a, b = strip
        lo, hi = max(0, a - settings.halo), min(h, b + settings.halo)
        rd, ra = _refine_rows(gl[lo:hi], gr[lo:hi], d[lo:hi], settings)
        out_d[a:b], out_a[a:b] = rd[a - lo:b - lo], ra[a - lo:b - lo]

    run_parallel(run, strips, threads)
    return Refined(out_d, out_a)


def run_parallel(work: Callable[[T], None], items: Sequence[T], threads: int | None = None) -> None:
    """``work`` on every item, on ``threads`` threads (None: OpenCV's thread count). numpy and OpenCV release the
    GIL in their loops, so pieces of one image run on both cores; each item writes its own part of the output.
    The default's threads live as long as the process: a pool per call would start threads for every level of
    every frame."""
    workers = max(1, cv2.getNumThreads() if threads is None else int(threads))
    if workers == 1 or len(items) == 1:
        for item in items:
            work(item)
        return
    if threads is None:
        list(_shared_pool(workers).map(work, items))
        return
    with ThreadPoolExecutor(workers) as pool:
        list(pool.map(work, items))


_pools: dict[int, ThreadPoolExecutor] = {}
_pools_lock = threading.Lock()


def _shared_pool(workers: int) -> ThreadPoolExecutor:
    """One pool per thread count for every caller (several estimators, several threads): its work items never wait
    on the pool, so callers sharing it cannot deadlock."""
    with _pools_lock:
        if workers not in _pools:
            _pools[workers] = ThreadPoolExecutor(workers, thread_name_prefix="rresm-refine")
        return _pools[workers]


def _box(x: np.ndarray, size: int, out: np.ndarray | None = None) -> np.ndarray:
    """size x size mean with replicated borders (the graph's BoxMean), into ``out`` where given."""
    if size == 1:
        if out is None:
            return x
        out[...] = x
        return out
    return cv2.blur(x, (size, size), dst=out, borderType=cv2.BORDER_REPLICATE)


def _refine_rows(gl: np.ndarray, gr: np.ndarray, d: np.ndarray,
                 s: RefinementSettings) -> tuple[np.ndarray, np.ndarray]:
    """The refinement of whole rows of zero-mean grey views (h x w float32 each): (disparity, agreement)."""
    h, w = d.shape
    r = s.radius
    # Every tap reads floor(x) - k for k in -r-2..r+1. Once floor(x) lies r + 3 columns beyond either end of the row
    # all of them read that end's column, so it is clipped there, and the right view gets 2r + 5 replicated columns
    # either side: every tap then lands inside it and reads what clamping to the row (the graph's border mode) reads.
    pad = 2 * r + 5
    padded = cv2.copyMakeBorder(gr, 0, 0, pad, pad, cv2.BORDER_REPLICATE)
    wp = w + 2 * pad
    columns = np.arange(w, dtype=np.float32)[None, :] - d  # where each left pixel's match lies in the right view
    x0 = np.floor(columns)
    t = columns - x0
    np.clip(x0, -(r + 3), w + r + 2, out=x0)
    base = (x0.astype(np.int32) + pad) + (np.arange(h, dtype=np.int32) * wp)[:, None]  # floor(x) in ``padded``
    flat = padded.ravel()
    # taps[k] is the right view at column floor(x) - k; reading at x - j interpolates between taps j and j - 1.
    taps = {k: flat.take(base - k) for k in range(-r - 2, r + 2)}
    centred = np.empty((2 * r + 3, h, w), dtype=np.float32)  # offsets -r-1..r+1: one beyond either end
    # In place, into buffers made once: each temporary of K x h x w floats is a pass over memory the arithmetic
    # does not need (the same operations in the same order as the graph's).
    warped = np.empty((h, w), dtype=np.float32)
    for i, j in enumerate(range(-r - 1, r + 2)):
        np.subtract(taps[j - 1], taps[j], out=warped)
        warped *= t
        warped += taps[j]
        np.subtract(gl, warped, out=warped)
        np.abs(warped, out=warped)
        _box(warped, s.window, out=centred[i])
    texture = _box(np.abs(gl), s.window)
    if s.shift > 1:
        # Erosion is the least over the window centres; its default border never wins, as MaxPool's padding.
        kernel = np.ones((s.shift, s.shift), np.uint8)
        cost = np.empty_like(centred)
        for c, out in zip(centred, cost):
            cv2.erode(c, kernel, dst=out)
    else:
        cost = centred
    c0, c1, c2 = cost[:-2], cost[1:-1], cost[2:]  # K x h x w each: every offset's cost and its neighbours'
    curvature = c1 * -2.0
    curvature += c0
    curvature += c2
    np.maximum(curvature, s.floor, out=curvature)
    vertex = c0 - c2
    vertex *= 0.5
    vertex /= curvature
    np.clip(vertex, -0.5, 0.5, out=vertex)
    lowest = c1.min(axis=0)
    scale = s.temperature * (c1.mean(axis=0) - lowest) + s.floor
    weights = np.subtract(lowest, c1, out=curvature)  # curvature is spent
    weights /= scale
    np.exp(weights, out=weights)  # exponents <= 0: nothing overflows
    total = weights.sum(axis=0)
    vertex += np.arange(-r, r + 1, dtype=np.float32)[:, None, None]  # each offset plus its parabola's vertex
    vertex *= weights
    moved = vertex.sum(axis=0)
    moved /= total
    weights *= centred[1:-1]
    residual = weights.sum(axis=0)
    residual /= total
    ratio = residual / (texture + s.texture_floor)
    # The exponent is capped where exp would overflow float32; the agreement there is 0 to float precision.
    agreement = 1.0 / (1.0 + np.exp(np.minimum((ratio - s.agreement_centre) / s.agreement_width, 80.0)))
    return (d + moved).astype(np.float32), agreement.astype(np.float32)
