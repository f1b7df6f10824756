"""Writing one pair's results, named after the left image's stem.

A pair's files are all or nothing: every file is encoded in memory, then written to hidden temporaries, and only
then renamed into place together (``formats.write_all_or_nothing``). A failed re-run (disk full, a directory in the
way of one output) or a SIGINT/SIGTERM leaves the previous outputs of that pair as they were and no temporaries.

The uint16 PNGs (value x 256, 0 = unknown) hold 0..255.99 mm and 0..255.99 px; anything beyond is stored as
unknown, so use the float TIFF, or a smaller ``depth_scale`` for the depth PNG, where depths can be larger. Each
PNG records its scale in a tEXt chunk (``formats.read_uint16_png`` reads it back). ``<stem>_confidence.png`` is
uint8, round(255 x confidence), written where the model has a confidence output. Without depth the disparity gets
the colour picture, ``<stem>_disparity_color.png``.
"""
from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from pathlib import Path

import cv2
import numpy as np

from .depth import depth_statistics
from .errors import ImageError
from .result import StereoResult
from .formats import PNG_SCALE, check_output_folder, encode_uint16_png, write_all_or_nothing
from .images import convert_color_order

# The colour map's legend, to the right of the map (bar, ticks, unit) and below it (what the colours mean).
_FONT = cv2.FONT_HERSHEY_SIMPLEX
_INK = (0, 0, 0)
_MARGIN = 4  # px around the legend and between text boxes
_BAR_GAP, _BAR_WIDTH, _TICK_LENGTH = 6, 16, 5
_MAX_TICKS = 5
LEGEND_LINES = ("colours: 2-98 % range", "black: no valid depth")
DISPARITY_LEGEND_LINES = ("colours: 2-98 % range", "black: no valid disparity")
COLORMAP = cv2.COLORMAP_TURBO
# The part of TURBO the maps use, far to near: both of its own ends are dark (L* 12 blue, 24 red) and would read as
# the black of an invalid pixel; levels 32..224 keep L* at 46 or more.
MAP_LEVELS = (32, 224)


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


