"""``rresm-eval``: score the RRESM model and the StereoSGBM reference on the same pairs in the same run.

Data, one of:

- rectified pairs with GT disparity: a folder in the plain layout (``left/ right/ disparity/`` and optionally
  ``occlusion/`` with 255 = occluded, paired by file stem), a Middlebury scene folder (``im0.png im1.png disp0GT.pfm
  [mask0nocc.png]``, mask 255 = non-occluded) or a folder of Middlebury scenes. Scored in disparity (px).
- SCARED keyframes: one keyframe folder (``Left_Image.png Right_Image.png endoscope_calibration.yaml
  left_depth_map.tiff``) or a folder holding ``dataset_N/keyframe_M/`` of them. The raw pairs go through the SDK's
  rectify -> predict -> depth -> back-onto-the-original-grid path and are scored against the GT Z in mm (SCARED's
  depth MAE: frames under 10 % GT coverage skipped, missing depth counted as an error, per keyframe then mean).
- SCARED sequences (what papers report): a keyframe folder holding ``left/ right/ depthmap/`` (raw frames and the
  toolkit's per-frame depth PNGs, paired by file stem) and its calibration. Every frame with GT is scored; a
  keyframe's MAE is the mean over its frames, the score the plain mean over keyframes. The output names the
  protocol of each number: ``keyframe`` or ``sequence mean``.

Writes ``per_pair.csv`` (one row per pair or keyframe and method), for sequences ``per_frame.csv`` (one row per frame
and method), and ``summary.json`` (per method, the mean of each metric over the pairs or keyframes, each weighing
the same).
"""
from __future__ import annotations

import csv
import io
import json
import logging
import math
import re
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import TYPE_CHECKING, Literal

import click
import cv2
import numpy as np
from tqdm import tqdm

from ..alignment import aligned_right
from ..cascade import DEFAULT_PRESET, PRESETS
from ..cli import PROVIDERS, OneLineErrors, check_alpha
from ..depth import depth_from_disparity, image_evidence, valid_disparity
from ..errors import ImageError, InferenceError, RRESMError
from ..formats import (DISPARITY_SUFFIXES, IMAGE_SUFFIXES, PNG_SCALE, atomic_write, list_folder_pairs, read_disparity,
                       read_uint16_png)
from ..images import load_image
from .baseline import SGBMConfig, sgbm_disparity, sgbm_with_confidence
from .metrics import (DEFAULT_MAX_DISPARITY, DisparityMetrics, band_epe, boundary_mask, depth_coverage, depth_mae,
                      disparity_metrics, disparity_report, enough_gt_depth, scared_mae, sparsification)

if TYPE_CHECKING:
    from ..estimator import DepthEstimator

# (left BGR uint8 HxWx3, right BGR uint8 HxWx3) -> left-view disparity float HxW in px, NaN / <= 0 = no answer, or
# (disparity, confidence HxW: higher = more trusted) for a method whose errors the confidence is scored on
Predictor = Callable[[np.ndarray, np.ndarray], "np.ndarray | tuple[np.ndarray, np.ndarray]"]
# (raw left BGR, raw right BGR) -> Z (mm) on the original left grid, NaN = no answer
DepthPredictor = Callable[[np.ndarray, np.ndarray], np.ndarray]
Row = dict[str, str | float | int]
MaskKind = Literal["occlusion", "nonoccluded"]  # which pixels the mask file marks with 255

MASK_SUFFIXES = (".png", ".bmp", ".tif", ".tiff")
METRIC_NAMES = tuple(f.name for f in fields(DisparityMetrics))
MIDDLEBURY_FILES = ("im0.png", "im1.png", "disp0GT.pfm")
# Single-pair folders named by their files' stems (any image or disparity suffix): Middlebury 2003 as the Pandora
# tests ship it (left.tif right.tif disp_left.tif, 0 unknown) and a KITTI frame (gt_disparity.png: px x 256).
NAMED_PAIR_STEMS = (("left", "right", "disp_left"), ("stereo_left", "stereo_right", "gt_disparity"))
SCARED_LEFT, SCARED_RIGHT, SCARED_CALIBRATION = "Left_Image.png", "Right_Image.png", "endoscope_calibration.yaml"
# The release's 3-D image first; a uint16 PNG of Z x 256 (0 = unknown) is what the SCARED toolkit writes from it.
SCARED_GT = ("left_depth_map.tiff", "left_depth_map.png")
# The toolkit's notebooks' copy of a keyframe: left_<N>.png, right_<N>.png, left_depthmap_<N>.png (Z mm x 256).
TOOLKIT_LEFT = re.compile(r"left_(\d+)\.png")
# A keyframe's interpolated sequence as the SCARED toolkit extracts it into the keyframe folder
# (scripts/extract_sequence_dataset.py --depth: left/NNNNNN.png raw frames, depthmap/NNNNNN.png Z in mm x 128 on the
# raw left grid, 0 unknown), with right/ holding the raw right frames (the lower half of each data/rgb.mp4 frame).
SEQUENCE_LEFT, SEQUENCE_RIGHT, SEQUENCE_GT = "left", "right", "depthmap"
# The release's yaml, or the toolkit's stereo_calib.json where the sequence was extracted into another folder.
SEQUENCE_CALIBRATIONS = (SCARED_CALIBRATION, "stereo_calib.json")
GT_SUFFIXES = (".png", ".tiff", ".tif")
SEQUENCE_PNG_SCALE = 128.0  # the toolkit's sequence extraction writes its PNGs at mm x 128 (its scale_factor default)
# What a SCARED number is, in the output and summary.json: one frame per keyframe, or the toolkit's (and the
# papers') mean over every frame with GT of each keyframe's sequence.
PROTOCOL_KEYFRAME, PROTOCOL_SEQUENCE = "keyframe", "sequence mean"
PROTOCOLS = ("auto", "keyframe", "sequence")


@dataclass(frozen=True)
class PairFiles:
    """Where one evaluation pair lives on disk."""

    name: str
    left: Path
    right: Path
    disparity: Path | None
    mask: Path | None = None
    mask_kind: MaskKind = "occlusion"


@dataclass(frozen=True)
class StereoSample:
    """One loaded pair: rectified BGR uint8 images, GT disparity (px, NaN unknown), optional non-occluded mask."""

    name: str
    left: np.ndarray
    right: np.ndarray
    gt: np.ndarray
    nonoccluded: np.ndarray | None = None


def _is_middlebury_scene(folder: Path) -> bool:
    return all((folder / f).is_file() for f in MIDDLEBURY_FILES)


def _middlebury_pair(scene: Path) -> PairFiles:
    mask = scene / "mask0nocc.png"
    return PairFiles(
        scene.name, scene / "im0.png", scene / "im1.png", scene / "disp0GT.pfm",
        mask if mask.is_file() else None, "nonoccluded",
    )


