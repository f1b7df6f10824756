"""``rresm-eval``: score the RRESM model and the StereoSGBM reference on the same pairs in the same run.

Data, one of:

- rectified pairs with GT disparity: a folder in the plain layout (``left/ right/ disparity/`` and optionally
  ``occlusion/`` with 255 = occluded, paired by file stem), a Middlebury scene folder (``im0.png im1.png disp0GT.pfm
  [mask0nocc.png]``, mask 255 = non-occluded) or a folder of Middlebury scenes. Scored in disparity (px).
- SCARED keyframes: one keyframe folder (``Left_Image.png Right_Image.png endoscope_calibration.yaml
  left_depth_map.tiff``) or a folder holding ``dataset_N/keyframe_M/`` of them. The raw pairs go through the SDK's
  rectify -> predict -> depth -> back-onto-the-original-grid path and are scored against the GT Z in mm (SCARED's
  depth MAE: frames under 10 % GT coverage skipped, missing depth counted as an error, per keyframe then mean).

Writes ``per_pair.csv`` (one row per pair or keyframe and method) and ``summary.json`` (per method, the mean of
each metric over the pairs, every pair weighing the same).
"""
from __future__ import annotations

import csv
import io
import json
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

from ..cli import PROVIDERS, OneLineErrors, check_alpha
from ..depth import depth_from_disparity, valid_disparity
from ..errors import ImageError, InferenceError, RRESMError
from ..formats import (DISPARITY_SUFFIXES, IMAGE_SUFFIXES, PNG_SCALE, atomic_write, list_folder_pairs, read_disparity,
                       read_uint16_png)
from ..images import load_image
from .baseline import SGBMConfig, sgbm_disparity, sgbm_with_confidence
from .metrics import (DEFAULT_MAX_DISPARITY, DisparityMetrics, band_epe, boundary_mask, depth_coverage, depth_mae,
                      disparity_metrics, disparity_report, scared_mae, sparsification)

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
            "disp0GT.pfm), a pair folder (left right disp_left, or stereo_left stereo_right gt_disparity) or SCARED "
            f"keyframes ({SCARED_LEFT} {SCARED_RIGHT} {SCARED_CALIBRATION} {SCARED_GT[0]})",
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


def format_table(summary: Mapping[str, Mapping[str, float | int]],
                 columns: Sequence[tuple[str, str]] = DISPARITY_COLUMNS) -> str:
    """A small fixed-width table of the headline numbers per method. Disparity sets: EPE/Bad-3/D1/coverage over all
    GT pixels, then over non-occluded ones (``nocEPEv``: EPE over answered pixels only), and milliseconds per pair;
    SCARED (``DEPTH_COLUMNS``): depth MAE, keyframes scored, coverage of the GT pixels, GT coverage, milliseconds."""
    scale = {"coverage": 100.0, "gt_coverage": 100.0, "seconds": 1000.0}
    width = max(len("method"), *(len(m) for m in summary))
    lines = [f"{'method':<{width}} {'pairs':>5} " + " ".join(f"{h:>7}" for h, _ in columns)]
    for method, means in summary.items():
        cells = " ".join(f"{means[k] * scale.get(k, 1.0):>7.2f}" for _, k in columns)
        lines.append(f"{method:<{width}} {means['pairs']:>5} {cells}")
    return "\n".join(lines)


def sgbm_predictors(config: SGBMConfig = SGBMConfig()) -> dict[str, Predictor]:
    """The classical references: SGBM with holes filled (dense, comparable with the model), with its left-right
    check as the confidence (:func:`rresm_infer.evaluation.baseline.left_right_confidence`), and raw SGBM."""
    return {
        "sgbm_filled": lambda left, right: sgbm_with_confidence(left, right, config),
        "sgbm_raw": lambda left, right: sgbm_disparity(left, right, config),
    }


def model_predictor(model: Path, providers: str = "auto", min_network_side: int | None = None) -> Predictor:
    """The RRESM model through the runtime's estimator, on already rectified pairs (no calibration): its disparity
    and, where the graph has one, its confidence."""
    from ..estimator import DepthEstimator  # imported here: SGBM-only use needs no onnxruntime session stack

    estimator = DepthEstimator(model=model, calibration=None, providers=providers, min_network_side=min_network_side)

    def predict(left: np.ndarray, right: np.ndarray) -> np.ndarray | tuple[np.ndarray, np.ndarray]:
        result = estimator.predict(left, right)
        return result.disparity if result.confidence is None else (result.disparity, result.confidence)

    return predict


def select_pairs(data: Path, limit: int | None = None) -> list[PairFiles]:
    """The pairs of ``data`` that have GT disparity, at most the first ``limit`` of them."""
    pairs = [p for p in find_pairs(data) if p.disparity is not None]
    if not pairs:
        raise ImageError("no pair has a ground-truth disparity map", data)
    return pairs[:limit]