def legend_layout(height: int, width: int, top: float, bottom: float, unit: str = "mm",
                  lines: tuple[str, ...] = LEGEND_LINES) -> LegendLayout:
    """Layout for a ``height`` x ``width`` map whose colour bar runs from ``top`` (near, its warm end) to
    ``bottom`` (far), in ``unit``, with the legend ``lines`` under the picture.

    The picture grows beyond the image where the legend needs room: to the right for the widest tick value, down for
    a bar with two ticks at least and for the legend lines.
    """
    scale = max(0.35, min(0.5, height / 600))
    (_, th), base = cv2.getTextSize("0", _FONT, scale, 1)
    line = th + base + _MARGIN  # one text box and the gap to the next
    bar_x = width + _BAR_GAP
    text_x = bar_x + _BAR_WIDTH + _TICK_LENGTH + 2
    # A tick's value is centred on its row: its box reaches th/2 above it and th/2 + base below.
    unit_label = Label(unit, (text_x, _MARGIN + th), scale)
    first = unit_label.box()[3] + _MARGIN + th - th // 2
    body = max(height, first + line + th // 2 + base + _MARGIN)  # room for two ticks at the least
    last = body - (th // 2 + base + _MARGIN)
    count = int(max(2, min(_MAX_TICKS, 1 + (last - first) // line)))
    values = np.linspace(top, bottom, count)
    step = abs(float(bottom - top)) / (count - 1)
    decimals = 0 if step >= 1 else 1 if step >= 0.1 else 2  # ticks that differ must read differently
    ticks = []
    for i, value in enumerate(values):
        y = int(round(first + i * (last - first) / (count - 1)))
        ticks.append((y, Label(f"{value:.{decimals}f}", (text_x, y + th // 2), scale)))
    texts = tuple(Label(text, (_MARGIN, body + _MARGIN + th + i * line), scale) for i, text in enumerate(lines))
    right = max(label.box()[2] for label in (unit_label, *(t for _, t in ticks), *texts)) + _MARGIN
    total_h = texts[-1].box()[3] + _MARGIN
    return LegendLayout((total_h, max(right, width)), (bar_x, first, bar_x + _BAR_WIDTH, last + 1), tuple(ticks),
                        (unit_label, *texts))


def encode_image(suffix: str, image: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(suffix, image)
    if not ok:
        raise ImageError(f"could not encode a {suffix} image of shape {image.shape} and type {image.dtype}")
    return buf.tobytes()


def depth_range(depth: np.ndarray) -> tuple[float, float]:
    """The colour map's range: 2nd..98th percentile of the valid values, so a few outliers do not flatten it."""
    finite = depth[np.isfinite(depth)]
    if finite.size == 0:
        return 0.0, 1.0
    lo, hi = (float(v) for v in np.percentile(finite, [2, 98]))
    return (lo, hi) if hi > lo else (lo, lo + 1.0)


def map_colors(nearness: np.ndarray) -> np.ndarray:
    """BGR uint8 colours of ``nearness`` in [0, 1] (0 far: blue, 1 near: red) from :data:`MAP_LEVELS` of TURBO."""
    lo, hi = MAP_LEVELS
    level = np.rint(lo + (hi - lo) * np.clip(nearness, 0.0, 1.0)).astype(np.uint8)
    return cv2.applyColorMap(level, COLORMAP)


def colorize(values: np.ndarray, near_is_large: bool, unit: str, lines: tuple[str, ...]) -> np.ndarray:
    """BGR uint8 picture of a map (near = red, far = blue; ``near_is_large`` for a disparity), invalid black, with a
    colour bar labelled in ``unit`` and the legend ``lines``. The map is the picture's top-left ``values.shape``; the
    legend takes the rest (:func:`legend_layout`)."""
    h, w = values.shape
    lo, hi = depth_range(values)
    finite = np.isfinite(values)
    nearness = (np.where(finite, values, lo) - lo) / (hi - lo)
    picture = map_colors(nearness if near_is_large else 1.0 - nearness)
    picture[~finite] = 0

    layout = legend_layout(h, w, *((hi, lo) if near_is_large else (lo, hi)), unit=unit, lines=lines)
    canvas = np.full((*layout.size, 3), 255, dtype=np.uint8)
    canvas[:h, :w] = picture
    x0, y0, x1, y1 = layout.bar
    ramp = np.linspace(1.0, 0.0, y1 - y0)[:, None]
    canvas[y0:y1, x0:x1] = map_colors(np.repeat(ramp, x1 - x0, axis=1))
    for y, label in layout.ticks:
        cv2.line(canvas, (x1, y), (x1 + _TICK_LENGTH, y), _INK, 1)
    for label in layout.texts():
        label.draw(canvas)
    return canvas


def colorize_depth(depth: np.ndarray) -> np.ndarray:
    """The depth's colour picture: near red, far blue, invalid black, a bar in mm (:func:`colorize`)."""
    return colorize(depth, False, "mm", LEGEND_LINES)


def colorize_disparity(disparity: np.ndarray) -> np.ndarray:
    """The disparity's colour picture, NaN where invalid: large (near) red, small blue, a bar in px."""
    return colorize(disparity, True, "px", DISPARITY_LEGEND_LINES)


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


def depth_png_warning(depth: np.ndarray | None, scale: float = PNG_SCALE) -> str | None:
    """What the uint16 depth PNG at ``scale`` cannot hold (deeper than 65535 / scale mm), and the scale that would."""
    if depth is None:
        return None
    deepest = 65535 / scale
    with np.errstate(invalid="ignore"):
        clipped = int(np.count_nonzero(depth > deepest))
    if clipped == 0:
        return None
    valid = int(np.count_nonzero(np.isfinite(depth)))
    which = "all valid pixels" if clipped == valid else f"{clipped} of the {valid} valid pixels ({clipped / valid:.1%})"
    fits = 2.0 ** np.floor(np.log2(65535 / float(np.nanmax(depth))))
    return (f"{which} lie beyond {np.floor(deepest * 100) / 100:.2f} mm, which the uint16 depth PNG (mm x "
            f"{scale:g}) stores as 0 (unknown); the float TIFF holds them, and --depth-scale {fits:g} (depth_scale=) "
            f"a PNG up to {65535 / fits:.0f} mm")


def encode_outputs(
    result: StereoResult, stem: str, save_rectified: bool = False, ply: bool = False,
    depth_scale: float = PNG_SCALE,
) -> dict[str, bytes]:
    """File name -> content for one pair; the depth PNG holds round(mm x ``depth_scale``)."""
    files: dict[str, bytes] = {}
    valid_disparity = np.where(result.valid, result.disparity, np.nan)
    if result.depth is not None:
        files[f"{stem}_depth.png"] = encode_uint16_png(result.depth, depth_scale)
        files[f"{stem}_depth.tiff"] = encode_image(".tiff", result.depth.astype(np.float32))
    files[f"{stem}_disparity.png"] = encode_uint16_png(valid_disparity)
    if result.depth is not None:
        files[f"{stem}_depth_color.png"] = encode_image(".png", colorize_depth(result.depth))
    else:
        files[f"{stem}_disparity_color.png"] = encode_image(".png", colorize_disparity(valid_disparity))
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
    result: StereoResult, out_dir: str | Path, stem: str, save_rectified: bool = False, ply: bool = False,
    depth_scale: float = PNG_SCALE,
) -> list[Path]:
    """Write one pair's files into ``out_dir`` (created if needed); returns the paths, in writing order."""
    return write_files(encode_outputs(result, stem, save_rectified=save_rectified, ply=ply, depth_scale=depth_scale),
                       out_dir)


def write_files(files: Mapping[str, bytes], out_dir: str | Path) -> list[Path]:
    """Write one pair's encoded files (:func:`encode_outputs`, perhaps made in another process) into ``out_dir``,
    all or nothing; returns the paths, in the given order."""
    out_dir = Path(out_dir)
    check_output_folder(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    return write_all_or_nothing({out_dir / name: data for name, data in files.items()})


def summary(result: StereoResult, depth_scale: float = PNG_SCALE) -> dict:
    """JSON-ready statistics of one result, its files written with ``depth_scale``: the result's warnings and what
    the depth PNG could not hold."""
    png_warning = depth_png_warning(result.depth, depth_scale)
    return {
        "valid_fraction": round(float(result.valid.mean()), 4),  # of the disparity, with or without depth
        "depth_mm": depth_statistics(result.depth),
        "mean_confidence": None if result.confidence is None else round(float(result.confidence.mean()), 4),
        "network_size": None if result.network_size is None else list(result.network_size),
        "preset": result.preset,
        "refined_levels": [list(size) for size in result.levels],
        "source": result.source,
        "timings_ms": {k: round(v, 3) for k, v in result.timings.items()},
        "providers": list(result.providers),
        "warnings": [*result.warnings, *([png_warning] if png_warning else [])],
        "depth_png_scale": None if result.depth is None else depth_scale,
        "alignment": None if result.alignment is None else result.alignment.as_dict(),
        "rows": None if result.rows is None else {**result.rows.as_dict(), "realigned": result.rows_realigned},
        "field_stop_fraction": round(result.field_stop_fraction, 4),
        "beyond_range_fraction": (None if result.beyond_range_fraction is None
                                  else round(result.beyond_range_fraction, 6)),
    }