def _only_file(folder: Path, stem: str, suffixes: tuple[str, ...]) -> Path | None:
    found = [p for p in folder.glob(f"{stem}.*") if p.suffix.lower() in suffixes and p.is_file()]
    return found[0] if len(found) == 1 else None


def _named_pair(folder: Path) -> PairFiles | None:
    """The pair of a folder in one of the NAMED_PAIR_STEMS layouts, or None."""
    for left, right, disparity in NAMED_PAIR_STEMS:
        files = (_only_file(folder, left, IMAGE_SUFFIXES), _only_file(folder, right, IMAGE_SUFFIXES),
                 _only_file(folder, disparity, DISPARITY_SUFFIXES))
        if all(files):
            return PairFiles(folder.name, *files)
    return None


def _scene_pair(folder: Path) -> PairFiles | None:
    """A Middlebury scene or a named single-pair folder, or None."""
    return _middlebury_pair(folder) if _is_middlebury_scene(folder) else _named_pair(folder)


def _plain_pairs(root: Path) -> list[PairFiles]:
    masks = {p.stem: p for p in sorted((root / "occlusion").glob("*")) if p.suffix.lower() in MASK_SUFFIXES}
    return [
        PairFiles(left.stem, left, right, disp, masks.get(left.stem), "occlusion")
        for left, right, disp in list_folder_pairs(root)
    ]


def find_pairs(data: Path) -> list[PairFiles]:
    """The pairs of ``data``: plain layout, one Middlebury scene, or a folder whose sub-folders are scenes."""
    data = Path(data)
    if not data.is_dir():
        raise ImageError("not a folder" if data.exists() else "no such folder", data)
    if (data / "left").is_dir():
        return _plain_pairs(data)
    own = _scene_pair(data)
    if own is not None:
        return [own]
    scenes = [pair for d in sorted(data.iterdir()) if d.is_dir() and (pair := _scene_pair(d)) is not None]
    if not scenes:
        raise ImageError(
            "not an evaluation set: expected left/ right/ disparity/, a Middlebury scene (im0.png im1.png "
            "disp0GT.pfm), a pair folder (left right disp_left, or stereo_left stereo_right gt_disparity), SCARED "
            f"keyframes ({SCARED_LEFT} {SCARED_RIGHT} {SCARED_CALIBRATION} {SCARED_GT[0]}, or left_<N>.png "
            "right_<N>.png left_depthmap_<N>.png endoscope_calibration*.yaml) or SCARED sequences "
            f"({SEQUENCE_LEFT}/ {SEQUENCE_RIGHT}/ {SEQUENCE_GT}/ per keyframe)",
            data,
        )
    return scenes


def load_sample(files: PairFiles) -> StereoSample:
    """Read a pair's images (as BGR uint8), GT disparity and non-occluded mask, checking that their sizes agree."""
    if files.disparity is None:
        raise ImageError("pair has no ground-truth disparity", files.left)
    left, right = load_image(files.left), load_image(files.right)
    gt = read_disparity(files.disparity)
    nonoccluded = None
    if files.mask is not None:
        mask = cv2.imread(str(files.mask), cv2.IMREAD_GRAYSCALE)
        if mask is None:
            raise ImageError("not a readable mask image", files.mask)
        nonoccluded = mask != 255 if files.mask_kind == "occlusion" else mask == 255
    checks = [(files.right, right.shape[:2]), (files.disparity, gt.shape)]
    if nonoccluded is not None:
        checks.append((files.mask, nonoccluded.shape))
    height, width = left.shape[:2]
    for path, shape in checks:
        if shape != (height, width):
            raise ImageError(f"size {shape[1]}x{shape[0]} differs from the left image's {width}x{height}", path)
    return StereoSample(files.name, left, right, gt, nonoccluded)


def scaled_sample(sample: StereoSample, scale: float) -> StereoSample:
    """The pair as an endoscope ``scale`` times its resolution would see it: images resized (area averaging when
    shrinking), GT disparity sampled at the nearest pixel and multiplied by ``scale``, so it is scored in the pixels
    of the image the matcher was given."""
    if scale == 1.0:
        return sample
    h, w = sample.gt.shape
    size = (max(1, round(w * scale)), max(1, round(h * scale)))
    interpolation = cv2.INTER_AREA if scale < 1.0 else cv2.INTER_CUBIC
    left, right = (cv2.resize(im, size, interpolation=interpolation) for im in (sample.left, sample.right))
    known = np.where(np.isfinite(sample.gt), sample.gt, 0.0).astype(np.float32)
    gt = cv2.resize(known, size, interpolation=cv2.INTER_NEAREST) * np.float32(scale)
    gt[gt <= 0] = np.nan
    nonoccluded = None
    if sample.nonoccluded is not None:
        nonoccluded = cv2.resize(sample.nonoccluded.astype(np.uint8), size, interpolation=cv2.INTER_NEAREST) > 0
    return StereoSample(sample.name, left, right, gt, nonoccluded)


def _metrics_row(report: Mapping[str, DisparityMetrics]) -> dict[str, float | int]:
    """Flat metric columns: ``<metric>`` over all GT pixels, ``noc_<metric>`` over non-occluded ones (NaN if no
    mask, so every row has the same columns)."""
    row = report["all"].as_dict()
    noc = report.get("noc")
    row.update(noc.as_dict("noc_") if noc is not None else {f"noc_{k}": math.nan for k in METRIC_NAMES})
    return row


def _timed(method: str, predict: Callable[[np.ndarray, np.ndarray], object], left: np.ndarray,
           right: np.ndarray, shape: tuple[int, ...], what: str, split: Callable = np.asarray) -> tuple[object, float]:
    """``split(predict(left, right))`` and its wall time; a map of another shape than the GT's is an
    InferenceError."""
    start = time.perf_counter()
    out = split(predict(left, right))
    seconds = time.perf_counter() - start
    first = out[0] if isinstance(out, tuple) else out
    if first.shape != shape:
        raise InferenceError(f"{method} returned a {first.shape} map for {what} of size {shape}")
    return out, seconds


def _split(out: object) -> tuple[np.ndarray, np.ndarray | None]:
    """A predictor's answer as (disparity, confidence or None)."""
    if isinstance(out, tuple):
        return np.asarray(out[0]), np.asarray(out[1])
    return np.asarray(out), None


def confidence_columns(disparity: np.ndarray, confidence: np.ndarray | None, gt: np.ndarray,
                       max_disparity: float) -> dict[str, float]:
    """``ause`` (px) and ``epe_keep50_ratio`` of :func:`rresm_infer.evaluation.metrics.sparsification` over all GT pixels;
    NaN for a method without a confidence, so every row has the same columns."""
    if confidence is None:
        return {"ause": math.nan, "epe_keep50_ratio": math.nan}
    if confidence.shape != disparity.shape:
        raise InferenceError(f"confidence of shape {confidence.shape} for a disparity of shape {disparity.shape}")
    sp = sparsification(disparity, gt, confidence, max_disparity=max_disparity)
    return {"ause": sp.ause, "epe_keep50_ratio": sp.epe_keep50_ratio}


