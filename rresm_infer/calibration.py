"""Stereo calibration files: the SCARED ``endoscope_calibration.yaml``, the JSON the SCARED toolkit writes, and
Middlebury's ``calib.txt`` of an already-rectified pair. Other tools' formats (an OpenCV Q matrix alone, KITTI,
Hamlyn) are read in :mod:`calibration_formats`; :func:`read_calibration` picks the reader.

Conventions (OpenCV ``stereoCalibrate``): K1/D1 left intrinsics and distortion, K2/D2 right, and R, T map
left-camera coordinates to right-camera coordinates. T is in millimetres.

A rectified pair (:class:`RectifiedCalibration`) needs no R, T or distortion: its rows already line up, and depth is
Z = f * B / (d + doffs), where doffs = cx1 - cx0 is the x-difference of the two principal points (0 when rectified
with OpenCV's CALIB_ZERO_DISPARITY, as the SCARED recipe is). It is the same geometry as OpenCV's Q matrix with
Q[3, 3] = (cx0 - cx1) / Tx = doffs / B.
"""
from __future__ import annotations

import dataclasses
import json
import math
import re
from pathlib import Path
from collections.abc import Sequence
from typing import Any

import cv2
import numpy as np

from .errors import CalibrationError

# Spellings seen in the wild: K* in the SCARED toolkit, M* in the SCARED yaml and OpenCV's stereo_calib sample.
_KEY_SPELLINGS: dict[str, tuple[str, ...]] = {
    "K1": ("K1", "M1"),
    "D1": ("D1",),
    "K2": ("K2", "M2"),
    "D2": ("D2",),
    "R": ("R",),
    "T": ("T",),
}
_SIZE_KEYS = ("image_width", "image_height", "width", "height", "image_size", "imageSize")
# OpenCV's reprojection matrix of a rectified pair, alone in a file (the SCARED toolkit's per-frame JSON).
Q_KEYS = ("Q", "reprojection-matrix", "reprojection_matrix")
_WANTED_KEYS = tuple(k for spellings in _KEY_SPELLINGS.values() for k in spellings) + _SIZE_KEYS + Q_KEYS
# Formats OpenCV's FileStorage reads, by suffix; JSON is parsed here. Any other file is a text format.
_FILESTORAGE_SUFFIXES = (".yaml", ".yml", ".xml", ".gz")
_UTF8_BOM = b"\xef\xbb\xbf"
_MAX_TEXT_BYTES = 64 * 1024  # the real files are a few hundred bytes; a larger text file is none of them
# JSON and YAML may carry a tool's extra entries (per-view poses of the calibration run) beside the ones read.
_MAX_DOCUMENT_BYTES = 16 << 20
# Plausible baseline |T| in mm. Below 0.5 mm no stereo endoscope exists (the narrowest, e.g. 3D neuro-endoscopes,
# have ~1-2 mm; SCARED's da Vinci scope 4.1-4.4 mm): a value that short is almost always a calibration saved in
# metres. Above 1000 mm is wider than any stereo camera a depth map in mm is made for (car rigs such as KITTI's are
# 0.54 m): a translation that long is a calibration in another unit (um) or a corrupt file.
BASELINE_RANGE_MM = (0.5, 1000.0)
# Plausible focal length in pixels. A lens images its field onto the sensor with f = (width / 2) / tan(fov / 2): a
# 64-pixel image with a 175-degree fisheye still has f > 1 px, and a 100-megapixel telephoto stays under 1e6 px.
# Outside, f * B / d is not a depth (1e-300 gives 0 mm, 1e300 gives inf).
FOCAL_RANGE_PX = (1.0, 1e6)
# The right camera may look in a direction at most this far from the left one's. Stereo rigs for dense matching
# converge by a few degrees (endoscopes < 1 degree); past 45 the rectified views hardly overlap, and an R of 90 or 180
# degrees is a transposed, inverted or mislabelled matrix, which would otherwise rectify into plausible-looking noise.
MAX_ROTATION_DEG = 45.0
# Sides of an image size: OpenCV takes sizes as 32-bit ints, and no camera has a side over 100 000 px.
_MAX_IMAGE_SIDE = 100_000
# An integer beyond 2**53 cannot be a calibration value written as an integer: float64 cannot even hold it exactly,
# and OpenCV's parser clamps anything beyond int64 to +-2**63 without a word.
_MAX_EXACT_INT = 2**53
_ROTATION_TOL = 1e-3
_MAX_MATRIX_ELEMENTS = 16  # Q, the largest matrix a calibration file holds, is 4 x 4


