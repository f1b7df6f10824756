"""Other tools' calibration files, read into the SDK's two kinds (a text format is told by its content or name).

- **OpenCV's Q matrix alone** (4 rows of 4 numbers, e.g. Middlebury's ``Q.dat``; or a ``Q`` key in YAML/JSON, or
  the SCARED toolkit's ``reprojection-matrix``): a rectified pair, ``RectifiedCalibration``. Q's unit is its
  baseline's (1 / Q[3, 2]); the SDK's is mm, and a baseline under 1 is refused as metres (no stereo endoscope is
  narrower than 1 mm, and the rigs Q files commonly come from, cars and benches, are 0.05-0.6 m wide).
- **KITTI's** ``calib_cam_to_cam.txt`` (or a file holding only its ``P_rect_02`` / ``P_rect_03``; KITTI odometry's
  ``P2`` / ``P3``): the rectified colour cameras 2 (left) and 3 (right), in metres by KITTI's definition.
- **Hamlyn** (as scikit-surgery ships it): ``calib.left.intrinsic.txt``, ``calib.right.intrinsic.txt`` (3 x 3),
  ``calib.left.distortion.txt``, ``calib.right.distortion.txt`` and ``calib.l2r.4x4`` (left-to-right pose, mm):
  a calibration to rectify with, ``StereoCalibration``. Any of the five files, or their folder, names the set.
- Middlebury's ``calib.txt`` (``key=value`` lines) is read by :mod:`calibration`.
"""
from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from .calibration import (
    RectifiedCalibration, StereoCalibration, doffs_problem, geometry_problem, positive_size, read_middlebury,
    read_text, rectified_from_middlebury,
)
from .errors import CalibrationError

READ_FORMATS = ("SCARED/OpenCV YAML, XML or JSON, Middlebury calib.txt, an OpenCV Q matrix (4 rows of 4 numbers), "
                "KITTI calib_cam_to_cam.txt, Hamlyn calib.*.txt")
# Written to 6-7 significant digits: the structural zeros and ones of Q and P must hold to that.
_TOL = 1e-6
# A Q whose baseline is under this is in metres (see the module docstring).
MIN_Q_BASELINE = 1.0
_METRES_TO_MM = 1000.0
_KITTI_PAIRS = (("P_rect_02", "P_rect_03", "S_rect_02"), ("P2", "P3", None))
_KITTI_KEY = re.compile(r"^\s*([A-Za-z_][A-Za-z0-9_]*)\s*:(.*)$")
_HAMLYN = re.compile(r"^(?P<prefix>.*?)(?:(?:left|right)\.(?:intrinsic|distortion)\.txt|l2r\.4x4)$")
_HAMLYN_PARTS = ("left.intrinsic.txt", "right.intrinsic.txt", "left.distortion.txt", "right.distortion.txt",
                 "l2r.4x4")


def read_text_calibration(path: Path, text: str) -> StereoCalibration | RectifiedCalibration:
    """A calibration in one of the text formats, told apart by the file's name (Hamlyn) or its content."""
    hamlyn = _HAMLYN.match(path.name)
    if hamlyn is not None:
        return read_hamlyn(path.parent, hamlyn.group("prefix"))
    keys = {m.group(1) for m in map(_KITTI_KEY.match, text.splitlines()) if m is not None}
    if keys & {left for left, _, _ in _KITTI_PAIRS}:
        return read_kitti(text, path)
    if "=" in text:
        return rectified_from_middlebury(read_middlebury(text, path), path)
    numbers = _numbers(text)
    if numbers is None:
        raise CalibrationError(f"not a calibration format rresm-infer reads ({READ_FORMATS})", path)
    if numbers.size != 16:
        raise CalibrationError(f"holds {numbers.size} numbers; an OpenCV Q matrix alone is 4 rows of 4 (other "
                               f"formats read: {READ_FORMATS})", path)
    return rectified_from_q(numbers.reshape(4, 4), path)