def evaluate_pairs(
    samples: Iterable[StereoSample],
    predictors: Mapping[str, Predictor],
    max_disparity: float = DEFAULT_MAX_DISPARITY,
    scales: Sequence[float] = (1.0,),
) -> list[Row]:
    """Run every predictor on every sample at every input scale and score it: one row per (pair, scale, method),
    in that order.

    Each row holds ``pair``, ``method``, ``scale``, ``seconds`` (the predictor's wall time), the metrics of
    :func:`rresm_infer.evaluation.metrics.disparity_report` over all GT pixels and, as ``noc_*``, over non-occluded ones, the
    EPE per GT disparity band (``epe_d0_8`` ... ``epe_d64_``, :func:`rresm_infer.evaluation.metrics.band_epe`) and ``epe_edge``,
    the EPE within 2 px of a GT disparity jump (:func:`rresm_infer.evaluation.metrics.boundary_mask`), and for a predictor
    that returns a confidence ``ause`` and ``epe_keep50_ratio`` (:func:`confidence_columns`; NaN otherwise).
    """
    rows: list[Row] = []
    for full in samples:
        for scale in scales:
            sample = scaled_sample(full, scale)
            edges = boundary_mask(sample.gt)
            for method, predict in predictors.items():
                (disparity, confidence), seconds = _timed(method, predict, sample.left, sample.right,
                                                          sample.gt.shape, f"pair {sample.name}", _split)
                report = disparity_report(disparity, sample.gt, sample.nonoccluded, max_disparity)
                rows.append({"pair": sample.name, "method": method, "scale": scale, "seconds": seconds,
                             **_metrics_row(report), **band_epe(disparity, sample.gt, max_disparity=max_disparity),
                             "epe_edge": disparity_metrics(disparity, sample.gt, edges, max_disparity).epe,
                             **confidence_columns(disparity, confidence, sample.gt, max_disparity)})
    return rows


def method_label(row: Row) -> str:
    """``model`` for a row at input scale 1, ``model@0.5`` at scale 0.5: the key of the row's summary entry."""
    scale = float(row.get("scale", 1.0))
    return str(row["method"]) if scale == 1.0 else f"{row['method']}@{scale:g}"


def summarize(rows: Sequence[Row]) -> dict[str, dict[str, float | int]]:
    """Per method and input scale (:func:`method_label`): ``pairs`` (row count) and the mean over its rows of every numeric column, NaN entries left out
    (e.g. ``noc_*`` of pairs without a mask); NaN when no row has a value."""
    summary: dict[str, dict[str, float | int]] = {}
    for label in dict.fromkeys(method_label(r) for r in rows):
        mine = [r for r in rows if method_label(r) == label]
        means: dict[str, float | int] = {"pairs": len(mine)}
        for key in (k for k in mine[0] if k not in ("pair", "method")):
            values = np.array([float(r[key]) for r in mine])
            finite = values[np.isfinite(values)]
            means[key] = float(finite.mean()) if finite.size else math.nan
        summary[label] = means
    return summary


def rows_to_csv(rows: Sequence[Row]) -> str:
    """CSV text of the rows, columns in row order, NaN written as an empty cell."""
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=list(rows[0]), lineterminator="\n")
    writer.writeheader()
    for row in rows:
        writer.writerow({k: "" if isinstance(v, float) and math.isnan(v) else v for k, v in row.items()})
    return buffer.getvalue()


def _json_safe(value: object) -> object:
    """JSON has no NaN: it becomes null."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: _json_safe(v) for k, v in value.items()}
    return value


DISPARITY_COLUMNS = (("EPE", "epe"), ("bad3", "bad3"), ("D1", "d1"), ("cov%", "coverage"), ("nocEPE", "noc_epe"),
                     ("nocBad3", "noc_bad3"), ("nocEPEv", "noc_epe_valid"), ("ms", "seconds"))
CONFIDENCE_COLUMNS = (("AUSE", "ause"), ("keep50", "epe_keep50_ratio"))
BAND_COLUMNS = (("EPE<8", "epe_d0_8"), ("8-16", "epe_d8_16"), ("16-32", "epe_d16_32"), ("32-64", "epe_d32_64"),
                ("64+", "epe_d64_"), ("edge", "epe_edge"))
DEPTH_COLUMNS = (("MAE mm", "depth_mae_mm"), ("scored", "scored"), ("cov%", "coverage"), ("GT%", "gt_coverage"),
                 ("ms", "seconds"))
SEQUENCE_COLUMNS = (("MAE mm", "depth_mae_mm"), ("scored", "scored"), ("frames", "frames"), ("skipped", "skipped"),
                    ("cov%", "coverage"), ("GT%", "gt_coverage"), ("ms", "seconds"))


def format_table(summary: Mapping[str, Mapping[str, float | int]],
                 columns: Sequence[tuple[str, str]] = DISPARITY_COLUMNS) -> str:
    """A small fixed-width table of the headline numbers per method. Disparity sets: EPE/Bad-3/D1/coverage over all
    GT pixels, then over non-occluded ones (``nocEPEv``: EPE over answered pixels only), and milliseconds per pair;
    SCARED (``DEPTH_COLUMNS``): depth MAE, keyframes scored, coverage of the GT pixels, GT coverage, milliseconds;
    SCARED sequences (``SEQUENCE_COLUMNS``) add the frames scored and skipped. Counts print as integers."""
    scale = {"coverage": 100.0, "gt_coverage": 100.0, "seconds": 1000.0}
    width = max(len("method"), *(len(m) for m in summary))
    lines = [f"{'method':<{width}} {'pairs':>5} " + " ".join(f"{h:>7}" for h, _ in columns)]
    for method, means in summary.items():
        cells = " ".join(f"{means[k]:>7d}" if isinstance(means[k], int) else f"{means[k] * scale.get(k, 1.0):>7.2f}"
                         for _, k in columns)
        lines.append(f"{method:<{width}} {means['pairs']:>5} {cells}")
    return "\n".join(lines)


def sgbm_predictors(config: SGBMConfig = SGBMConfig(), align_rows: bool = True) -> dict[str, Predictor]:
    """The classical references: SGBM with holes filled (dense, comparable with the model), with its left-right
    check as the confidence (:func:`rresm_infer.evaluation.baseline.left_right_confidence`), and raw SGBM.
    ``align_rows``: on the pair with its rows re-aligned as the estimator re-aligns them for the model
    (:func:`rresm_infer.alignment.aligned_right`), so that the two differ in the matcher only."""

    def pair(left: np.ndarray, right: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        # The features come from the same content mask as the estimator's (rectified input: no window).
        return (left, aligned_right(left, right, image_evidence(left))[1]) if align_rows else (left, right)

    return {
        "sgbm_filled": lambda left, right: sgbm_with_confidence(*pair(left, right), config),
        "sgbm_raw": lambda left, right: sgbm_disparity(*pair(left, right), config),
    }


def model_predictor(model: Path, providers: str = "auto", min_network_side: int | None = None,
                    target_disparity: float | None = None, align_rows: bool = True,
                    preset: str | None = None) -> Predictor:
    """The RRESM model through the runtime's estimator, on already rectified pairs (no calibration): its disparity
    and, where the graph has one, its confidence. ``preset`` None: the estimator's default."""
    from ..diagnostics import NO_DEPTH_WARNING
    from ..estimator import DepthEstimator  # here: SGBM-only use needs no session stack

    # Disparity is what is scored: that the pairs come without depth geometry is no news to the user.
    _drop_log_lines(logging.getLogger("rresm_infer.estimator"), NO_DEPTH_WARNING)
    estimator = DepthEstimator(model=model, calibration=None, providers=providers, min_network_side=min_network_side,
                               target_disparity=target_disparity, align_rows=align_rows, preset=preset)

    def predict(left: np.ndarray, right: np.ndarray) -> np.ndarray | tuple[np.ndarray, np.ndarray]:
        result = estimator.predict(left, right)
        return result.disparity if result.confidence is None else (result.disparity, result.confidence)

    return predict