@dataclasses.dataclass(frozen=True, eq=False)
class StereoCalibration:
    """Intrinsics, distortion and left->right pose of a stereo camera. Arrays are float64 and read-only."""

    K1: np.ndarray
    D1: np.ndarray
    K2: np.ndarray
    D2: np.ndarray
    R: np.ndarray
    T: np.ndarray
    image_size: tuple[int, int] | None = None  # (width, height), as OpenCV takes it
    source: str | None = None

    def __post_init__(self) -> None:
        for name in ("K1", "D1", "K2", "D2", "R", "T"):
            arr = np.array(getattr(self, name), dtype=np.float64)
            if name in ("D1", "D2"):
                arr = arr.reshape(1, -1)
            elif name == "T":
                arr = arr.reshape(3, 1) if arr.size == 3 else arr
            arr.setflags(write=False)
            object.__setattr__(self, name, arr)
        if self.image_size is not None:
            object.__setattr__(self, "image_size", (int(self.image_size[0]), int(self.image_size[1])))
        _validate(self)

    @property
    def focal_px(self) -> float:
        """Left focal length in pixels (fx of K1), before rectification."""
        return float(self.K1[0, 0])

    @property
    def baseline_mm(self) -> float:
        """Distance between the optical centres, |T|, in millimetres."""
        return float(np.linalg.norm(self.T))

    @classmethod
    def from_file(cls, path: str | Path) -> "StereoCalibration":
        """Read a calibration with distortion and pose: OpenCV FileStorage YAML/XML, JSON (FileStorage JSON or
        plain nested lists) or Hamlyn's text files. A rectified pair's file is refused: see :func:`read_calibration`."""
        calibration = read_calibration(path)
        if not isinstance(calibration, StereoCalibration):
            raise CalibrationError("is the calibration of an already-rectified pair, with nothing to rectify; read "
                                   "it with read_calibration()", path)
        return calibration


@dataclasses.dataclass(frozen=True)
class RectifiedCalibration:
    """The geometry of an already-rectified pair: nothing to rectify, depth = f * B / (d + doffs).

    ``cx``/``cy`` are the left principal point (px), None for the image centre; they place the 3-D points only.
    """

    focal_px: float
    baseline_mm: float
    doffs_px: float = 0.0
    cx: float | None = None
    cy: float | None = None
    image_size: tuple[int, int] | None = None  # (width, height)
    source: str | None = None

    def __post_init__(self) -> None:
        problem = geometry_problem(self.focal_px, self.baseline_mm) or doffs_problem(self.doffs_px)
        for name in ("cx", "cy"):
            value = getattr(self, name)
            if problem is None and value is not None and not _finite_number(value):
                problem = f"{name} must be a finite number, got {value!r}"
        if problem is not None:
            raise CalibrationError(problem, self.source)
        for name in ("focal_px", "baseline_mm", "doffs_px", "cx", "cy"):
            value = getattr(self, name)
            object.__setattr__(self, name, None if value is None else float(value))
        if self.image_size is not None:
            object.__setattr__(self, "image_size", (int(self.image_size[0]), int(self.image_size[1])))

    @classmethod
    def from_file(cls, path: str | Path) -> "RectifiedCalibration":
        """Read a rectified pair's calibration: Middlebury 2014 ``calib.txt`` (cam0, cam1, doffs, baseline in mm,
        width, height), an OpenCV Q matrix alone or KITTI's ``calib_cam_to_cam.txt``."""
        calibration = read_calibration(path)
        if not isinstance(calibration, RectifiedCalibration):
            raise CalibrationError("is a calibration to rectify with (distortion and pose), not that of an "
                                   "already-rectified pair; read it with read_calibration()", path)
        return calibration