def read_folder(folder: Path) -> StereoCalibration:
    """The calibration a folder holds: Hamlyn's five files."""
    found = sorted(folder.glob("*left.intrinsic.txt"))
    if len(found) != 1:
        what = "no" if not found else f"{len(found)} sets of"
        raise CalibrationError(f"is a folder with {what} Hamlyn calibration files (*left.intrinsic.txt); give the "
                               "calibration file itself", folder)
    return read_hamlyn(folder, found[0].name[: -len(_HAMLYN_PARTS[0])])


def rectified_from_q(Q: np.ndarray, path: Path, name: str = "Q") -> RectifiedCalibration:
    """OpenCV's reprojection matrix [[1 0 0 -cx] [0 1 0 -cy] [0 0 0 f] [0 0 1/B doffs/B]] as a rectified pair."""
    Q = np.asarray(Q, dtype=np.float64)
    if Q.shape != (4, 4) or not np.all(np.isfinite(Q)):
        raise CalibrationError(f"{name} must be a 4 x 4 matrix of finite numbers, got shape {Q.shape}", path)
    pattern = np.array([[1, 0, 0, np.nan], [0, 1, 0, np.nan], [0, 0, 0, np.nan], [0, 0, np.nan, np.nan]])
    fixed = ~np.isnan(pattern)
    if np.abs(Q[fixed] - pattern[fixed]).max() > _TOL:
        raise CalibrationError(f"{name} is not the reprojection matrix of a rectified pair (OpenCV's "
                               "[1 0 0 -cx; 0 1 0 -cy; 0 0 0 f; 0 0 1/B doffs/B])", path)
    focal, inverse_baseline = Q[2, 3], Q[3, 2]
    if inverse_baseline <= 0:
        raise CalibrationError(f"{name}[3,2] = {inverse_baseline:g} gives no positive baseline: the Q of a "
                               "right-to-left or vertical pair; rresm-infer takes the left view's, disparity = "
                               "x_left - x_right", path)
    baseline, doffs = 1.0 / inverse_baseline, Q[3, 3] / inverse_baseline  # doffs in px, whatever B's unit
    if baseline < MIN_Q_BASELINE:
        given = f"--focal-px {focal:g} --baseline-mm {baseline * _METRES_TO_MM:.6g}"
        raise CalibrationError(
            f"{name} gives a baseline of {baseline:.4g} (1/{name}[3,2]), under {MIN_Q_BASELINE:g}: it is in metres, "
            f"and depth is in mm; divide its last row by 1000 (or give {given}"
            f"{f' --doffs-px {doffs:g}' if doffs else ''})", path)
    problem = geometry_problem(focal, baseline) or doffs_problem(doffs)
    if problem is not None:
        raise CalibrationError(f"{name}: {problem}", path)
    return RectifiedCalibration(focal_px=float(focal), baseline_mm=float(baseline), doffs_px=float(doffs),
                                cx=float(-Q[0, 3]), cy=float(-Q[1, 3]), source=str(path))


