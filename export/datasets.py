"""Training and validation data for RRESM as torch Datasets.

Every item is a dict of tensors: ``left``, ``right`` float32 [3, H, W] RGB in [0, 1]; ``disparity`` float32 [H, W]
px of the left view, 0 where unknown; ``occlusion`` bool [H, W], True where the left pixel is not seen by the right
camera, False where unknown. Sources:

- :class:`SyntheticStereoDataset`: rendered on the fly by :mod:`export.synthetic`, exact ground truth.
- :class:`FolderStereoDataset`: the plain layout ``left/ right/ disparity/`` (+ optional ``occlusion/``,
  ``disparity_right/``), which ``python -m export.synthetic`` writes.
- :class:`SERVCTDataset`: SERV-CT (rectified pairs, CT reference disparity, colour-coded occlusion).
- :class:`SCAREDKeyframeDataset`: SCARED keyframes, rectified here, disparity projected from the keyframe's 3-D
  points (:func:`scared_disparity`).
- :class:`SCAREDVideoDataset`: the frames of SCARED's stacked ``rgb.mp4``, with per-frame 3-D points when they have
  been extracted to a folder of TIFFs, otherwise without ground truth (disparity all 0).

:func:`build_dataset` turns a spec string such as ``"synthetic:20000,folder:/data/x,scared:/data/scared"`` into the
mix the training command uses.
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Protocol

import cv2
import numpy as np
import torch
from torch.utils.data import ConcatDataset, Dataset

from rresm_infer.errors import CalibrationError, ImageError
from rresm_infer.formats import IMAGE_SUFFIXES, DISPARITY_SUFFIXES, list_folder_pairs, read_disparity

from .augment import Augmentation, StereoSample, centre_crop
from .synthetic import LOOKS, render_pair

# Synthetic validation scenes come from this seed offset, disjoint from the training scenes of any small seed.
VALIDATION_SEED_OFFSET = 1_000_003
# The endoscopic, sutured and crowded looks draw their scenes from other seeds, so a mix of looks is a mix of scenes
# too.
LOOK_SEED_OFFSETS = {"synthetic": 0, "endoscopic": 2_000_029, "sutured": 3_000_017, "crowded": 4_000_037}
DEFAULT_SYNTHETIC_SIZE = (256, 512)


def to_item(sample: StereoSample) -> dict[str, torch.Tensor]:
    """The tensor dict of a sample (the four keys every dataset here yields)."""
    return {
        "left": torch.from_numpy(np.ascontiguousarray(sample.left.transpose(2, 0, 1), dtype=np.float32)),
        "right": torch.from_numpy(np.ascontiguousarray(sample.right.transpose(2, 0, 1), dtype=np.float32)),
        "disparity": torch.from_numpy(np.ascontiguousarray(sample.disparity, dtype=np.float32)),
        "occlusion": torch.from_numpy(np.ascontiguousarray(sample.occlusion, dtype=bool)),
    }


def read_rgb(path: str | Path) -> np.ndarray:
    """An 8- or 16-bit image file -> HxWx3 float32 RGB in [0, 1] (grey is repeated, alpha dropped)."""
    raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if raw is None:
        raise ImageError("not a readable image", path)
    return _bgr_to_rgb_float(raw, path)


def _bgr_to_rgb_float(raw: np.ndarray, path: str | Path | None = None) -> np.ndarray:
    if raw.dtype not in (np.uint8, np.uint16):
        raise ImageError(f"expected an 8- or 16-bit image, got {raw.dtype}", path)
    scale = np.float32(1.0 / np.iinfo(raw.dtype).max)
    if raw.ndim == 2:
        raw = cv2.cvtColor(raw, cv2.COLOR_GRAY2BGR)
    elif raw.shape[2] == 4:
        raw = cv2.cvtColor(raw, cv2.COLOR_BGRA2BGR)
    return cv2.cvtColor(raw, cv2.COLOR_BGR2RGB).astype(np.float32) * scale


def _known_or_zero(values: np.ndarray) -> np.ndarray:
    """float32 map with NaN, inf and negative values (the file formats' 'unknown') set to 0."""
    out = np.nan_to_num(np.asarray(values, dtype=np.float32), nan=0.0, posinf=0.0, neginf=0.0)
    out[out < 0] = 0.0
    return out


def _check_shapes(sample: StereoSample, where: str | Path) -> StereoSample:
    shapes = {a.shape[:2] for a in (sample.left, sample.right, sample.disparity, sample.occlusion,
                                    sample.disparity_right, sample.occlusion_right) if a is not None}
    if len(shapes) != 1:
        raise ImageError(f"the images and maps of one sample differ in size: {sorted(shapes)}", where)
    return sample


class StereoDataset(Dataset):
    """Base of the sources: ``sample(i)`` gives the numpy :class:`StereoSample`, ``dataset[i]`` its tensors."""

    def __len__(self) -> int:
        raise NotImplementedError

    def sample(self, index: int) -> StereoSample:
        raise NotImplementedError

    def __getitem__(self, index: int) -> dict[str, torch.Tensor]:
        if not 0 <= index < len(self):
            raise IndexError(f"index {index} out of range for {len(self)} items")
        return to_item(self.sample(index))


class SyntheticStereoDataset(StereoDataset):
    """``length`` synthetic pairs of ``height`` x ``width`` px; item i is a function of (seed, i) only.

    The focal length of item i is drawn log-uniformly from ``focal_range`` (px): the same scenes seen at other
    scales, as from endoscopes of other resolutions or after downsampling. ``render_options`` go to
    :func:`export.synthetic.render_pair` (``baseline_mm``, ``depth_range_mm``, ``max_instruments``, ``clean``,
    ``look``).
    """

    def __init__(self, length: int, seed: int, height: int, width: int,
                 focal_range: tuple[float, float] = (517.5, 1035.0), **render_options: Any) -> None:
        if length < 1:
            raise ValueError("a synthetic dataset needs at least one item")
        self.length, self.seed = int(length), int(seed)
        self.height, self.width = int(height), int(width)
        self.focal_range = (float(focal_range[0]), float(focal_range[1]))
        self.render_options = render_options

    def __len__(self) -> int:
        return self.length

    def scene(self, index: int) -> tuple[int, float]:
        """(scene seed, focal px) of item ``index``."""
        rng = np.random.default_rng([self.seed, index])
        scene_seed = int(rng.integers(0, 2 ** 62))
        lo, hi = self.focal_range
        return scene_seed, math.exp(rng.uniform(math.log(lo), math.log(hi)))

    def sample(self, index: int) -> StereoSample:
        scene_seed, focal = self.scene(index)
        pair = render_pair(scene_seed, self.height, self.width, focal, **self.render_options)
        scale = np.float32(1.0 / 255.0)
        return StereoSample(pair.left.astype(np.float32) * scale, pair.right.astype(np.float32) * scale,
                            pair.disparity_left, pair.occlusion_left, disparity_right=pair.disparity_right)


def _by_stem(folder: Path, suffixes: tuple[str, ...]) -> dict[str, Path]:
    if not folder.is_dir():
        return {}
    return {p.stem: p for p in sorted(folder.iterdir()) if p.suffix.lower() in suffixes}


def _read_mask(path: Path) -> np.ndarray:
    raw = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if raw is None:
        raise ImageError("not a readable mask image", path)
    return raw > 127


class FolderStereoDataset(StereoDataset):
    """The plain layout: ``left/``, ``right/``, optional ``disparity/`` (uint16 PNG x256, PFM, NPY, TIFF; a pair
    without one has no ground truth), optional ``occlusion/`` (8-bit, 255 = occluded) and ``disparity_right/``."""

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root)
        self.pairs = list_folder_pairs(self.root)
        self.occlusions = _by_stem(self.root / "occlusion", IMAGE_SUFFIXES)
        self.right_disparities = _by_stem(self.root / "disparity_right", DISPARITY_SUFFIXES)

    def __len__(self) -> int:
        return len(self.pairs)

    def sample(self, index: int) -> StereoSample:
        left_path, right_path, disp_path = self.pairs[index]
        stem = left_path.stem
        left, right = read_rgb(left_path), read_rgb(right_path)
        shape = left.shape[:2]
        disparity = _known_or_zero(read_disparity(disp_path)) if disp_path else np.zeros(shape, np.float32)
        occ_path, right_disp_path = self.occlusions.get(stem), self.right_disparities.get(stem)
        occlusion = _read_mask(occ_path) if occ_path else np.zeros(shape, bool)
        disparity_right = _known_or_zero(read_disparity(right_disp_path)) if right_disp_path else None
        return _check_shapes(StereoSample(left, right, disparity, occlusion, disparity_right), left_path)