@dataclass(frozen=True)
class KeyframeFiles:
    """Where one SCARED keyframe lives: its folder (images, calibration) and its GT depth file."""

    name: str
    folder: Path
    gt: Path

    @property
    def calibration(self) -> Path:
        return self.folder / SCARED_CALIBRATION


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


def find_keyframes(data: Path) -> list[KeyframeFiles]:
    """SCARED keyframes: ``data`` itself, or the folders one or two levels below it (``dataset_N/keyframe_M``) that
    hold a Left_Image.png; [] when there are none. Every keyframe must have its right image, calibration and GT."""
    data = Path(data)
    if not data.is_dir():
        return []
    if (data / SCARED_LEFT).is_file():
        folders = [data]
    else:
        found = {p.parent for pattern in (f"*/{SCARED_LEFT}", f"*/*/{SCARED_LEFT}") for p in data.glob(pattern)}
        folders = sorted(found, key=_natural_key)
    keyframes = []
    for folder in folders:
        for needed in (SCARED_RIGHT, SCARED_CALIBRATION):
            if not (folder / needed).is_file():
                raise ImageError(f"SCARED keyframe without {needed}", folder)
        gt = next((folder / g for g in SCARED_GT if (folder / g).is_file()), None)
        if gt is None:
            raise ImageError(f"SCARED keyframe without ground truth ({' or '.join(SCARED_GT)})", folder)
        keyframes.append(KeyframeFiles(data.name if folder == data else folder.relative_to(data).as_posix(),
                                       folder, gt))
    return keyframes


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


def load_keyframe(files: KeyframeFiles, png_scale: float = PNG_SCALE) -> KeyframeSample:
    """Read a keyframe's raw pair (BGR uint8) and GT depth, checking that their sizes agree."""
    left, right = load_image(files.folder / SCARED_LEFT), load_image(files.folder / SCARED_RIGHT)
    gt = read_gt_depth(files.gt, png_scale)
    height, width = left.shape[:2]
    for path, shape in ((files.folder / SCARED_RIGHT, right.shape[:2]), (files.gt, gt.shape)):
        if shape != (height, width):
            raise ImageError(f"size {shape[1]}x{shape[0]} differs from the left image's {width}x{height}", path)
    return KeyframeSample(files.name, left, right, gt, files.calibration)


def depth_predictors(estimator: DepthEstimator, sgbm: SGBMConfig = SGBMConfig()) -> dict[str, DepthPredictor]:
    """The model and SGBM (holes filled, and raw) as raw pair -> depth on the original left grid.

    SGBM goes through the estimator's own rectifier, validity rule (rectified window, x - d >= 0, range) and depth
    and resampling functions, so that the two methods differ in the matcher only.
    """

    def model(left: np.ndarray, right: np.ndarray) -> np.ndarray:
        depth = estimator.predict(left, right).depth_original()
        if depth is None:  # only without a calibration, which a SCARED keyframe always has
            raise InferenceError("the estimator gave no depth")
        return depth

    def sgbm_depth(fill: bool) -> DepthPredictor:
        def run(left: np.ndarray, right: np.ndarray) -> np.ndarray:
            rect = estimator.rectifier((left.shape[1], left.shape[0]))
            disparity = sgbm_disparity(*rect.rectify(left, right), sgbm, fill=fill)
            valid = valid_disparity(disparity, float(sgbm.num_disparities), rect.valid_left())
            return rect.depth_to_original(depth_from_disparity(disparity, rect.focal_px, rect.baseline_mm, valid))

        return run

    return {"model": model, "sgbm_filled": sgbm_depth(True), "sgbm_raw": sgbm_depth(False)}