def read_kitti(text: str, path: Path) -> RectifiedCalibration:
    """KITTI's rectified projection matrices of cameras 2 and 3: P = K_rect [I | t], t in metres."""
    entries: dict[str, list[str]] = {}
    key = None
    for line in text.splitlines():
        match = _KITTI_KEY.match(line)
        if match is not None:
            key = match.group(1)
            if key in entries:
                raise CalibrationError(f"key {key!r} appears twice; which one is meant is ambiguous", path)
            entries[key] = match.group(2).split()
        elif key is not None:
            entries[key] += line.split()  # the matrix may go on over the next lines
    left_key, right_key, size_key = next(p for p in _KITTI_PAIRS if p[0] in entries)
    if right_key not in entries:
        raise CalibrationError(f"has {left_key} but no {right_key} (KITTI's right colour camera)", path)
    P2, P3 = (_kitti_projection(entries[k], k, path) for k in (left_key, right_key))
    focal = P2[0, 0]
    if max(abs(P3[0, 0] - focal), abs(P2[1, 2] - P3[1, 2])) > _TOL * max(1.0, focal):
        raise CalibrationError(f"{left_key} and {right_key} differ in focal length or cy: not a rectified pair",
                               path)
    baseline_mm = (P2[0, 3] - P3[0, 3]) / focal * _METRES_TO_MM
    if baseline_mm <= 0:
        raise CalibrationError(f"{right_key} is not to the right of {left_key} (baseline {baseline_mm:g} mm)", path)
    problem = geometry_problem(focal, baseline_mm)
    if problem is not None:
        raise CalibrationError(problem, path)
    size = None
    if size_key is not None and size_key in entries:
        w, h = _kitti_numbers(entries[size_key], size_key, 2, path)
        size = positive_size(w, h, path)
    return RectifiedCalibration(focal_px=float(focal), baseline_mm=float(baseline_mm),
                                doffs_px=float(P3[0, 2] - P2[0, 2]), cx=float(P2[0, 2]), cy=float(P2[1, 2]),
                                image_size=size, source=str(path))


def _kitti_projection(tokens: list[str], key: str, path: Path) -> np.ndarray:
    P = _kitti_numbers(tokens, key, 12, path).reshape(3, 4)
    if max(abs(P[0, 1]), abs(P[1, 0]), abs(P[2, 0]), abs(P[2, 1]), abs(P[2, 2] - 1)) > _TOL or \
            abs(P[0, 0] - P[1, 1]) > _TOL * max(1.0, abs(P[0, 0])):
        raise CalibrationError(f"{key} is not a rectified camera's projection [f 0 cx tx; 0 f cy ty; 0 0 1 tz]",
                               path)
    return P


def _kitti_numbers(tokens: list[str], key: str, count: int, path: Path) -> np.ndarray:
    numbers = _numbers(" ".join(tokens))
    if numbers is None or numbers.size != count:
        raise CalibrationError(f"{key} must hold {count} numbers, got {' '.join(tokens)[:60]!r}", path)
    return numbers


def read_hamlyn(folder: Path, prefix: str) -> StereoCalibration:
    """Hamlyn's five files (``<prefix>left.intrinsic.txt`` ...) as one stereo calibration; l2r maps left-camera
    coordinates to right-camera ones (OpenCV's R, T), translation in mm."""
    paths = [folder / f"{prefix}{part}" for part in _HAMLYN_PARTS]
    missing = [p.name for p in paths if not p.is_file()]
    if missing:
        raise CalibrationError(f"a Hamlyn calibration is five files; {', '.join(missing)} missing beside it",
                               paths[0] if paths[0].is_file() else folder)
    arrays = []
    for p, side in zip(paths, (3, 3, None, None, 4)):
        numbers = _numbers(read_text(p))
        if numbers is None:
            raise CalibrationError("holds something other than numbers", p)
        if side is not None and numbers.size != side * side:
            raise CalibrationError(f"holds {numbers.size} numbers; it is a {side} x {side} matrix", p)
        arrays.append(numbers)
    K1, K2, D1, D2, pose = arrays
    pose = pose.reshape(4, 4)
    if np.abs(pose[3] - (0, 0, 0, 1)).max() > _TOL:
        raise CalibrationError("last row must be 0 0 0 1 (a rigid transform)", paths[4])
    return StereoCalibration(K1=K1.reshape(3, 3), D1=D1, K2=K2.reshape(3, 3), D2=D2, R=pose[:3, :3], T=pose[:3, 3],
                             source=str(paths[4]))


def _numbers(text: str) -> np.ndarray | None:
    """Every whitespace-separated token as a float64, or None when one is not a number."""
    try:
        return np.array([float(token) for token in text.split()], dtype=np.float64)
    except ValueError:
        return None
