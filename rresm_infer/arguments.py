"""The estimator's arguments, checked: each refusal a ValueError (or an ImageError for an image) naming the argument.

``DepthEstimator`` calls these at construction and ``predict`` at each pair, so a wrong value fails before anything
is loaded or run, in words that say which argument and what it takes.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from .alignment import DEFAULT_THRESHOLD_PX, RowFit
from .calibration import RectifiedCalibration, StereoCalibration, doffs_problem, geometry_problem
from .cascade import DEFAULT_PRESET, check_preset
from .errors import ImageError
from .network import int_metadata

# Larger than any camera's shorter side: a model asking for more is a broken file, not a recommendation.
MAX_MIN_NETWORK_SIDE = 8192


def check_min_network_side(value: int | None) -> int | None:
    if value is not None and (isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 0):
        raise ValueError(f"min_network_side must be a non-negative integer or None, got {value!r}")
    return None if value is None else int(value)


def check_min_confidence(value: float) -> float:
    if not (isinstance(value, (int, float, np.number)) and not isinstance(value, bool)
            and 0.0 <= value <= 1.0):  # also refuses NaN, a string and None
        raise ValueError(f"min_confidence must be a number in [0, 1], got {value!r}")
    return float(value)


def check_target_disparity(value: float | None) -> float | None:
    if value is not None and not (isinstance(value, (int, float, np.number)) and not isinstance(value, bool)
                                  and 0 < value < float("inf")):
        raise ValueError(f"target_disparity must be a positive, finite number of pixels or None, got {value!r}")
    return None if value is None else float(value)


def check_flag(name: str, value: bool) -> bool:
    if not isinstance(value, (bool, np.bool_)):
        raise ValueError(f"{name} must be True or False, got {value!r}")
    return bool(value)


def check_align_rows(value: bool | RowFit | None) -> tuple[bool, RowFit | None]:
    """(fit the rows, the fit to apply to every pair or None). None (what ``result.rows`` is after a pair with too
    few features) means fit every pair."""
    if value is None:
        return True, None
    if isinstance(value, RowFit):
        return True, checked_fit(value, "align_rows")
    if not isinstance(value, (bool, np.bool_)):
        raise ValueError(f"align_rows must be True, False, None or a RowFit (a result's rows), got {value!r}")
    return bool(value), None


def checked_fit(fit: RowFit, name: str) -> RowFit:
    """A row fit given to be applied: refused where it could not be (non-finite terms) or would not be (beyond the
    alignment threshold: the calibration does not fit), rather than silently left out. One under 0.1 px is taken:
    it moves nothing, as a fitted one would not."""
    terms = (fit.offset_px, fit.tilt_px, fit.stretch_px)
    if not all(np.isfinite(terms)) or fit.width < 1 or fit.height < 1:
        raise ValueError(f"{name}: the row fit's terms must be finite and its size positive, got {fit!r}")
    if fit.largest_px > DEFAULT_THRESHOLD_PX:
        raise ValueError(f"{name}: the row fit reaches {fit.largest_px:.2f} px, beyond the {DEFAULT_THRESHOLD_PX:g} px "
                         "a re-alignment corrects (there the calibration does not fit the images)")
    return fit


def speed_choice(preset: str | None, scale: float | None, latency_ms: float | None) -> str | None:
    """The preset of the one speed request among ``preset``, ``scale`` and ``latency_ms``: none given is the
    default preset; a scale or a latency is no preset (None)."""
    given = [name for name, value in (("preset", preset), ("scale", scale), ("latency_ms", latency_ms))
             if value is not None]
    if len(given) > 1:
        raise ValueError(f"give one of preset, scale and latency_ms, not {' and '.join(given)}")
    if scale is not None and not (isinstance(scale, (int, float, np.number)) and 0 < scale <= 1):
        raise ValueError(f"scale must be in (0, 1], got {scale!r}")
    if latency_ms is not None and not (isinstance(latency_ms, (int, float, np.number))
                                       and not isinstance(latency_ms, bool) and 0 < latency_ms < float("inf")):
        raise ValueError(f"latency_ms must be a positive number of milliseconds, got {latency_ms!r}")
    if not given:
        return DEFAULT_PRESET
    return None if preset is None else check_preset(preset)


def rectified_geometry(
    calibration: StereoCalibration | RectifiedCalibration | None,
    focal_px: float | None, baseline_mm: float | None, doffs_px: float | None,
) -> RectifiedCalibration | None:
    """The rectified pair's geometry: the calibration's (a Middlebury calib.txt) or the given numbers, or None."""
    if (focal_px is None) != (baseline_mm is None):
        raise ValueError("give both focal_px and baseline_mm, or neither")
    if calibration is not None and (focal_px is not None or doffs_px is not None):
        raise ValueError("focal_px/baseline_mm/doffs_px are for rectified inputs; with a calibration they come from it")
    if doffs_px is not None and focal_px is None:
        raise ValueError("doffs_px needs focal_px and baseline_mm")
    if isinstance(calibration, RectifiedCalibration):
        return calibration
    if focal_px is None:
        return None
    problem = geometry_problem(focal_px, baseline_mm) or doffs_problem(0.0 if doffs_px is None else doffs_px)
    if problem is not None:
        raise ValueError(f"focal_px/baseline_mm/doffs_px: {problem}")
    return RectifiedCalibration(focal_px, baseline_mm, 0.0 if doffs_px is None else doffs_px)  # type: ignore[arg-type]


# What predict takes for a view, in the words of the error a caller gets for anything else.
ACCEPTED_SOURCES = ("a file path (str or pathlib.Path) or a numpy uint8/uint16 image array "
                    "(H x W, H x W x 3 or H x W x 4)")


def check_image_source(source: object, side: str) -> None:
    """An ImageError naming what was given, unless ``source`` is a path or an array (whose pixels load_pair checks).

    Without it a list or None reaches pathlib and surfaces as a TypeError about os.PathLike.
    """
    if isinstance(source, (str, Path, np.ndarray)):
        return
    kind = type(source)
    name = kind.__qualname__ if kind.__module__ == "builtins" else f"{kind.__module__}.{kind.__qualname__}"
    hint = "; np.asarray(x, dtype=np.uint8) makes one from a list" if isinstance(source, (list, tuple)) else ""
    raise ImageError(f"{side} image is a {name}; give {ACCEPTED_SOURCES}{hint}")


def check_initial(disparity: object, levels: object, width: int, height: int) -> None:
    """A ValueError unless a warm start's disparity is a ``width`` x ``height`` array and it has a level to refine."""
    shape = getattr(disparity, "shape", None)
    if shape != (height, width) or not levels:
        raise ValueError(f"initial: a {width}x{height} disparity and at least one level are needed, got "
                         f"{'a ' + type(disparity).__name__ if shape is None else shape[::-1]} and {levels!r}")


def model_min_side(session) -> int:
    """The shorter side (px) the model asks its inputs to be enlarged to (metadata ``min_network_side``), 0 if none."""
    if "min_network_side" not in session.metadata:
        return 0
    return int_metadata(session.metadata, "min_network_side", session.path, MAX_MIN_NETWORK_SIDE)