# SERV-CT's occlusion images (BGR as OpenCV reads them): blue = no reference surface, yellow = outside the other
# image, red = hidden in the other view, green = hidden in this view. The last three are all "not seen by both".
_SERVCT_NO_REFERENCE = (255, 0, 0)
_SERVCT_OCCLUDED = ((0, 255, 255), (0, 0, 255), (0, 255, 0))


@dataclass(frozen=True)
class SERVCTLayout:
    """Folder names of a SERV-CT release (defaults: the public release); change them for a reorganised copy."""

    experiments: tuple[str, ...] = ("Experiment_1", "Experiment_2")
    reference: str = "Ground_truth_CT"  # or Ground_truth_RGB (Experiment_2 only)
    left: str = "Left_rectified"
    right: str = "Right_rectified"
    disparity: tuple[str, ...] = ("Disparity", "DisparityL")  # the first that exists
    occlusion: str = "OcclusionL"
    occlusion_right: str = "OcclusionR"
    depth_right: str = "DepthR"
    calibration: str = "Rectified_calibration"


def parse_servct_occlusion(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """(has reference, occluded) boolean maps of a SERV-CT colour-coded occlusion image."""
    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if bgr is None:
        raise ImageError("not a readable occlusion image", path)
    no_reference = np.all(bgr == _SERVCT_NO_REFERENCE, axis=-1)
    occluded = np.zeros(bgr.shape[:2], bool)
    for colour in _SERVCT_OCCLUDED:
        occluded |= np.all(bgr == colour, axis=-1)
    return ~no_reference, occluded


def _json_matrix(doc: dict[str, Any], key: str, path: Path) -> np.ndarray:
    """Matrix ``key`` (any case) of a JSON calibration: nested lists or an OpenCV {"rows", "cols", "data"} object."""
    value = next((v for k, v in doc.items() if k.lower() == key.lower()), None)
    if isinstance(value, dict) and "data" in value:
        rows, cols = int(value.get("rows", 1)), int(value.get("cols", len(value["data"])))
        value = np.asarray(value["data"], dtype=np.float64).reshape(rows, cols)
    if value is None:
        raise CalibrationError(f"missing key {key}", path)
    try:
        return np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise CalibrationError(f"{key} is not a numeric matrix", path) from None


def rectified_focal_baseline(path: str | Path) -> tuple[float, float]:
    """(focal px, baseline mm) of a rectified pair from a JSON with its projection matrices P1 and P2."""
    path = Path(path)
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise CalibrationError(f"not a readable JSON calibration ({e})", path) from None
    p1, p2 = _json_matrix(doc, "P1", path).reshape(3, 4), _json_matrix(doc, "P2", path).reshape(3, 4)
    focal, baseline = float(p1[0, 0]), float(-p2[0, 3] / p2[0, 0])
    if not (focal > 0 and baseline > 0):
        raise CalibrationError(f"implausible rectified focal {focal:g} px or baseline {baseline:g} mm", path)
    return focal, baseline


class SERVCTDataset(StereoDataset):
    """SERV-CT: 720x576 rectified pairs with CT-derived disparity (uint16 PNG x256).

    Disparity is 0 where the occlusion image says there is no reference surface (blue); ``occlusion`` is True where
    it marks a pixel outside the right image (yellow) or hidden (red, green). Where the right depth (``DepthR``,
    mm x256) and the rectified calibration (P1, P2) are present, the right view's disparity f b / Z_right is
    provided too (it enables the swap-and-mirror augmentation).
    """

    def __init__(self, root: str | Path, layout: SERVCTLayout = SERVCTLayout()) -> None:
        self.root, self.layout = Path(root), layout
        self.items: list[tuple[Path, str]] = []  # (experiment folder, stem)
        for name in layout.experiments:
            experiment = self.root / name
            occlusion_dir = experiment / layout.reference / layout.occlusion
            if occlusion_dir.is_dir():
                self.items += [(experiment, stem) for stem in _by_stem(occlusion_dir, (".png",))]
        if not self.items:
            raise ImageError(f"no SERV-CT samples (expected {layout.experiments[0]}/{layout.reference}/"
                             f"{layout.occlusion}/*.png)", self.root)

    def __len__(self) -> int:
        return len(self.items)

    def _disparity_path(self, experiment: Path, stem: str) -> Path:
        for name in self.layout.disparity:
            path = experiment / self.layout.reference / name / f"{stem}.png"
            if path.is_file():
                return path
        raise ImageError(f"no disparity for sample {stem} (looked in {', '.join(self.layout.disparity)})", experiment)

    def _right_disparity(self, experiment: Path, stem: str) -> tuple[np.ndarray | None, np.ndarray | None]:
        lay = self.layout
        depth_path = experiment / lay.reference / lay.depth_right / f"{stem}.png"
        calib_path = experiment / lay.calibration / f"{stem}.json"
        if not depth_path.is_file() or not calib_path.is_file():
            return None, None
        focal, baseline = rectified_focal_baseline(calib_path)
        depth = _known_or_zero(read_disparity(depth_path))  # same storage as disparity: mm x256, 0 unknown
        disparity = np.where(depth > 0, focal * baseline / np.maximum(depth, 1e-6), 0.0).astype(np.float32)
        occ_path = experiment / lay.reference / lay.occlusion_right / f"{stem}.png"
        if not occ_path.is_file():
            return disparity, None
        has_ref, occluded = parse_servct_occlusion(occ_path)
        return np.where(has_ref, disparity, 0.0).astype(np.float32), occluded & has_ref

    def sample(self, index: int) -> StereoSample:
        experiment, stem = self.items[index]
        lay = self.layout
        left = read_rgb(experiment / lay.left / f"{stem}.png")
        right = read_rgb(experiment / lay.right / f"{stem}.png")
        disparity = _known_or_zero(read_disparity(self._disparity_path(experiment, stem)))
        has_ref, occluded = parse_servct_occlusion(experiment / lay.reference / lay.occlusion / f"{stem}.png")
        disparity_right, occlusion_right = self._right_disparity(experiment, stem)
        sample = StereoSample(left, right, np.where(has_ref, disparity, 0.0).astype(np.float32), occluded & has_ref,
                              disparity_right, occlusion_right)
        return _check_shapes(sample, experiment / lay.left / f"{stem}.png")


def scared_disparity(points: np.ndarray, R1: np.ndarray, P1: np.ndarray, P2: np.ndarray,
                     shape: tuple[int, int]) -> np.ndarray:
    """Rectified-left disparity (HxW float32, 0 = unknown) from SCARED 3-D points.

    ``points``: (..., 3) XYZ mm in the original left camera frame, NaN or all-zero where unknown. Each point is
    rotated into the rectified frame by R1 and projected with P1 and P2; its disparity x_P1 - x_P2 is written at
    the pixel round(x_P1, y_P1), and where several points land on one pixel the nearest (smallest Z) wins.
    """
    h, w = shape
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    pts = pts[np.isfinite(pts).all(axis=1) & (pts != 0).any(axis=1)]
    homogeneous = np.concatenate([pts @ np.asarray(R1, np.float64).T, np.ones((len(pts), 1))], axis=1)
    p1 = homogeneous @ np.asarray(P1, np.float64).T
    p2 = homogeneous @ np.asarray(P2, np.float64).T
    in_front = p1[:, 2] > 0
    p1, p2 = p1[in_front], p2[in_front]
    x1, y1, z = p1[:, 0] / p1[:, 2], p1[:, 1] / p1[:, 2], p1[:, 2]
    disparity = x1 - p2[:, 0] / p2[:, 2]
    col, row = np.rint(x1), np.rint(y1)
    inside = (col >= 0) & (col < w) & (row >= 0) & (row < h) & (disparity > 0)
    pixel = (row[inside] * w + col[inside]).astype(np.int64)
    z, disparity = z[inside], disparity[inside]
    order = np.lexsort((z, pixel))  # by pixel, nearest first within a pixel
    first = np.unique(pixel[order], return_index=True)[1]
    out = np.zeros(h * w, np.float32)
    out[pixel[order][first]] = disparity[order][first]
    return out.reshape(h, w)


def read_scared_points(path: str | Path) -> np.ndarray:
    """A SCARED 3-D image (HxWx3 float TIFF, X Y Z mm per pixel) -> float32 HxWx3 in X, Y, Z order."""
    raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if raw is None or raw.ndim != 3 or raw.shape[2] != 3 or raw.dtype.kind != "f":
        raise ImageError("expected an HxWx3 float TIFF of 3-D points", path)
    return np.ascontiguousarray(raw[..., ::-1], dtype=np.float32)  # OpenCV hands 3-sample images over as B, G, R


@dataclass(frozen=True)
class SCAREDLayout:
    """File names inside a SCARED keyframe folder (defaults: the SCARED release)."""

    left: str = "Left_Image.png"
    right: str = "Right_Image.png"
    calibration: str = "endoscope_calibration.yaml"
    left_points: str = "left_depth_map.tiff"
    video: str = "data/rgb.mp4"
    frame_points: str = "data/scene_points"  # extracted scene_points.tar.gz: one TIFF per frame, sorted by name


class _RectifierCache:
    """One StereoRectifier per (calibration file, image size, alpha), built on first use in each process."""

    def __init__(self, alpha: float) -> None:
        self.alpha = alpha
        self._cache: dict[tuple[Path, tuple[int, int]], Any] = {}

    def get(self, calibration: Path, size: tuple[int, int]):
        from rresm_infer.calibration import StereoCalibration
        from rresm_infer.rectification import StereoRectifier

        key = (calibration, size)
        if key not in self._cache:
            self._cache[key] = StereoRectifier(StereoCalibration.from_file(calibration), size, alpha=self.alpha)
        return self._cache[key]

    def __getstate__(self) -> dict[str, Any]:  # DataLoader workers rebuild their own maps
        return {"alpha": self.alpha, "_cache": {}}


def _scared_sample(rectifiers: _RectifierCache, calibration: Path, left_bgr: np.ndarray, right_bgr: np.ndarray,
                   points_path: Path | None, where: Path) -> StereoSample:
    """Rectify a raw SCARED pair and project its left 3-D points (if any) to rectified disparity."""
    h, w = left_bgr.shape[:2]
    rectifier = rectifiers.get(calibration, (w, h))
    left, right = rectifier.rectify(left_bgr, right_bgr)
    disparity = np.zeros((h, w), np.float32)
    if points_path is not None:
        points = read_scared_points(points_path)
        if points.shape[:2] != (h, w):
            raise ImageError(f"3-D points are {points.shape[1]}x{points.shape[0]}, the images {w}x{h}", points_path)
        disparity = scared_disparity(points, rectifier.R1, rectifier.P1, rectifier.P2, (h, w))
    # SCARED has no occlusion maps: unknown everywhere.
    sample = StereoSample(_bgr_to_rgb_float(left), _bgr_to_rgb_float(right), disparity, np.zeros((h, w), bool))
    return _check_shapes(sample, where)


def _keyframe_folders(root: Path, marker: str) -> list[Path]:
    """Folders at or below ``root`` that hold ``marker`` (a relative file path), sorted."""
    if (root / marker).is_file():
        return [root]
    return sorted({p.parents[len(Path(marker).parts) - 1] for p in root.rglob(Path(marker).name)
                   if p.as_posix().endswith(Path(marker).as_posix())})


class SCAREDKeyframeDataset(StereoDataset):
    """SCARED keyframes (``dataset_N/keyframe_M/``, or one keyframe folder): raw pairs rectified with the keyframe's
    calibration (``alpha`` as stereoRectify takes it: 0 keeps only valid pixels, -1 OpenCV's default), disparity
    from ``left_depth_map.tiff`` by :func:`scared_disparity`. Occlusion is unknown (all False)."""

    def __init__(self, root: str | Path, alpha: float = 0.0, layout: SCAREDLayout = SCAREDLayout()) -> None:
        self.root, self.layout = Path(root), layout
        self.keyframes = _keyframe_folders(self.root, layout.left)
        if not self.keyframes:
            raise ImageError(f"no SCARED keyframes (no {layout.left} found)", self.root)
        self._rectifiers = _RectifierCache(alpha)

    def __len__(self) -> int:
        return len(self.keyframes)

    def sample(self, index: int) -> StereoSample:
        kf, lay = self.keyframes[index], self.layout
        left, right = cv2.imread(str(kf / lay.left)), cv2.imread(str(kf / lay.right))
        if left is None or right is None:
            raise ImageError(f"unreadable {lay.left} or {lay.right}", kf)
        points = kf / lay.left_points
        return _scared_sample(self._rectifiers, kf / lay.calibration, left, right,
                              points if points.is_file() else None, kf)


def read_stacked_frame(video: str | Path, index: int) -> tuple[np.ndarray, np.ndarray]:
    """Frame ``index`` of a stacked stereo video (left view on top, right below) as two BGR uint8 images."""
    capture = cv2.VideoCapture(str(video))
    try:
        if not capture.isOpened():
            raise ImageError("not a readable video", video)
        capture.set(cv2.CAP_PROP_POS_FRAMES, index)
        ok, frame = capture.read()
    finally:
        capture.release()
    if not ok or frame is None:
        raise ImageError(f"could not read frame {index}", video)
    if frame.shape[0] % 2:
        raise ImageError(f"a stacked stereo frame needs an even height, got {frame.shape[0]}", video)
    half = frame.shape[0] // 2
    return frame[:half], frame[half:]


def _video_frame_count(video: Path) -> int:
    capture = cv2.VideoCapture(str(video))
    try:
        if not capture.isOpened():
            raise ImageError("not a readable video", video)
        return int(capture.get(cv2.CAP_PROP_FRAME_COUNT))
    finally:
        capture.release()


class SCAREDVideoDataset(StereoDataset):
    """The frames of SCARED keyframe videos (``data/rgb.mp4``, left on top of right), rectified like the keyframes.

    Ground truth comes from ``data/scene_points/`` when ``scene_points.tar.gz`` has been extracted there (one 3-D
    TIFF per frame, frame i = i-th file by name, 0 = unknown); without it a frame has no ground truth and its
    disparity is all 0 (such frames only serve unsupervised or qualitative use). Frames are decoded by seeking,
    which is slow for long videos: extract frames to the plain folder layout for heavy training.
    """

    def __init__(self, root: str | Path, alpha: float = 0.0, layout: SCAREDLayout = SCAREDLayout()) -> None:
        self.root, self.layout = Path(root), layout
        self.items: list[tuple[Path, int, Path | None]] = []  # (keyframe, frame, points file)
        for kf in _keyframe_folders(self.root, layout.video):
            points_dir = kf / layout.frame_points
            points = sorted(p for p in points_dir.iterdir() if p.suffix.lower() in (".tif", ".tiff")) \
                if points_dir.is_dir() else []
            for frame in range(_video_frame_count(kf / layout.video)):
                self.items.append((kf, frame, points[frame] if frame < len(points) else None))
        if not self.items:
            raise ImageError(f"no SCARED videos ({layout.video}) found", self.root)
        self._rectifiers = _RectifierCache(alpha)

    def __len__(self) -> int:
        return len(self.items)

    def sample(self, index: int) -> StereoSample:
        kf, frame, points = self.items[index]
        left, right = read_stacked_frame(kf / self.layout.video, frame)
        return _scared_sample(self._rectifiers, kf / self.layout.calibration, left, right, points,
                              kf / self.layout.video)


class SampleTransform(Protocol):
    def __call__(self, sample: StereoSample, rng: np.random.Generator) -> StereoSample: ...


@dataclass(frozen=True)
class CentreCrop:
    """Deterministic transform for validation: the central ``size`` window."""

    size: tuple[int, int]

    def __call__(self, sample: StereoSample, rng: np.random.Generator) -> StereoSample:
        return centre_crop(sample, self.size)


class Transformed(Dataset):
    """``source`` with ``transform`` applied to each sample, drawing from a Generator seeded by (seed, index) and,
    with ``fresh_each_call``, one number from torch's RNG: DataLoader reseeds that for every epoch and worker from
    its own generator, so training sees new augmentations each epoch and stays reproducible."""

    def __init__(self, source: StereoDataset, transform: SampleTransform, seed: int | tuple[int, ...],
                 fresh_each_call: bool = False) -> None:
        self.source, self.transform, self.fresh_each_call = source, transform, fresh_each_call
        self.seed = (seed,) if isinstance(seed, int) else tuple(seed)

    def __len__(self) -> int:
        return len(self.source)

    def __getitem__(self, index: int) -> dict[str, torch.Tensor]:
        if not 0 <= index < len(self):
            raise IndexError(f"index {index} out of range for {len(self)} items")
        entropy = [*self.seed, index]
        if self.fresh_each_call:
            entropy.append(int(torch.randint(0, 2 ** 31 - 1, (1,)).item()))
        return to_item(self.transform(self.source.sample(index), np.random.default_rng(entropy)))


def _make_source(kind: str, argument: str, crop: tuple[int, int] | None, seed: int) -> StereoDataset:
    look_name, _, role = kind.partition("-")
    if look_name in LOOK_SEED_OFFSETS and role in ("", "val"):
        size = crop or DEFAULT_SYNTHETIC_SIZE
        offset = (VALIDATION_SEED_OFFSET if role == "val" else 0) + LOOK_SEED_OFFSETS[look_name]
        look = LOOKS["textured" if look_name == "synthetic" else look_name]
        count, at, focal = argument.partition("@")
        if not at:
            return SyntheticStereoDataset(int(count), seed + offset, *size, look=look)
        lo, dash, hi = focal.partition("-")
        if not dash or not 0 < float(lo) <= float(hi):
            raise ValueError(f"synthetic focal range {focal!r} is not LO-HI px with 0 < LO <= HI")
        return SyntheticStereoDataset(int(count), seed + offset, *size, focal_range=(float(lo), float(hi)),
                                      look=look)
    factories: dict[str, Callable[[str], StereoDataset]] = {
        "folder": FolderStereoDataset, "servct": SERVCTDataset, "scared": SCAREDKeyframeDataset,
        "scared-video": SCAREDVideoDataset,
    }
    if kind not in factories:
        raise ValueError(f"unknown data source {kind!r}; expected synthetic, synthetic-val, endoscopic, "
                         f"endoscopic-val, sutured, sutured-val, crowded, crowded-val, {', '.join(factories)}")
    return factories[kind](argument)


def build_dataset(spec: str, crop: tuple[int, int] | None = None, seed: int = 0,
                  train: bool = True) -> Dataset:
    """The dataset a spec describes: comma-separated ``kind:argument`` parts, concatenated.

    Kinds: ``synthetic:N`` (N rendered pairs of the crop size, default 256x512; ``synthetic:N@LO-HI`` draws the
    focal length log-uniformly from LO..HI px instead of 517.5..1035, e.g. ``@130-1035`` for disparities from
    ~3 px), ``synthetic-val:N`` (the same from held-out seeds), ``endoscopic:N[@LO-HI]`` and ``endoscopic-val:N``
    (the same in :data:`export.synthetic.ENDOSCOPIC`'s look, from other scenes), ``sutured:N[@LO-HI]`` and
    ``sutured-val:N`` (:data:`export.synthetic.SUTURED`: the endoscopic look with suture threads, other scenes
    again), ``crowded:N[@LO-HI]`` and ``crowded-val:N`` (:data:`export.synthetic.CROWDED`: two to five instruments
    and up to three threads), ``folder:PATH``, ``servct:PATH``, ``scared:PATH``, ``scared-video:PATH``. A part may end
    in ``*K`` to repeat it K times, e.g. ``servct:/data/serv-ct*20`` to weigh a small real set up against a large
    synthetic one. With ``train`` each item is augmented (random ``crop``, flips, photometric), new every epoch;
    otherwise it is only centre-cropped to ``crop`` (if given). Paths must not contain commas.
    """
    parts: list[Dataset] = []
    for k, token in enumerate(t.strip() for t in spec.split(",") if t.strip()):
        kind, sep, argument = token.partition(":")
        if not sep or not argument:
            raise ValueError(f"data spec part {token!r} is not kind:argument")
        repeat = 1
        head, star, count = argument.rpartition("*")
        if star and count.isdigit():
            argument, repeat = head, int(count)
        source = _make_source(kind.strip().lower(), argument.strip(), crop, seed)
        if train:
            part: Dataset = Transformed(source, Augmentation(crop=crop), (seed, k), fresh_each_call=True)
        elif crop is not None:
            part = Transformed(source, CentreCrop(crop), (seed, k))
        else:
            part = source
        parts += [part] * repeat
    if not parts:
        raise ValueError("empty data spec")
    return parts[0] if len(parts) == 1 else ConcatDataset(parts)