class _DropLines(logging.Filter):
    def __init__(self, text: str) -> None:
        super().__init__()
        self.text = text

    def filter(self, record: logging.LogRecord) -> bool:
        return self.text not in record.getMessage()


def _drop_log_lines(logger: logging.Logger, text: str) -> None:
    """Leave out ``logger``'s records that hold ``text``; once per logger and text."""
    if not any(isinstance(f, _DropLines) and f.text == text for f in logger.filters):
        logger.addFilter(_DropLines(text))


def select_pairs(data: Path, limit: int | None = None) -> list[PairFiles]:
    """The pairs of ``data`` that have GT disparity, at most the first ``limit`` of them."""
    pairs = [p for p in find_pairs(data) if p.disparity is not None]
    if not pairs:
        raise ImageError("no pair has a ground-truth disparity map", data)
    return pairs[:limit]


@dataclass(frozen=True)
class KeyframeFiles:
    """Where one SCARED keyframe lives: its folder, raw pair, calibration and GT depth file."""

    name: str
    folder: Path
    gt: Path
    left: Path
    right: Path
    calibration: Path


@dataclass(frozen=True)
class KeyframeSample:
    """One loaded keyframe: the raw (distorted, unrectified) BGR pair and the GT Z (mm, NaN unknown) on its left
    grid."""

    name: str
    left: np.ndarray
    right: np.ndarray
    gt_depth: np.ndarray
    calibration: Path