def read_calibration(path: str | Path) -> "StereoCalibration | RectifiedCalibration":
    """Any calibration the SDK reads: a stereo calibration to rectify with (SCARED yaml/JSON, OpenCV YAML/XML,
    Hamlyn's files or their folder) or a rectified pair's (Middlebury calib.txt, an OpenCV Q matrix, KITTI)."""
    from . import calibration_formats

    path = Path(path)
    if path.is_dir():
        return calibration_formats.read_folder(path)
    path = _existing_file(path)
    suffix = path.suffix.lower()
    if suffix != ".json" and suffix not in _FILESTORAGE_SUFFIXES:
        return calibration_formats.read_text_calibration(path, read_text(path))
    values = _read_json(path) if suffix == ".json" else _read_filestorage(path)
    q_keys = [k for k in Q_KEYS if values.get(k) is not None]
    if q_keys and not any(values.get(k) is not None for k in _KEY_SPELLINGS["K1"]):
        if not isinstance(values[q_keys[0]], np.ndarray):
            raise CalibrationError(f"{q_keys[0]} is not a matrix", path)
        return calibration_formats.rectified_from_q(values[q_keys[0]], path, q_keys[0])
    return _from_values(values, path)


def read_text(path: Path, max_bytes: int = _MAX_TEXT_BYTES) -> str:
    """A text calibration's content: UTF-8 (ASCII included), a byte-order mark some editors write accepted."""
    if path.stat().st_size > max_bytes:
        raise CalibrationError(f"is over {max_bytes // 1024} KB; no calibration file of its kind is that long", path)
    try:
        data = path.read_bytes()
    except OSError as e:
        raise CalibrationError(f"cannot read calibration ({e.strerror or e})", path) from None
    try:
        return data.decode("utf-8-sig")
    except UnicodeDecodeError as e:
        raise CalibrationError(f"not a readable calibration: byte {e.start} is not text (UTF-8)", path) from None


def doffs_problem(doffs_px: Any) -> str | None:
    """Why ``doffs_px`` cannot be the principal points' x-difference of a rectified pair, or None."""
    if not _finite_number(doffs_px):
        return f"doffs must be a finite number of pixels, got {doffs_px!r}"
    if abs(float(doffs_px)) > _MAX_IMAGE_SIDE:
        return f"doffs {float(doffs_px):g} px is larger than any image ({_MAX_IMAGE_SIDE} px)"
    return None


def _finite_number(value: Any) -> bool:
    if isinstance(value, bool):
        return False
    try:
        return math.isfinite(float(value))
    except (TypeError, ValueError, OverflowError):
        return False


def _existing_file(path: str | Path) -> Path:
    path = Path(path)
    if not path.is_file():
        raise CalibrationError("calibration file not found", path)
    if path.stat().st_size == 0:
        raise CalibrationError("calibration file is empty", path)
    return path


def geometry_problem(focal_px: float, baseline_mm: float) -> str | None:
    """Why (focal, baseline) cannot turn disparity into depth in mm, or None when both are plausible.

    Shared by calibration files and by the focal_px/baseline_mm given for rectified inputs, so both refuse alike.
    """
    return range_problem("focal length", focal_px, FOCAL_RANGE_PX, "px") or range_problem(
        "baseline", baseline_mm, BASELINE_RANGE_MM, "mm"
    )


def range_problem(name: str, value: Any, bounds: tuple[float, float], unit: str) -> str | None:
    """Why ``value`` is not a finite number within ``bounds``, or None. NaN, inf, 0 and negatives all fail."""
    try:
        v = float(value)
    except (TypeError, ValueError, OverflowError):
        return f"{name} must be a number, got {value!r}"
    if not math.isfinite(v) or v <= 0:
        return f"{name} must be a positive finite number, got {v:g} {unit}"
    lo, hi = bounds
    if not lo <= v <= hi:
        return f"{name} {v:.4g} {unit} is outside the plausible range {lo:g}..{hi:g} {unit}"
    return None


class _DuplicateKey(Exception):
    """Raised inside json.loads: the key that appears twice in one object."""


class _HugeInteger(Exception):
    """Raised inside json.loads: an integer literal of more digits than any float64 holds exactly."""


