"""Writing one pair's results, named after the left image's stem.

A pair's files are all or nothing: every file is encoded in memory, then written to hidden temporaries, and only
then renamed into place together (``formats.write_all_or_nothing``). A failed re-run (disk full, a directory in the
way of one output) or a SIGINT/SIGTERM leaves the previous outputs of that pair as they were and no temporaries.

The uint16 PNGs (value x 256, 0 = unknown) hold 0..255.99 mm and 0..255.99 px; anything beyond is stored as
unknown, so use the float TIFF where depths can be larger. ``<stem>_confidence.png`` is uint8, round(255 x
confidence), written where the model has a confidence output.
"""
from __future__ import annotations

import dataclasses
from pathlib import Path

import cv2
import numpy as np

from .depth import depth_statistics
from .errors import ImageError
from .estimator import StereoResult
from .formats import check_output_folder, encode_uint16_png, write_all_or_nothing
from .images import convert_color_order

# The colour map's legend, to the right of the depth image (bar, ticks, unit) and below it (what the colours mean).
_FONT = cv2.FONT_HERSHEY_SIMPLEX
_INK = (0, 0, 0)
_MARGIN = 4  # px around the legend and between text boxes
_BAR_GAP, _BAR_WIDTH, _TICK_LENGTH = 6, 16, 5
_MAX_TICKS = 5
LEGEND_LINES = ("colours: 2-98 % range", "black: no valid depth")


@dataclasses.dataclass(frozen=True)
class Label:
    """One text of the legend: cv2.putText's text, origin (bottom-left of the text) and font scale."""

    text: str
    org: tuple[int, int]
    scale: float

    def box(self) -> tuple[int, int, int, int]:
        """(x0, y0, x1, y1), exclusive ends: the area cv2.getTextSize says the text covers, descenders included."""
        (tw, th), base = cv2.getTextSize(self.text, _FONT, self.scale, 1)
        x, y = self.org
        return x, y - th, x + tw, y + base

    def draw(self, canvas: np.ndarray) -> None:
        cv2.putText(canvas, self.text, self.org, _FONT, self.scale, _INK, 1, cv2.LINE_AA)


@dataclasses.dataclass(frozen=True)
class LegendLayout:
    """Where each part of the colour map picture goes, computed from the text sizes so no two texts overlap."""

    size: tuple[int, int]  # (height, width) of the whole picture
    bar: tuple[int, int, int, int]  # x0, y0, x1, y1 of the colour bar, exclusive ends
    ticks: tuple[tuple[int, Label], ...]  # (row of the tick mark, its value) from near (top) to far
    labels: tuple[Label, ...]  # the unit above the bar, then the legend lines under the picture

    def texts(self) -> tuple[Label, ...]:
        return tuple(label for _, label in self.ticks) + self.labels


def legend_layout(height: int, width: int, lo: float, hi: float) -> LegendLayout:
    """Layout for a ``height`` x ``width`` depth image whose colours span ``lo``..``hi`` mm.

    The picture grows beyond the image where the legend needs room: to the right for the widest tick value, down for
    a bar with two ticks at least and for the legend lines.
    """
    scale = max(0.35, min(0.5, height / 600))
    (_, th), base = cv2.getTextSize("0", _FONT, scale, 1)
    line = th + base + _MARGIN  # one text box and the gap to the next
    bar_x = width + _BAR_GAP
    text_x = bar_x + _BAR_WIDTH + _TICK_LENGTH + 2
    # A tick's value is centred on its row: its box reaches th/2 above it and th/2 + base below.
    unit = Label("mm", (text_x, _MARGIN + th), scale)
    top = unit.box()[3] + _MARGIN + th - th // 2
    body = max(height, top + line + th // 2 + base + _MARGIN)  # room for two ticks at the least
    bottom = body - (th // 2 + base + _MARGIN)
    count = int(max(2, min(_MAX_TICKS, 1 + (bottom - top) // line)))
    values = np.linspace(lo, hi, count)
    step = float(hi - lo) / (count - 1)
    decimals = 0 if step >= 1 else 1 if step >= 0.1 else 2  # ticks that differ must read differently
    ticks = []
    for i, value in enumerate(values):
        y = int(round(top + i * (bottom - top) / (count - 1)))
        ticks.append((y, Label(f"{value:.{decimals}f}", (text_x, y + th // 2), scale)))
    lines = tuple(Label(text, (_MARGIN, body + _MARGIN + th + i * line), scale) for i, text in enumerate(LEGEND_LINES))
    right = max(label.box()[2] for label in (unit, *(t for _, t in ticks), *lines)) + _MARGIN
    total_h = lines[-1].box()[3] + _MARGIN
    return LegendLayout((total_h, max(right, width)), (bar_x, top, bar_x + _BAR_WIDTH, bottom + 1), tuple(ticks),
                        (unit, *lines))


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
    """BGR uint8 picture of the depth (near = red, far = blue), invalid black, with a colour bar labelled in mm and
    a legend saying that the colours span the 2-98 % range and that black is no valid depth. The depth image is
    the picture's top-left ``depth.shape``; the legend takes the rest (:func:`legend_layout`)."""
    h, w = depth.shape
    lo, hi = depth_range(depth)
    finite = np.isfinite(depth)
    # Near is drawn warm: invert so the smallest depth maps to the top of TURBO (red).
    level = np.where(finite, 255.0 * (hi - np.clip(depth, lo, hi)) / (hi - lo), 0).astype(np.uint8)
    picture = cv2.applyColorMap(level, colormap)
    picture[~finite] = 0

    layout = legend_layout(h, w, lo, hi)
    canvas = np.full((*layout.size, 3), 255, dtype=np.uint8)
    canvas[:h, :w] = picture
    x0, y0, x1, y1 = layout.bar
    ramp = np.linspace(255, 0, y1 - y0).astype(np.uint8)[:, None]
    canvas[y0:y1, x0:x1] = cv2.applyColorMap(np.repeat(ramp, x1 - x0, axis=1), colormap)
    for y, label in layout.ticks:
        cv2.line(canvas, (x1, y), (x1 + _TICK_LENGTH, y), _INK, 1)
    for label in layout.texts():
        label.draw(canvas)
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
        "valid_fraction": round(float(result.valid.mean()), 4),  # of the disparity, with or without depth
        "depth_mm": depth_statistics(result.depth),
        "mean_confidence": None if result.confidence is None else round(float(result.confidence.mean()), 4),
        "network_size": None if result.network_size is None else list(result.network_size),
        "preset": result.preset,
        "refined_levels": [list(size) for size in result.levels],
        "timings_ms": {k: round(v, 3) for k, v in result.timings.items()},
        "providers": list(result.providers),
        "warnings": list(result.warnings),
        "alignment": None if result.alignment is None else result.alignment.as_dict(),
        "rows": None if result.rows is None else {**result.rows.as_dict(), "realigned": result.rows_realigned},
        "field_stop_fraction": round(result.field_stop_fraction, 4),
        "beyond_range_fraction": (None if result.beyond_range_fraction is None
                                  else round(result.beyond_range_fraction, 6)),
    }