def _natural_key(path: Path) -> list[int | str]:
    """dataset_2 before dataset_10."""
    return [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", path.as_posix())]


def _unit_name(data: Path, folder: Path) -> str:
    return data.name if folder == data else folder.relative_to(data).as_posix()


def _has_keyframe(folder: Path) -> bool:
    return (folder / SCARED_LEFT).is_file() or any(TOOLKIT_LEFT.fullmatch(p.name) for p in folder.glob("left_*.png"))


def _keyframe_folders(data: Path) -> list[Path]:
    """``data`` itself, or the folders one or two levels below it, that hold a Left_Image.png (or the toolkit's
    left_<N>.png)."""
    if _has_keyframe(data):
        return [data]
    found = {d for pattern in ("*", "*/*") for d in data.glob(pattern) if d.is_dir() and _has_keyframe(d)}
    return sorted(found, key=_natural_key)


def _keyframe_files(data: Path, folder: Path) -> KeyframeFiles:
    if not (folder / SCARED_LEFT).is_file():
        return _toolkit_keyframe_files(data, folder)
    for needed in (SCARED_RIGHT, SCARED_CALIBRATION):
        if not (folder / needed).is_file():
            raise ImageError(f"SCARED keyframe without {needed}", folder)
    gt = next((folder / g for g in SCARED_GT if (folder / g).is_file()), None)
    if gt is None:
        raise ImageError(f"SCARED keyframe without ground truth ({' or '.join(SCARED_GT)})", folder)
    return KeyframeFiles(_unit_name(data, folder), folder, gt, folder / SCARED_LEFT, folder / SCARED_RIGHT,
                         folder / SCARED_CALIBRATION)


def _toolkit_keyframe_files(data: Path, folder: Path) -> KeyframeFiles:
    """A keyframe as the SCARED toolkit's notebooks name it: left_<N>.png, right_<N>.png, left_depthmap_<N>.png and
    one endoscope_calibration*.yaml."""
    lefts = sorted(p for p in folder.glob("left_*.png") if TOOLKIT_LEFT.fullmatch(p.name))
    if len(lefts) > 1:
        raise ImageError(f"SCARED keyframe folder with {len(lefts)} left_<N>.png images; give one per folder", folder)
    number = TOOLKIT_LEFT.fullmatch(lefts[0].name).group(1)  # type: ignore[union-attr]
    right, gt = folder / f"right_{number}.png", folder / f"left_depthmap_{number}.png"
    calibrations = sorted(folder.glob(f"{Path(SCARED_CALIBRATION).stem}*.yaml"))
    for path in (right, gt):
        if not path.is_file():
            raise ImageError(f"SCARED keyframe without {path.name}", folder)
    if len(calibrations) != 1:
        found = "no" if not calibrations else f"{len(calibrations)}"
        raise ImageError(f"SCARED keyframe with {found} {Path(SCARED_CALIBRATION).stem}*.yaml; it needs one", folder)
    return KeyframeFiles(_unit_name(data, folder), folder, gt, lefts[0], right, calibrations[0])


def find_keyframes(data: Path) -> list[KeyframeFiles]:
    """SCARED keyframes: ``data`` itself, or the folders one or two levels below it (``dataset_N/keyframe_M``) that
    hold a Left_Image.png; [] when there are none. Every keyframe must have its right image, calibration and GT."""
    data = Path(data)
    if not data.is_dir():
        return []
    return [_keyframe_files(data, folder) for folder in _keyframe_folders(data)]


def read_gt_depth(path: Path, png_scale: float = PNG_SCALE) -> np.ndarray:
    """GT Z (float32 mm, NaN unknown) from a SCARED 3-D image (HxWx3 float TIFF of X Y Z mm; NaN or 0 unknown) or a
    uint16 PNG of Z x ``png_scale`` (0 unknown): 256 is the toolkit library's default, 128 what its keyframe script
    writes (read at 256, a 100 mm PNG of that script would score as 50 mm)."""
    if path.suffix.lower() == ".png":
        return read_uint16_png(path, png_scale)
    raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if raw is None or raw.ndim != 3 or raw.shape[2] != 3 or raw.dtype.kind != "f":
        raise ImageError("expected an HxWx3 float TIFF of 3-D points (X Y Z mm)", path)
    z = raw[..., 0].astype(np.float32)  # OpenCV hands 3-sample images over as B, G, R: the file's Z comes first
    with np.errstate(invalid="ignore"):
        z[~(np.isfinite(z) & (z > 0))] = np.nan  # the interpolated sequence TIFFs mark unknown with 0
    return z


def _raw_pair(left_path: Path, right_path: Path, gt: np.ndarray, gt_path: Path) -> tuple[np.ndarray, np.ndarray]:
    """A frame's raw pair (BGR uint8), checked against each other's and the GT's size."""
    left, right = load_image(left_path), load_image(right_path)
    height, width = left.shape[:2]
    for path, shape in ((right_path, right.shape[:2]), (gt_path, gt.shape)):
        if shape != (height, width):
            raise ImageError(f"size {shape[1]}x{shape[0]} differs from the left image's {width}x{height}", path)
    return left, right


def load_keyframe(files: KeyframeFiles, png_scale: float = PNG_SCALE) -> KeyframeSample:
    """Read a keyframe's raw pair (BGR uint8) and GT depth, checking that their sizes agree."""
    gt = read_gt_depth(files.gt, png_scale)
    left, right = _raw_pair(files.left, files.right, gt, files.gt)
    return KeyframeSample(files.name, left, right, gt, files.calibration)


@dataclass(frozen=True)
class SequenceFrame:
    """One frame of a keyframe's sequence: file stem, raw left and right images, GT depth file. ``sequence``: the
    GT is a depthmap/ PNG of the toolkit's extraction (else the keyframe's own GT file)."""

    name: str
    left: Path
    right: Path
    gt: Path
    sequence: bool = True


@dataclass(frozen=True)
class SequenceFiles:
    """A keyframe's sequence: its name (``dataset_8/keyframe_1``), calibration and frames with GT, in order."""

    name: str
    calibration: Path
    frames: tuple[SequenceFrame, ...]


def _is_sequence(folder: Path) -> bool:
    return (folder / SEQUENCE_GT).is_dir() and (folder / SEQUENCE_LEFT).is_dir()


def _files_by_stem(folder: Path, suffixes: tuple[str, ...]) -> dict[str, Path]:
    found: dict[str, Path] = {}
    for path in sorted(folder.iterdir()) if folder.is_dir() else ():
        if path.suffix.lower() in suffixes and path.is_file():
            if path.stem in found:
                raise ImageError(f"two files for frame {path.stem}: {found[path.stem].name} and {path.name}", folder)
            found[path.stem] = path
    return found


def _sequence_files(name: str, folder: Path) -> SequenceFiles:
    """The frames of a sequence folder: every depthmap/ file, each with its left/ and right/ image."""
    calibration = next((folder / c for c in SEQUENCE_CALIBRATIONS if (folder / c).is_file()), None)
    if calibration is None:
        raise ImageError(f"SCARED sequence without {' or '.join(SEQUENCE_CALIBRATIONS)}", folder)
    if not (folder / SEQUENCE_RIGHT).is_dir():
        raise ImageError(f"SCARED sequence without {SEQUENCE_RIGHT}/ (the raw right frames: the lower half of each "
                         "data/rgb.mp4 frame, named as in left/)", folder)
    gts = _files_by_stem(folder / SEQUENCE_GT, GT_SUFFIXES)
    if not gts:
        raise ImageError(f"SCARED sequence with no depth file in {SEQUENCE_GT}/", folder)
    sides = {side: _files_by_stem(folder / side, IMAGE_SUFFIXES) for side in (SEQUENCE_LEFT, SEQUENCE_RIGHT)}
    frames = []
    for stem in sorted(gts, key=lambda s: _natural_key(Path(s))):
        for side, images in sides.items():
            if stem not in images:
                raise ImageError(f"frame {stem} has GT depth but no {side} image", folder / side)
        frames.append(SequenceFrame(stem, sides[SEQUENCE_LEFT][stem], sides[SEQUENCE_RIGHT][stem], gts[stem]))
    return SequenceFiles(name, calibration, tuple(frames))


def find_sequences(data: Path) -> list[SequenceFiles]:
    """SCARED keyframe sequences: ``data`` itself, or the folders one or two levels below it, that hold ``left/`` and
    ``depthmap/``; [] when there is none. With at least one, a keyframe folder without them (keyframe 5 of each
    dataset is a single frame) is a sequence of its one keyframe frame, as the toolkit's extraction makes it."""
    data = Path(data)
    if not data.is_dir():
        return []
    if _is_sequence(data):
        folders = [data]
    else:
        found = {p.parent for pattern in (f"*/{SEQUENCE_GT}", f"*/*/{SEQUENCE_GT}") for p in data.glob(pattern)}
        folders = [f for f in found if _is_sequence(f)]
    if not folders:
        return []
    sequences = {f: _sequence_files(_unit_name(data, f), f) for f in folders}
    for folder in _keyframe_folders(data):
        if folder not in sequences:
            kf = _keyframe_files(data, folder)
            frame = SequenceFrame(kf.left.stem, kf.left, kf.right, kf.gt, False)
            sequences[folder] = SequenceFiles(kf.name, kf.calibration, (frame,))
    return [sequences[f] for f in sorted(sequences, key=_natural_key)]


def depth_png_scales(choice: str) -> dict[str, float]:
    """``--depth-png-scale`` as the scale of each kind of GT PNG: ``sequence`` (depthmap/ frames) and ``keyframe``
    (left_depth_map.png). ``auto``: 128 for the first (what the toolkit's sequence extraction writes), 256 for the
    second (the toolkit library's default)."""
    if choice == "auto":
        return {"sequence": SEQUENCE_PNG_SCALE, "keyframe": PNG_SCALE}
    return dict.fromkeys(("sequence", "keyframe"), float(choice))


def depth_predictors(estimator: DepthEstimator, sgbm: SGBMConfig = SGBMConfig()) -> dict[str, DepthPredictor]:
    """The model and SGBM (holes filled, and raw) as raw pair -> depth on the original left grid.

    SGBM goes through the estimator's own rectifier, row re-alignment (where the estimator has it on), validity rule
    (rectified window, x - d >= 0, range) and depth and resampling functions, so that the two methods differ in the
    matcher only.
    """

    def model(left: np.ndarray, right: np.ndarray) -> np.ndarray:
        depth = estimator.predict(left, right).depth_original()
        if depth is None:  # only without a calibration, which a SCARED keyframe always has
            raise InferenceError("the estimator gave no depth")
        return depth

    def sgbm_depth(fill: bool) -> DepthPredictor:
        def run(left: np.ndarray, right: np.ndarray) -> np.ndarray:
            rect = estimator.rectifier((left.shape[1], left.shape[0]))
            left_r, right_r = rect.rectify(left, right)
            if estimator.align_rows:
                right_r = aligned_right(left_r, right_r, rect.valid_left() & image_evidence(left_r))[1]
            disparity = sgbm_disparity(left_r, right_r, sgbm, fill=fill)
            valid = valid_disparity(disparity, float(sgbm.num_disparities), rect.valid_left())
            return rect.depth_to_original(depth_from_disparity(disparity, rect.focal_px, rect.baseline_mm, valid))

        return run

    return {"model": model, "sgbm_filled": sgbm_depth(True), "sgbm_raw": sgbm_depth(False)}


def keyframe_predictors(
    model: Path, providers: str = "auto", alpha: float = -1.0, sgbm: SGBMConfig = SGBMConfig(),
    target_disparity: float | None = None, align_rows: bool = True, preset: str | None = None,
) -> Callable[[Path], Mapping[str, DepthPredictor]]:
    """calibration file -> :func:`depth_predictors` of an estimator with that calibration.

    SCARED ships a calibration per keyframe, equal within a dataset; the estimator (and its session) is rebuilt
    only when the file's content changes, and only the latest is kept, so memory stays at one model.
    """
    from ..estimator import DepthEstimator  # imported here: the disparity-only path needs no session stack

    last: tuple[bytes, Mapping[str, DepthPredictor]] | None = None

    def predictors_for(calibration: Path) -> Mapping[str, DepthPredictor]:
        nonlocal last
        content = calibration.read_bytes()
        if last is None or last[0] != content:
            estimator = DepthEstimator(model=model, calibration=calibration, providers=providers, alpha=alpha,
                                       target_disparity=target_disparity, align_rows=align_rows, preset=preset)
            last = (content, depth_predictors(estimator, sgbm))
        return last[1]

    return predictors_for


def evaluate_keyframes(
    samples: Iterable[KeyframeSample], predictors_for: Callable[[Path], Mapping[str, DepthPredictor]],
) -> list[Row]:
    """Run every predictor on every keyframe and score its depth: one row per (keyframe, method), in that order.

    Columns: ``pair``, ``method``, ``seconds`` (rectify to original-grid depth), ``depth_mae_mm`` (NaN where the GT
    covers under 10 % of the frame: skipped, as SCARED does), ``coverage`` (GT pixels with a predicted depth) and
    ``gt_coverage`` (pixels with GT).
    """
    rows: list[Row] = []
    for sample in samples:
        for method, predict in predictors_for(sample.calibration).items():
            depth, seconds = _timed(method, predict, sample.left, sample.right, sample.gt_depth.shape,
                                    f"keyframe {sample.name}")
            mae = depth_mae(depth, sample.gt_depth)
            rows.append({"pair": sample.name, "method": method, "seconds": seconds,
                         "depth_mae_mm": math.nan if mae is None else mae,
                         "coverage": depth_coverage(depth, sample.gt_depth),
                         "gt_coverage": float(np.isfinite(sample.gt_depth).mean())})
    return rows


def evaluate_sequences(
    sequences: Iterable[SequenceFiles], predictors_for: Callable[[Path], Mapping[str, DepthPredictor]],
    png_scales: Mapping[str, float] = depth_png_scales("auto"), frame_step: int = 1,
    progress: Callable[[int], object] = lambda frames: None,
) -> list[Row]:
    """Score every ``frame_step``-th frame of each sequence (1: every frame, the toolkit's protocol): one row per
    (keyframe, frame, method), in that order.

    Columns: ``pair`` (the keyframe), ``frame`` (its file stem), ``method``, ``seconds``, ``depth_mae_mm``,
    ``coverage`` and ``gt_coverage`` as :func:`evaluate_keyframes`. A frame whose GT covers under 10 % of it is not
    run (the toolkit leaves it out of its valid.csv): its rows hold NaN but for ``gt_coverage``.
    """
    rows: list[Row] = []
    for sequence in sequences:
        predictors = predictors_for(sequence.calibration)
        for frame in sequence.frames[::frame_step]:
            gt = read_gt_depth(frame.gt, png_scales["sequence" if frame.sequence else "keyframe"])
            base = {"pair": sequence.name, "frame": frame.name}
            gt_coverage = float(np.isfinite(gt).mean())
            if not enough_gt_depth(gt):
                rows += [{**base, "method": method, "seconds": math.nan, "depth_mae_mm": math.nan,
                          "coverage": math.nan, "gt_coverage": gt_coverage} for method in predictors]
                progress(1)
                continue
            left, right = _raw_pair(frame.left, frame.right, gt, frame.gt)
            for method, predict in predictors.items():
                depth, seconds = _timed(method, predict, left, right, gt.shape,
                                        f"frame {frame.name} of {sequence.name}")
                mae = depth_mae(depth, gt)
                rows.append({**base, "method": method, "seconds": seconds,
                             "depth_mae_mm": math.nan if mae is None else mae,
                             "coverage": depth_coverage(depth, gt), "gt_coverage": gt_coverage})
            progress(1)
    return rows


def keyframe_rows(frame_rows: Sequence[Row]) -> list[Row]:
    """One row per (keyframe, method) of :func:`evaluate_sequences`' rows: ``frames`` scored, ``skipped`` (under
    10 % GT), ``depth_mae_mm`` the mean over its scored frames (NaN: none), and the means over them of
    ``coverage``, ``gt_coverage`` and ``seconds``."""
    groups: dict[tuple[str, str], list[Row]] = {}
    for r in frame_rows:
        groups.setdefault((str(r["pair"]), str(r["method"])), []).append(r)
    out: list[Row] = []
    for (pair, method), rows in groups.items():
        scored = [r for r in rows if math.isfinite(float(r["depth_mae_mm"]))]

        def mean(key: str) -> float:
            return float(np.mean([float(r[key]) for r in scored])) if scored else math.nan

        out.append({"pair": pair, "method": method, "frames": len(scored), "skipped": len(rows) - len(scored),
                    "depth_mae_mm": mean("depth_mae_mm"), "coverage": mean("coverage"),
                    "gt_coverage": mean("gt_coverage"), "seconds": mean("seconds")})
    return out


def summarize_sequences(frame_rows: Sequence[Row]) -> tuple[list[Row], dict[str, dict[str, object]]]:
    """(:func:`keyframe_rows`, summary per method): ``depth_mae_mm`` the SCARED sequence score (the mean over its
    frames per keyframe, then the plain mean over keyframes, each keyframe weighing the same however many frames it
    has), ``pairs`` keyframes, ``scored`` those with a scored frame, ``frames`` and ``skipped`` summed over them,
    ``keyframe_mae_mm`` each keyframe's mean, and the means over keyframes of coverage, GT coverage and seconds."""
    per_keyframe = keyframe_rows(frame_rows)
    summary: dict[str, dict[str, object]] = dict(summarize(per_keyframe))
    for method, means in summary.items():
        mine = [r for r in per_keyframe if r["method"] == method]
        means["depth_mae_mm"] = scared_mae((r["pair"], float(r["depth_mae_mm"]))
                                           for r in frame_rows if r["method"] == method)
        means["scored"] = sum(int(r["frames"]) > 0 for r in mine)
        means["frames"] = sum(int(r["frames"]) for r in mine)
        means["skipped"] = sum(int(r["skipped"]) for r in mine)
        means["keyframe_mae_mm"] = {str(r["pair"]): r["depth_mae_mm"] for r in mine}
    return per_keyframe, summary


def format_keyframes(rows: Sequence[Row]) -> str:
    """Per keyframe (rows of :func:`keyframe_rows`): frames scored and skipped, then each method's mean MAE (mm)."""
    methods = list(dict.fromkeys(str(r["method"]) for r in rows))
    by_keyframe: dict[str, dict[str, Row]] = {}
    for r in rows:
        by_keyframe.setdefault(str(r["pair"]), {})[str(r["method"])] = r
    width = max(len("keyframe"), *(len(k) for k in by_keyframe))
    lines = [f"{'keyframe':<{width}} {'frames':>6} {'skipped':>7} " + " ".join(f"{m:>11}" for m in methods)]
    for name, mine in by_keyframe.items():
        first = mine[methods[0]]
        cells = " ".join(f"{float(mine[m]['depth_mae_mm']):>11.3f}" for m in methods)
        lines.append(f"{name:<{width}} {first['frames']:>6} {first['skipped']:>7} {cells}")
    return "\n".join(lines)


def summarize_keyframes(rows: Sequence[Row]) -> dict[str, dict[str, float | int]]:
    """:func:`summarize`, with ``depth_mae_mm`` the SCARED score (mean per keyframe, then the plain mean over
    keyframes; NaN when none is scored) and ``scored`` the number of keyframes it averages."""
    summary = summarize(rows)
    for method, means in summary.items():
        frames = [(r["pair"], float(r["depth_mae_mm"])) for r in rows if r["method"] == method]
        means["depth_mae_mm"] = scared_mae(frames)
        means["scored"] = sum(math.isfinite(mae) for _, mae in frames)
    return summary


def write_results(out: Path, rows: Sequence[Row], summary: Mapping[str, object],
                  frames: Sequence[Row] = ()) -> None:
    """``out/per_pair.csv`` from the rows, ``out/per_frame.csv`` from a sequence's frame rows (when given) and
    ``out/summary.json`` from the summary document (NaN as null)."""
    try:
        out.mkdir(parents=True, exist_ok=True)
        atomic_write(out / "per_pair.csv", rows_to_csv(rows).encode())
        if frames:
            atomic_write(out / "per_frame.csv", rows_to_csv(frames).encode())
        atomic_write(out / "summary.json", (json.dumps(_json_safe(summary), indent=2) + "\n").encode())
    except OSError as e:
        raise RRESMError(f"cannot write results ({e.strerror or e})", out) from None


class _EvalCommand(OneLineErrors):
    prog = "rresm-eval"


@click.command(cls=_EvalCommand, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(package_name="rresm-infer", prog_name="rresm-eval")
@click.argument("data", nargs=-1, required=True, type=click.Path(path_type=Path))
@click.option("--model", "model", type=click.Path(path_type=Path), default=None,
              help="RRESM ONNX model (default: the installed one, as rresm-infer).")
@click.option("--max-disparity", default=DEFAULT_MAX_DISPARITY, show_default=True,
              type=click.FloatRange(min=0, min_open=True),
              help="Disparity sets: GT pixels with disparity >= this (px) are not scored. 192 is the cut-off of the "
                   "STTR and SCARED evaluation scripts; KITTI's and Middlebury's apply none: --max-disparity inf.")
@click.option("--limit", type=click.IntRange(min=1), default=None,
              help="Evaluate only the first N pairs of each DATA folder (or keyframes).")
@click.option("--out", "out", type=click.Path(path_type=Path, file_okay=False), default=Path("rresm-eval"),
              show_default=True, help="Folder for per_pair.csv and summary.json.")
@click.option("--alpha", type=float, default=-1.0, show_default=True, callback=check_alpha,
              help="stereoRectify alpha for SCARED keyframes (-1, or 0..1), as rresm-infer takes it.")
@click.option("--provider", type=click.Choice(PROVIDERS), default="auto", show_default=True,
              help="Where the model runs, as rresm-infer's --provider (onnxruntime's providers, or openvino / "
                   "openvino-bf16).")
@click.option("--scale", "scales", type=click.FloatRange(min=0.05, max=4.0), multiple=True, default=(1.0,),
              show_default=True, help="Input scale of disparity sets, repeatable (--scale 1 --scale 0.5): each pair "
              "resized before matching and scored in the resized pixels; summary keys model@0.5 and so on.")
@click.option("--min-network-side", type=click.IntRange(min=0), default=None,
              help="As rresm-infer's: enlarge smaller images to this shorter side for the network (0: off; default: "
                   "the model's metadata).")
@click.option("--target-disparity", type=click.FloatRange(min=0, min_open=True), default=None,
              help="As rresm-infer's, for every kind of DATA: a second pass, enlarged, where the model's "
                   "disparities (99th percentile, px) fall below this (default: off).")
@click.option("--preset", type=click.Choice(list(PRESETS)), default=DEFAULT_PRESET, show_default=True,
              help="As rresm-infer's: the network's pixels, its disparity refined up to the input size "
                   "(full: the network at the input's size).")
@click.option("--no-align-rows", is_flag=True,
              help="As rresm-infer's: leave the rows as given, for the model and for SGBM (default: both get the "
                   "estimator's row re-alignment, so that they differ in the matcher only).")
@click.option("--depth-png-scale", type=click.Choice(["auto", "256", "128"]), default="auto", show_default=True,
              help="SCARED GT depth PNGs hold mm x this. auto: 128 for a sequence's depthmap/ frames (what the "
                   "toolkit's sequence extraction writes), 256 for a keyframe's left_depth_map.png (the toolkit "
                   "library's default).")
@click.option("--protocol", type=click.Choice(PROTOCOLS), default="auto", show_default=True,
              help="SCARED: 'sequence' scores every frame with GT of each keyframe's sequence (left/ right/ "
                   "depthmap/), mean per keyframe then over keyframes, as the toolkit and papers do; 'keyframe' one "
                   "frame per keyframe (Left_Image.png ...); auto: sequence where a keyframe folder holds one.")
@click.option("--frame-step", type=click.IntRange(min=1), default=1, show_default=True,
              help="SCARED sequences: score every Nth frame only (1: every frame, the toolkit's protocol); the "
                   "output then says '1 frame in N'.")
# The option's first spelling; kept so that old scripts run, hidden so that one name is documented.
@click.option("--providers", "providers_alias", type=click.Choice(PROVIDERS), default=None, hidden=True)
def main(data: tuple[Path, ...], model: Path | None, max_disparity: float, limit: int | None, out: Path, alpha: float,
         provider: str, scales: tuple[float, ...], min_network_side: int | None, target_disparity: float | None,
         preset: str, no_align_rows: bool, depth_png_scale: str, protocol: str, frame_step: int,
         providers_alias: str | None) -> None:
    """Evaluate the RRESM model and StereoSGBM (holes filled, and raw) on DATA, in the same run.

    DATA (one or more folders; several: disparity sets only): rectified pairs with GT disparity (left/ right/
    disparity/ [occlusion/, 255 = occluded], a pair folder (left right disp_left, or stereo_left stereo_right
    gt_disparity: KITTI's px x 256 PNG), or Middlebury
    scene folder(s): im0.png im1.png disp0GT.pfm [mask0nocc.png]), scored in px; or SCARED keyframes (a keyframe
    folder, or one holding dataset_N/keyframe_M/: Left_Image.png Right_Image.png endoscope_calibration.yaml
    left_depth_map.tiff or .png), rectified, matched and scored as depth in mm on the original left grid; or SCARED
    sequences (keyframe folders holding left/ right/ depthmap/ frames paired by name, and endoscope_calibration.yaml
    or stereo_calib.json), every frame scored. Writes OUT/per_pair.csv (and for sequences OUT/per_frame.csv) and
    OUT/summary.json; exit status 2 on bad input."""
    provider = providers_alias or provider
    align_rows = not no_align_rows
    png_scales = depth_png_scales(depth_png_scale)
    if model is None:
        from ..session import default_model_path

        model = default_model_path()
    sgbm_config = SGBMConfig()
    # Bad data fails here or in select_pairs, before the model loads. Several DATA folders: disparity sets only.
    sequences = find_sequences(data[0])[:limit] if len(data) == 1 and protocol != "keyframe" else []
    if protocol == "sequence" and not sequences:
        raise ImageError(f"no SCARED sequence: no keyframe folder holds {SEQUENCE_LEFT}/ {SEQUENCE_RIGHT}/ "
                         f"{SEQUENCE_GT}/", data[0])
    keyframes = find_keyframes(data[0])[:limit] if len(data) == 1 and not sequences else []
    if sequences:
        predictors_for = keyframe_predictors(model, provider, alpha, sgbm_config, target_disparity, align_rows, preset)
        run = _run_sequences(sequences, predictors_for, png_scales, frame_step, alpha)
    elif keyframes:
        predictors_for = keyframe_predictors(model, provider, alpha, sgbm_config, target_disparity, align_rows, preset)
        run = _run_keyframes(keyframes, predictors_for, png_scales["keyframe"], alpha)
    else:
        pairs = [p for folder in data for p in select_pairs(folder, limit)]
        predictors = {"model": model_predictor(model, provider, min_network_side, target_disparity, align_rows,
                                                    preset),
                      **sgbm_predictors(sgbm_config, align_rows)}
        run = _run_pairs(pairs, predictors, max_disparity, scales, min_network_side)
    run.settings.update(target_disparity=target_disparity, align_rows=align_rows, preset=preset)
    write_results(out, run.rows, {"data": [str(d) for d in data], "model": str(model), **run.settings,
                                  "sgbm": asdict(sgbm_config), "methods": run.summary}, run.frame_rows)
    _echo_report(run)
    click.echo(f"results in {out}")


@dataclass
class _Run:
    """One evaluation's rows, summary, table columns and settings (summary.json), and a sequence's per-frame rows."""

    rows: list[Row]
    summary: dict[str, dict[str, float | int]]
    columns: Sequence
    settings: dict[str, object]
    frame_rows: list[Row]


def _run_sequences(sequences: list[SequenceFiles], predictors_for: Callable, png_scales: dict[str, float],
                   frame_step: int, alpha: float) -> _Run:
    label = PROTOCOL_SEQUENCE + (f", 1 frame in {frame_step}" if frame_step > 1 else "")
    with tqdm(total=sum(len(s.frames[::frame_step]) for s in sequences), desc="frames", unit="frame",
              disable=None) as bar:
        frame_rows = evaluate_sequences(sequences, predictors_for, png_scales, frame_step, bar.update)
    rows, summary = summarize_sequences(frame_rows)
    return _Run(rows, summary, SEQUENCE_COLUMNS, {"kind": "scared", "protocol": label, "alpha": alpha,
                                                  "depth_png_scale": png_scales, "frame_step": frame_step}, frame_rows)


def _run_keyframes(keyframes: list[KeyframeFiles], predictors_for: Callable, png_scale: float, alpha: float) -> _Run:
    samples = (load_keyframe(k, png_scale) for k in tqdm(keyframes, desc="keyframes", unit="keyframe", disable=None))
    rows = evaluate_keyframes(samples, predictors_for)
    return _Run(rows, summarize_keyframes(rows), DEPTH_COLUMNS,
                {"kind": "scared", "protocol": PROTOCOL_KEYFRAME, "alpha": alpha, "depth_png_scale": png_scale}, [])


def _run_pairs(pairs: list[PairFiles], predictors: dict[str, Predictor], max_disparity: float,
               scales: tuple[float, ...], min_network_side: int | None) -> _Run:
    samples = (load_sample(p) for p in tqdm(pairs, desc="pairs", unit="pair", disable=None))
    rows = evaluate_pairs(samples, predictors, max_disparity, scales)
    # inf (KITTI's and Middlebury's protocol) is written as "none": JSON has no inf, and null would read as unset
    cut_off = max_disparity if math.isfinite(max_disparity) else "none"
    return _Run(rows, summarize(rows), DISPARITY_COLUMNS,
                {"kind": "disparity", "max_disparity": cut_off, "scales": list(scales),
                 "min_network_side": min_network_side}, [])


def _echo_report(run: _Run) -> None:
    """The tables rresm-eval prints: the summary, and per protocol what it scored or its bands and confidence."""
    click.echo(format_table(run.summary, run.columns))
    protocol = run.settings.get("protocol", "")
    if run.columns is SEQUENCE_COLUMNS:
        click.echo(f"protocol: {protocol} (every frame with GT of each keyframe's sequence, frames under 10 % GT "
                   "skipped; MAE per keyframe = mean over its frames, then the plain mean over keyframes, as the "
                   "SCARED toolkit and papers). Per keyframe, MAE mm:")
        click.echo(format_keyframes(run.rows))
    elif run.columns is DEPTH_COLUMNS:
        click.echo(f"protocol: {protocol} (one frame per keyframe, its own GT; papers report the sequence mean: give "
                   f"each keyframe's {SEQUENCE_LEFT}/ {SEQUENCE_RIGHT}/ {SEQUENCE_GT}/ frames, docs/evaluation.md)")
    else:
        click.echo("EPE by GT disparity band (px) and within 2 px of a GT disparity jump:")
        click.echo(format_table(run.summary, BAND_COLUMNS))
        click.echo("Confidence: AUSE (px) and EPE of the most confident half / EPE of all (model: its confidence "
                   "output; sgbm_filled: SGBM's left-right check):")
        click.echo(format_table(run.summary, CONFIDENCE_COLUMNS))


if __name__ == "__main__":
    main()