def keyframe_predictors(
    model: Path, providers: str = "auto", alpha: float = -1.0, sgbm: SGBMConfig = SGBMConfig(),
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
            estimator = DepthEstimator(model=model, calibration=calibration, providers=providers, alpha=alpha)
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


def summarize_keyframes(rows: Sequence[Row]) -> dict[str, dict[str, float | int]]:
    """:func:`summarize`, with ``depth_mae_mm`` the SCARED score (mean per keyframe, then the plain mean over
    keyframes; NaN when none is scored) and ``scored`` the number of keyframes it averages."""
    summary = summarize(rows)
    for method, means in summary.items():
        frames = [(r["pair"], float(r["depth_mae_mm"])) for r in rows if r["method"] == method]
        means["depth_mae_mm"] = scared_mae(frames)
        means["scored"] = sum(math.isfinite(mae) for _, mae in frames)
    return summary


def write_results(out: Path, rows: Sequence[Row], summary: Mapping[str, object]) -> None:
    """``out/per_pair.csv`` from the rows and ``out/summary.json`` from the summary document (NaN as null)."""
    try:
        out.mkdir(parents=True, exist_ok=True)
        atomic_write(out / "per_pair.csv", rows_to_csv(rows).encode())
        atomic_write(out / "summary.json", (json.dumps(_json_safe(summary), indent=2) + "\n").encode())
    except OSError as e:
        raise RRESMError(f"cannot write results ({e.strerror or e})", out) from None


class _EvalCommand(OneLineErrors):
    prog = "rresm-eval"


@click.command(cls=_EvalCommand, context_settings={"help_option_names": ["-h", "--help"]})
@click.argument("data", nargs=-1, required=True, type=click.Path(path_type=Path))
@click.option("--model", "model", type=click.Path(path_type=Path), default=None,
              help="RRESM ONNX model (default: the installed one, as rresm-infer).")
@click.option("--max-disparity", default=DEFAULT_MAX_DISPARITY, show_default=True,
              type=click.FloatRange(min=0, min_open=True),
              help="GT pixels with disparity >= this are not scored (disparity sets).")
@click.option("--limit", type=click.IntRange(min=1), default=None, help="Evaluate only the first N pairs (or keyframes).")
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
@click.option("--depth-png-scale", type=click.Choice(["256", "128"]), default="256", show_default=True,
              help="SCARED GT depth PNGs hold mm x this: 256 (the toolkit library), 128 (its keyframe script).")
# The option's first spelling; kept so that old scripts run, hidden so that one name is documented.
@click.option("--providers", "providers_alias", type=click.Choice(PROVIDERS), default=None, hidden=True)
def main(data: tuple[Path, ...], model: Path | None, max_disparity: float, limit: int | None, out: Path, alpha: float,
         provider: str, scales: tuple[float, ...], min_network_side: int | None, depth_png_scale: str,
         providers_alias: str | None) -> None:
    """Evaluate the RRESM model and StereoSGBM (holes filled, and raw) on DATA, in the same run.

    DATA (one or more folders; several: disparity sets only): rectified pairs with GT disparity (left/ right/
    disparity/ [occlusion/, 255 = occluded], a pair folder (left right disp_left, or stereo_left stereo_right
    gt_disparity: KITTI's px x 256 PNG), or Middlebury
    scene folder(s): im0.png im1.png disp0GT.pfm [mask0nocc.png]), scored in px; or SCARED keyframes (a keyframe
    folder, or one holding dataset_N/keyframe_M/: Left_Image.png Right_Image.png endoscope_calibration.yaml
    left_depth_map.tiff or .png), rectified, matched and scored as depth in mm on the original left grid. Writes
    OUT/per_pair.csv and OUT/summary.json; exit status 2 on bad input."""
    provider = providers_alias or provider
    depth_png_scale = float(depth_png_scale)
    if model is None:
        from ..session import default_model_path

        model = default_model_path(provider)
    sgbm_config = SGBMConfig()
    # Bad data fails here or in select_pairs, before the model loads. Several DATA folders: disparity sets only.
    keyframes = find_keyframes(data[0])[:limit] if len(data) == 1 else []
    if keyframes:
        samples = (load_keyframe(k, depth_png_scale)
                   for k in tqdm(keyframes, desc="keyframes", unit="keyframe", disable=None))
        rows = evaluate_keyframes(samples, keyframe_predictors(model, provider, alpha, sgbm_config))
        summary, columns = summarize_keyframes(rows), DEPTH_COLUMNS
        settings: dict[str, object] = {"kind": "scared", "alpha": alpha, "depth_png_scale": depth_png_scale}
    else:
        pairs = [p for folder in data for p in select_pairs(folder)][:limit]
        predictors = {"model": model_predictor(model, provider, min_network_side), **sgbm_predictors(sgbm_config)}
        samples_d = (load_sample(p) for p in tqdm(pairs, desc="pairs", unit="pair", disable=None))
        rows = evaluate_pairs(samples_d, predictors, max_disparity, scales)
        summary, columns = summarize(rows), DISPARITY_COLUMNS
        settings = {"kind": "disparity", "max_disparity": max_disparity, "scales": list(scales),
                    "min_network_side": min_network_side}
    write_results(out, rows, {"data": [str(d) for d in data], "model": str(model), **settings, "sgbm": asdict(sgbm_config),
                              "methods": summary})
    click.echo(format_table(summary, columns))
    if columns is DISPARITY_COLUMNS:
        click.echo("EPE by GT disparity band (px) and within 2 px of a GT disparity jump:")
        click.echo(format_table(summary, BAND_COLUMNS))
        click.echo("Confidence: AUSE (px) and EPE of the most confident half / EPE of all (model: its confidence "
                   "output; sgbm_filled: SGBM's left-right check):")
        click.echo(format_table(summary, CONFIDENCE_COLUMNS))
    click.echo(f"results in {out}")