def _unique_object(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, value in pairs:
        if key in out:
            raise _DuplicateKey(key)
        out[key] = value
    return out


def _json_int(text: str) -> int:
    # Called with the literal's text, before int() runs: a 5000-digit literal never reaches Python's digit limit.
    value = int(text) if len(text) <= 20 else None
    if value is None or abs(value) > _MAX_EXACT_INT:
        raise _HugeInteger(f"{text[:12]}... ({len(text.lstrip('-'))} digits)" if len(text) > 20 else text)
    return value


def _read_json(path: Path) -> dict[str, Any]:
    # Parsed directly rather than via FileStorage: the same code then reads OpenCV's {"type_id": "opencv-matrix"}
    # objects and hand-written nested lists, and errors carry json's line/column.
    try:
        doc = json.loads(read_text(path, _MAX_DOCUMENT_BYTES), object_pairs_hook=_unique_object, parse_int=_json_int)
    except _DuplicateKey as e:
        raise CalibrationError(f"key {e.args[0]!r} appears twice; which one is meant is ambiguous", path) from None
    except _HugeInteger as e:
        raise CalibrationError(f"integer {e.args[0]} is too large for a calibration value", path) from None
    except json.JSONDecodeError as e:
        raise CalibrationError(f"not a readable JSON calibration ({e.msg} at line {e.lineno} column {e.colno})",
                               path) from None
    except RecursionError:
        raise CalibrationError("not a readable JSON calibration (nested too deeply)", path) from None
    except ValueError as e:  # a number json cannot hold
        raise CalibrationError(f"not a readable JSON calibration ({e})", path) from None
    if not isinstance(doc, dict):
        raise CalibrationError("JSON calibration must be an object with keys K1 D1 K2 D2 R T", path)
    for key in _WANTED_KEYS:
        if key in doc and _holds_boolean(doc[key]):
            raise CalibrationError(f"{key!r} holds true/false where a number belongs", path)
    return {k: _json_value(v, k, path) for k, v in doc.items()}


def _holds_boolean(value: Any) -> bool:
    """JSON true/false anywhere in a value: Python reads them as 1 and 0, which a calibration never means."""
    if isinstance(value, bool):
        return True
    if isinstance(value, list):
        return any(_holds_boolean(v) for v in value)
    if isinstance(value, dict):
        return any(_holds_boolean(v) for v in value.values())
    return False


def _json_value(value: Any, key: str, path: Path) -> Any:
    if isinstance(value, dict) and value.get("type_id") in ("opencv-matrix", "opencv-nd-matrix"):
        try:
            shape = (int(value["rows"]), int(value["cols"])) if "rows" in value else tuple(map(int, value["sizes"]))
            return np.asarray(value["data"], dtype=np.float64).reshape(shape)
        except (KeyError, ValueError, TypeError, OverflowError) as e:
            raise CalibrationError(f"malformed opencv-matrix {key!r} ({e})", path) from None
    if isinstance(value, list):
        try:
            return np.asarray(value, dtype=np.float64)
        except (ValueError, TypeError, OverflowError):
            raise CalibrationError(f"{key!r} is not a numeric matrix", path) from None
    return value


def _read_filestorage(path: Path) -> dict[str, Any]:
    try:
        with open(path, "rb") as f:
            bom = f.read(len(_UTF8_BOM)) == _UTF8_BOM
        # OpenCV's parsers refuse a byte-order mark; the text after it is parsed from memory instead.
        if bom:
            fs = cv2.FileStorage(read_text(path, _MAX_DOCUMENT_BYTES), cv2.FILE_STORAGE_READ | cv2.FILE_STORAGE_MEMORY)
        else:
            fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    except OSError as e:
        raise CalibrationError(f"cannot read calibration ({e.strerror or e})", path) from None
    except (cv2.error, SystemError) as e:  # a parse error surfaces as SystemError from the constructor
        raise CalibrationError(f"not a readable OpenCV YAML/XML calibration ({_parse_error(e)})", path) from None
    try:
        if not fs.isOpened():
            raise CalibrationError("not a readable OpenCV calibration file", path)
        root = fs.root()
        if not root.isMap():
            raise CalibrationError("not an OpenCV calibration file (no top-level map of keys)", path)
        try:
            keys = root.keys()
        except UnicodeDecodeError:  # OpenCV hands the names over as they are written
            raise CalibrationError("not a readable OpenCV YAML/XML calibration (a key is not UTF-8 text)",
                                   path) from None
        _refuse_duplicates(keys, path)
        out: dict[str, Any] = {}
        # Only the entries we use are read: a tool's extra entries (per-view poses, P1/P2...) can neither break nor
        # slow down loading.
        for key in _WANTED_KEYS:
            node = fs.getNode(key)
            if node.isNone():
                continue
            try:
                out[key] = _filestorage_value(node)
            except (cv2.error, SystemError, ValueError, TypeError, OverflowError) as e:
                # A node that looks like a matrix but is not one (no rows, wrong data count, nested data...).
                raise CalibrationError(f"malformed entry {key!r} ({_cv_reason(e)})", path) from None
        return out
    finally:
        fs.release()


def _refuse_duplicates(keys: Sequence[str], path: Path) -> None:
    """FileStorage keeps every copy of a repeated key and getNode returns the first: refuse rather than guess."""
    seen: set[str] = set()
    for key in keys:
        if key in seen and key in _WANTED_KEYS:
            raise CalibrationError(f"key {key!r} appears twice; which one is meant is ambiguous", path)
        seen.add(key)


def _filestorage_value(node: cv2.FileNode) -> Any:
    if node.isMap():
        return _filestorage_matrix(node)
    if node.isSeq():
        return _filestorage_numbers(node, "sequence")
    if node.isReal() or node.isInt():
        return _filestorage_real(node)
    if node.isString():
        return node.string()
    return None


def _filestorage_matrix(node: cv2.FileNode) -> np.ndarray | None:
    """An ``!!opencv-matrix`` map read element by element, after checking rows x cols against the data.

    Not ``FileNode.mat()``: given a rows/cols that overflows int (e.g. ``cols: 99999999999999999999``) it corrupts
    the heap and aborts the whole process, which no exception handler can catch.
    """
    rows, cols, data = node.getNode("rows"), node.getNode("cols"), node.getNode("data")
    if data.isNone():
        return None  # some other map; ignored unless it is a key we need, which then reports "not a matrix"
    dt = node.getNode("dt")
    if dt.isString() and not dt.string().strip().isalpha():
        raise ValueError(f"multi-channel dt {dt.string()!r}; calibration matrices have one channel")
    shape = []
    for name, dim in (("rows", rows), ("cols", cols)):
        value = dim.real() if dim.isInt() else None
        if value is None or not 1 <= value <= _MAX_MATRIX_ELEMENTS:
            raise ValueError(f"{name} must be an integer in 1..{_MAX_MATRIX_ELEMENTS}")
        shape.append(int(value))
    values = _filestorage_numbers(data, "data")
    if values.size != shape[0] * shape[1]:
        raise ValueError(f"data holds {values.size} values for {shape[0]} x {shape[1]}")
    return values.reshape(shape)


def _filestorage_numbers(node: cv2.FileNode, what: str) -> np.ndarray:
    if not node.isSeq():
        raise ValueError(f"{what} is not a sequence")
    n = node.size()
    if n > _MAX_MATRIX_ELEMENTS:
        raise ValueError(f"{what} holds {n} values; no calibration entry has more than {_MAX_MATRIX_ELEMENTS}")
    items = [node.at(i) for i in range(n)]
    if not all(item.isReal() or item.isInt() for item in items):
        raise ValueError(f"{what} holds something other than numbers")
    return np.array([_filestorage_real(item) for item in items], dtype=np.float64)


def _filestorage_real(node: cv2.FileNode) -> float:
    value = node.real()
    if node.isInt() and abs(value) >= _MAX_EXACT_INT:  # beyond int64 the parser has clamped it to +-2**63
        raise ValueError(f"integer {value:.4g} is too large for a calibration value")
    return value


# OpenCV's parse errors end in "...in function '<file>(<line>): <what>'"; the rest (its source file and line, error
# code, parser function) means nothing to whoever wrote the calibration.
_CV_PARSE_ERROR = re.compile(r"\((\d+)\): ([^\n']+)'?\s*$")


def _parse_error(e: BaseException) -> str:
    """OpenCV's parse error as the line of the file and what is wrong there."""
    found = _CV_PARSE_ERROR.search(str(e.__cause__ or e).strip())
    if found is None:
        return "OpenCV cannot parse it"
    return f"line {found.group(1)}: {found.group(2).strip().rstrip('.')}"


def _cv_reason(e: BaseException) -> str:
    """Why an entry cannot be read: our own check's words, or OpenCV's without its source file and function."""
    if isinstance(e, UnicodeDecodeError):
        return "not UTF-8 text"
    return _parse_error(e) if isinstance(e, (cv2.error, SystemError)) else str(e)


def _from_values(values: dict[str, Any], path: Path) -> StereoCalibration:
    arrays: dict[str, np.ndarray] = {}
    for name, spellings in _KEY_SPELLINGS.items():
        present = [k for k in spellings if values.get(k) is not None]
        if not present:
            raise CalibrationError(f"missing key {' or '.join(spellings)}", path)
        for key in present:
            if not isinstance(values[key], np.ndarray):
                raise CalibrationError(f"{key} is not a matrix", path)
        _refuse_disagreeing_spellings(values, present, path)
        arrays[name] = values[present[0]]
    calibration = StereoCalibration(**arrays, source=str(path))
    size = _image_size(values, calibration.K1, path)
    return calibration if size is None else dataclasses.replace(calibration, image_size=size)


def _refuse_disagreeing_spellings(values: dict[str, Any], keys: list[str], path: Path) -> None:
    """K1 and M1 (or K2 and M2) both given must be the same matrix; otherwise which camera is meant is a guess."""
    first = values[keys[0]]
    for key in keys[1:]:
        other = values[key]
        if other.shape != first.shape or not np.array_equal(other, first, equal_nan=True):
            raise CalibrationError(f"{keys[0]} and {key} both given and they differ; keep one of them", path)


def _image_size(values: dict[str, Any], K1: np.ndarray, path: Path) -> tuple[int, int] | None:
    """(width, height) from explicit width/height keys, or from a 2-vector ``image_size``.

    A 2-vector is ambiguous: the SCARED toolkit writes (rows, cols), other tools (width, height). We take the
    order that puts the left principal point nearer the image centre, which is right for any sane camera.
    """
    for wk, hk in (_SIZE_KEYS[0:2], _SIZE_KEYS[2:4]):
        if values.get(wk) is not None and values.get(hk) is not None:
            w, h = values[wk], values[hk]
            # bool is an int in Python; a string would be read by float() too: neither is a size.
            if not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in (w, h)):
                raise CalibrationError(f"{wk}/{hk} must be numbers, got {w!r} and {h!r}", path)
            return positive_size(float(w), float(h), path)
    raw = values.get("image_size", values.get("imageSize"))
    if raw is None:
        return None
    try:
        v = np.asarray(raw, dtype=np.float64).ravel()
    except (TypeError, ValueError):
        raise CalibrationError("image_size is not numeric", path) from None
    if v.size != 2:
        raise CalibrationError(f"image_size must hold 2 values, got {v.size}", path)
    cx, cy = K1[0, 2], K1[1, 2]
    a, b = float(v[0]), float(v[1])
    as_wh = abs(cx - a / 2) + abs(cy - b / 2)
    as_hw = abs(cx - b / 2) + abs(cy - a / 2)
    return positive_size(a, b, path) if as_wh <= as_hw else positive_size(b, a, path)


