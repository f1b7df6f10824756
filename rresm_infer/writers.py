"""Writing one pair's results, named after the left image's stem.

A pair's files are all or nothing: every file is encoded in memory, then written to hidden temporaries, and only
then renamed into place together (``formats.write_all_or_nothing``). A failed re-run (disk full, a directory in the
way of one output) or a SIGINT/SIGTERM leaves the previous outputs of that pair as they were and no temporaries.

The uint16 PNGs (value x 256, 0 = unknown) hold 0..255.99 mm and 0..255.99 px; anything beyond is stored as
unknown, so use the float TIFF where depths can be larger. ``<stem>_confidence.png`` is uint8, round(255 x
confidence), written where the model has a confidence output.
"""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from .depth import depth_statistics
from .errors import ImageError
from .estimator import StereoResult
from .formats import check_output_folder, encode_uint16_png, write_all_or_nothing
from .images import convert_color_order

_BAR_WIDTH = 90  # colour bar + tick labels to the right of the depth image
_TICKS = 5


def encode_image(suffix: str, image: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(suffix, image)
    if not ok:
        raise ImageError(f"could not encode a {suffix} image of shape {image.shape} and type {image.dtype}")
    return buf.tobytes()


def depth_range(depth: np.ndarray) -> tuple[float, float]:
    """The colour map's range: 2nd..98th percentile of the valid depths, so a few outliers do not flatten it."""
    finite = depth[np.isfinite(depth)]
    if finite.size == 0:
        return 0.0, 1.0
    lo, hi = (float(v) for v in np.percentile(finite, [2, 98]))
    return (lo, hi) if hi > lo else (lo, lo + 1.0)


def colorize_depth(depth: np.ndarray, colormap: int = cv2.COLORMAP_TURBO) -> np.ndarray:
    """BGR uint8 picture of the depth (near = red, far = blue), invalid black, with a colour bar labelled in mm."""
    h, w = depth.shape
    lo, hi = depth_range(depth)
    finite = np.isfinite(depth)
    # Near is drawn warm: invert so the smallest depth maps to the top of TURBO (red).
    level = np.where(finite, 255.0 * (hi - np.clip(depth, lo, hi)) / (hi - lo), 0).astype(np.uint8)
    picture = cv2.applyColorMap(level, colormap)
    picture[~finite] = 0

    canvas = np.full((h, w + _BAR_WIDTH, 3), 255, dtype=np.uint8)
    canvas[:, :w] = picture
    top, bottom = min(20, h // 8), max(h - min(20, h // 8), 1)
    ramp = np.linspace(255, 0, max(bottom - top, 1)).astype(np.uint8)[:, None]
    bar = cv2.applyColorMap(np.repeat(ramp, 16, axis=1), colormap)
    canvas[top:bottom, w + 6 : w + 22] = bar[: bottom - top]
    font_scale = max(0.3, min(0.5, h / 600))
    for i in range(_TICKS):
        frac = i / (_TICKS - 1)
        y = int(round(top + frac * (bottom - top - 1)))
        value = lo + frac * (hi - lo)
        cv2.line(canvas, (w + 22, y), (w + 27, y), (0, 0, 0), 1)
        cv2.putText(canvas, f"{value:.0f}", (w + 29, y + 4), cv2.FONT_HERSHEY_SIMPLEX, font_scale, (0, 0, 0), 1,
                    cv2.LINE_AA)
    cv2.putText(canvas, "mm", (w + 29, max(top - 6, 10)), cv2.FONT_HERSHEY_SIMPLEX, font_scale, (0, 0, 0), 1,
                cv2.LINE_AA)
    return canvas


def confidence_image(confidence: np.ndarray) -> np.ndarray:
    """uint8 round(255 x confidence): 8 bits are 0.004 steps, finer than any threshold one would set."""
    return np.rint(np.clip(confidence, 0.0, 1.0) * 255.0).astype(np.uint8)


def encode_ply(points: np.ndarray, colors: np.ndarray | None = None) -> bytes:
    """Binary little-endian PLY of float32 x y z (mm) and optional uchar red green blue."""
    n = len(points)
    fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    if colors is not None:
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
    rows = np.empty(n, dtype=fields)
    rows["x"], rows["y"], rows["z"] = points[:, 0], points[:, 1], points[:, 2]
    header = ["ply", "format binary_little_endian 1.0", "comment units mm", f"element vertex {n}"]
    header += ["property float x", "property float y", "property float z"]
    if colors is not None:
        rows["red"], rows["green"], rows["blue"] = colors[:, 0], colors[:, 1], colors[:, 2]
        header += ["property uchar red", "property uchar green", "property uchar blue"]
    header.append("end_header")
    return ("\n".join(header) + "\n").encode("ascii") + rows.tobytes()


def encode_outputs(
    result: StereoResult, stem: str, save_rectified: bool = False, ply: bool = False
) -> dict[str, bytes]:
    """File name -> content for one pair."""
    files: dict[str, bytes] = {}
    valid_disparity = np.where(result.valid, result.disparity, np.nan)
    if result.depth is not None:
        files[f"{stem}_depth.png"] = encode_uint16_png(result.depth)
        files[f"{stem}_depth.tiff"] = encode_image(".tiff", result.depth.astype(np.float32))
    files[f"{stem}_disparity.png"] = encode_uint16_png(valid_disparity)
    if result.depth is not None:
        files[f"{stem}_depth_color.png"] = encode_image(".png", colorize_depth(result.depth))
    if result.confidence is not None:
        files[f"{stem}_confidence.png"] = encode_image(".png", confidence_image(result.confidence))
    if save_rectified:
        for side, picture in (("left", result.rectified_left), ("right", result.rectified_right)):
            bgr = convert_color_order(picture, result.color_order, "BGR")
            files[f"{stem}_rect_{side}.png"] = encode_image(".png", bgr)
    if ply and result.Q is not None:
        files[f"{stem}.ply"] = encode_ply(result.points(), result.point_colors())
    return files


def write_outputs(
    result: StereoResult, out_dir: str | Path, stem: str, save_rectified: bool = False, ply: bool = False
) -> list[Path]:
    """Write one pair's files into ``out_dir`` (created if needed); returns the paths, in writing order."""
    out_dir = Path(out_dir)
    files = encode_outputs(result, stem, save_rectified=save_rectified, ply=ply)
    check_output_folder(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    return write_all_or_nothing({out_dir / name: data for name, data in files.items()})


def summary(result: StereoResult) -> dict:
    """JSON-ready statistics of one result."""
    return {
        "depth_mm": depth_statistics(result.depth),
        "mean_confidence": None if result.confidence is None else round(float(result.confidence.mean()), 4),
        "network_size": None if result.network_size is None else list(result.network_size),
        "timings_ms": {k: round(v, 3) for k, v in result.timings.items()},
        "providers": list(result.providers),
        "warnings": list(result.warnings),
        "alignment": None if result.alignment is None else result.alignment.as_dict(),
    }