def positive_size(w: float, h: float, path: Path) -> tuple[int, int]:
    if not (math.isfinite(w) and math.isfinite(h)) or w < 1 or h < 1 or w != int(w) or h != int(h):
        raise CalibrationError(f"image size must be two positive integers, got {w} x {h}", path)
    if max(w, h) > _MAX_IMAGE_SIDE:
        raise CalibrationError(f"image size {w:.0f} x {h:.0f} has a side over {_MAX_IMAGE_SIDE} px", path)
    return int(w), int(h)


# Middlebury 2014 calib.txt: key=value lines. The ones depth needs; ndisp, isint, vmin, vmax, dyavg and dymax
# describe the ground truth and are not read.
_MIDDLEBURY_KEYS = ("cam0", "cam1", "doffs", "baseline", "width", "height")
# Middlebury writes its values to 3 decimals: the two cameras of a rectified pair share f and cy, and doffs is
# cx1 - cx0, to within that rounding.
_MIDDLEBURY_TOL_PX = 0.01
_MIDDLEBURY_PRINCIPAL_REACH = 10  # image sizes


def read_middlebury(text: str, path: Path) -> dict[str, tuple[str, int]]:
    """key -> (value text, line number) of a ``key=value`` file; a line of another form is refused."""
    values: dict[str, tuple[str, int]] = {}
    for number, line in enumerate(text.splitlines(), start=1):
        if not line.strip():
            continue
        key, sep, value = line.partition("=")
        key = key.strip()
        if not sep or not key:
            raise CalibrationError(f"line {number} is not key=value (a Middlebury calib.txt holds cam0=[...], "
                                   "cam1=[...], doffs=, baseline=, width=, height=)", path)
        if key in values:
            raise CalibrationError(f"key {key!r} appears twice (lines {values[key][1]} and {number})", path)
        values[key] = (value.strip(), number)
    missing = [k for k in _MIDDLEBURY_KEYS if k not in values]
    if missing:
        raise CalibrationError(f"not a Middlebury calib.txt: missing {', '.join(missing)}", path)
    return values


def _middlebury_number(values: dict[str, tuple[str, int]], key: str, path: Path) -> float:
    text, number = values[key]
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not math.isfinite(value):
        raise CalibrationError(f"line {number}: {key} must be a finite number, got {text!r}", path)
    return value


def _middlebury_camera(values: dict[str, tuple[str, int]], key: str, path: Path) -> np.ndarray:
    """``[f 0 cx; 0 f cy; 0 0 1]`` as a 3 x 3 float64 matrix."""
    text, number = values[key]
    body = text[1:-1] if text.startswith("[") and text.endswith("]") else None
    try:
        rows = [[float(v) for v in row.split()] for row in body.split(";")] if body is not None else []
        K = np.array(rows, dtype=np.float64)
    except ValueError:
        K = np.zeros(0)
    if K.shape != (3, 3) or not np.all(np.isfinite(K)) or not np.allclose(K[2], (0.0, 0.0, 1.0)):
        raise CalibrationError(f"line {number}: {key} must be a camera matrix [f 0 cx; 0 f cy; 0 0 1], got "
                               f"{text[:60]!r}", path)
    # The format has one focal length and no skew: anything else is not the rectified camera it describes.
    if K[0, 1] != 0 or K[1, 0] != 0:
        raise CalibrationError(f"line {number}: {key} has skew or shear ({K[0, 1]:g}, {K[1, 0]:g}); a rectified "
                               "camera is [f 0 cx; 0 f cy; 0 0 1]", path)
    if abs(K[0, 0] - K[1, 1]) > _MIDDLEBURY_TOL_PX:
        raise CalibrationError(f"line {number}: {key} has fx {K[0, 0]:g} and fy {K[1, 1]:g}; the format has one "
                               "focal length f", path)
    problem = range_problem("focal length", K[0, 0], FOCAL_RANGE_PX, "px")
    if problem is not None:
        raise CalibrationError(f"line {number}: {key}: {problem}", path)
    return K


def rectified_from_middlebury(values: dict[str, tuple[str, int]], path: Path) -> RectifiedCalibration:
    K0, K1 = (_middlebury_camera(values, key, path) for key in ("cam0", "cam1"))
    doffs, baseline = (_middlebury_number(values, key, path) for key in ("doffs", "baseline"))
    width, height = (_middlebury_number(values, key, path) for key in ("width", "height"))
    size = positive_size(width, height, path)
    if abs(K0[0, 0] - K1[0, 0]) > _MIDDLEBURY_TOL_PX or abs(K0[1, 2] - K1[1, 2]) > _MIDDLEBURY_TOL_PX:
        raise CalibrationError(
            f"cam0 and cam1 differ in focal length ({K0[0, 0]:g}, {K1[0, 0]:g}) or cy ({K0[1, 2]:g}, "
            f"{K1[1, 2]:g}): not a rectified pair", path)
    for key, K in (("cam0", K0), ("cam1", K1)):
        # Rectification can move a principal point off the image, but not by ten times the image's own size.
        w, h = size
        reach = _MIDDLEBURY_PRINCIPAL_REACH * max(w, h)
        if not (abs(K[0, 2]) <= reach and abs(K[1, 2]) <= reach):
            raise CalibrationError(f"{key}'s principal point ({K[0, 2]:g}, {K[1, 2]:g}) lies far outside the "
                                   f"{w}x{h} image", path)
    if abs((K1[0, 2] - K0[0, 2]) - doffs) > _MIDDLEBURY_TOL_PX:
        raise CalibrationError(
            f"doffs {doffs:g} is not cam1's cx minus cam0's ({K1[0, 2]:g} - {K0[0, 2]:g} = "
            f"{K1[0, 2] - K0[0, 2]:g}): the file is inconsistent", path)
    return RectifiedCalibration(
        focal_px=float(K0[0, 0]), baseline_mm=baseline, doffs_px=doffs, cx=float(K0[0, 2]), cy=float(K0[1, 2]),
        image_size=size, source=str(path),
    )


def _validate(c: StereoCalibration) -> None:
    where = c.source
    for name in ("K1", "D1", "K2", "D2", "R", "T"):
        if not np.all(np.isfinite(getattr(c, name))):
            raise CalibrationError(f"{name} holds non-finite values", where)
    for name in ("D1", "D2"):
        n = getattr(c, name).size
        if n not in (4, 5, 8, 12, 14):
            raise CalibrationError(f"{name} must hold 4, 5, 8, 12 or 14 coefficients, got {n}", where)
    for name in ("K1", "K2"):
        K = getattr(c, name)
        if K.shape != (3, 3):
            raise CalibrationError(f"{name} must be 3x3, got shape {K.shape}", where)
        if K[0, 0] <= 0 or K[1, 1] <= 0:
            raise CalibrationError(f"{name} focal lengths must be positive, got fx={K[0, 0]:g} fy={K[1, 1]:g}", where)
        for axis, f in (("fx", K[0, 0]), ("fy", K[1, 1])):
            problem = range_problem("focal length", f, FOCAL_RANGE_PX, "px")
            if problem is not None:
                raise CalibrationError(f"{name} {axis}: {problem}", where)
        if not np.allclose(K[2], (0.0, 0.0, 1.0)):
            raise CalibrationError(f"{name} last row must be 0 0 1", where)
    R = c.R
    if R.shape != (3, 3):
        raise CalibrationError(f"R must be 3x3, got shape {R.shape}", where)
    if np.abs(R @ R.T - np.eye(3)).max() > _ROTATION_TOL or abs(np.linalg.det(R) - 1.0) > _ROTATION_TOL:
        raise CalibrationError("R is not a rotation matrix (must be orthonormal with determinant +1)", where)
    angle = math.degrees(math.acos(max(-1.0, min(1.0, (float(np.trace(R)) - 1.0) / 2.0))))
    if angle > MAX_ROTATION_DEG:
        raise CalibrationError(
            f"R turns the right camera {angle:.0f} degrees from the left one (at most {MAX_ROTATION_DEG:g} for a "
            "stereo pair): R is transposed, inverted or not this rig's",
            where,
        )
    if c.T.size != 3:
        raise CalibrationError(f"T must hold 3 values, got shape {c.T.shape}", where)
    baseline = math.hypot(*(float(v) for v in c.T.ravel()))  # hypot: no overflow for T = [-1e300, 0, 0]
    if baseline == 0.0:
        raise CalibrationError("baseline |T| is zero", where)
    lo, hi = BASELINE_RANGE_MM
    if baseline < lo:
        raise CalibrationError(
            f"baseline |T| = {baseline:.4g} is implausibly short for millimetres (at least {lo:g} mm); "
            "T looks like metres (multiply by 1000)",
            where,
        )
    if baseline > hi:
        raise CalibrationError(
            f"baseline |T| = {baseline:.4g} mm is longer than any stereo camera's (at most {hi:g} mm); "
            "T is in another unit or corrupt",
            where,
        )
