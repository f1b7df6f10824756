"""``rresm-eval``: score the RRESM model and the StereoSGBM reference on the same rectified pairs with GT disparity.

Data: a folder in the plain layout (``left/ right/ disparity/`` and optionally ``occlusion/`` with 255 = occluded,
paired by file stem), a Middlebury scene folder (``im0.png im1.png disp0GT.pfm [mask0nocc.png]``, mask 255 =
non-occluded) or a folder of Middlebury scenes. Writes ``per_pair.csv`` (one row per pair and method) and
``summary.json`` (per method, the mean of each metric over the pairs, every pair weighing the same).
"""
from __future__ import annotations

import csv
import io
import json
import math
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Literal

import click
import cv2
import numpy as np
from tqdm import tqdm

from .baseline import SGBMConfig, sgbm_disparity
from .errors import ImageError, InferenceError, RRESMError
from .formats import atomic_write, list_folder_pairs, read_disparity
from .images import load_image
from .metrics import DEFAULT_MAX_DISPARITY, DisparityMetrics, disparity_report

# (left BGR uint8 HxWx3, right BGR uint8 HxWx3) -> left-view disparity float HxW in px, NaN / <= 0 = no answer
Predictor = Callable[[np.ndarray, np.ndarray], np.ndarray]
Row = dict[str, str | float | int]
MaskKind = Literal["occlusion", "nonoccluded"]  # which pixels the mask file marks with 255

MASK_SUFFIXES = (".png", ".bmp", ".tif", ".tiff")
METRIC_NAMES = tuple(f.name for f in fields(DisparityMetrics))
MIDDLEBURY_FILES = ("im0.png", "im1.png", "disp0GT.pfm")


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
    if _is_middlebury_scene(data):
        return [_middlebury_pair(data)]
    scenes = [d for d in sorted(data.iterdir()) if d.is_dir() and _is_middlebury_scene(d)]
    if not scenes:
        raise ImageError(
            "not an evaluation set: expected left/ right/ disparity/ or a Middlebury scene (im0.png im1.png "
            "disp0GT.pfm)", data,
        )
    return [_middlebury_pair(s) for s in scenes]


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


def _metrics_row(report: Mapping[str, DisparityMetrics]) -> dict[str, float | int]:
    """Flat metric columns: ``<metric>`` over all GT pixels, ``noc_<metric>`` over non-occluded ones (NaN if no
    mask, so every row has the same columns)."""
    row = report["all"].as_dict()
    noc = report.get("noc")
    row.update(noc.as_dict("noc_") if noc is not None else {f"noc_{k}": math.nan for k in METRIC_NAMES})
    return row


def evaluate_pairs(
    samples: Iterable[StereoSample],
    predictors: Mapping[str, Predictor],
    max_disparity: float = DEFAULT_MAX_DISPARITY,
) -> list[Row]:
    """Run every predictor on every sample and score it: one row per (pair, method), in that order.

    Each row holds ``pair``, ``method``, ``seconds`` (the predictor's wall time) and the metrics of
    :func:`rresm_infer.metrics.disparity_report` over all GT pixels and, as ``noc_*``, over non-occluded ones.
    """
    rows: list[Row] = []
    for sample in samples:
        for method, predict in predictors.items():
            start = time.perf_counter()
            disparity = np.asarray(predict(sample.left, sample.right))
            seconds = time.perf_counter() - start
            if disparity.shape != sample.gt.shape:
                raise InferenceError(
                    f"{method} returned a {disparity.shape} map for pair {sample.name} of size {sample.gt.shape}"
                )
            report = disparity_report(disparity, sample.gt, sample.nonoccluded, max_disparity)
            rows.append({"pair": sample.name, "method": method, "seconds": seconds,
                         **_metrics_row(report)})
    return rows


def summarize(rows: Sequence[Row]) -> dict[str, dict[str, float | int]]:
    """Per method: ``pairs`` (row count) and the mean over its rows of every numeric column, NaN entries left out
    (e.g. ``noc_*`` of pairs without a mask); NaN when no row has a value."""
    summary: dict[str, dict[str, float | int]] = {}
    for method in dict.fromkeys(str(r["method"]) for r in rows):
        mine = [r for r in rows if r["method"] == method]
        means: dict[str, float | int] = {"pairs": len(mine)}
        for key in (k for k in mine[0] if k not in ("pair", "method")):
            values = np.array([float(r[key]) for r in mine])
            finite = values[np.isfinite(values)]
            means[key] = float(finite.mean()) if finite.size else math.nan
        summary[method] = means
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


def format_table(summary: Mapping[str, Mapping[str, float | int]]) -> str:
    """A small fixed-width table of the headline numbers per method: EPE/Bad-3/D1/coverage over all GT pixels,
    then over non-occluded ones (``nocEPEv``: EPE over answered pixels only), and milliseconds per pair."""
    columns = (("EPE", "epe"), ("bad3", "bad3"), ("D1", "d1"), ("cov%", "coverage"),
               ("nocEPE", "noc_epe"), ("nocBad3", "noc_bad3"), ("nocEPEv", "noc_epe_valid"), ("ms", "seconds"))
    scale = {"coverage": 100.0, "seconds": 1000.0}
    width = max(len("method"), *(len(m) for m in summary))
    lines = [f"{'method':<{width}} {'pairs':>5} " + " ".join(f"{h:>7}" for h, _ in columns)]
    for method, means in summary.items():
        cells = " ".join(f"{means[k] * scale.get(k, 1.0):>7.2f}" for _, k in columns)
        lines.append(f"{method:<{width}} {means['pairs']:>5} {cells}")
    return "\n".join(lines)


def sgbm_predictors(config: SGBMConfig = SGBMConfig()) -> dict[str, Predictor]:
    """The classical references: SGBM with holes filled (dense, comparable with the model) and raw SGBM."""
    return {
        "sgbm_filled": lambda left, right: sgbm_disparity(left, right, config, fill=True),
        "sgbm_raw": lambda left, right: sgbm_disparity(left, right, config),
    }


def model_predictor(model: Path, providers: str = "auto") -> Predictor:
    """The RRESM model through the runtime's estimator, on already rectified pairs (no calibration)."""
    from .estimator import DepthEstimator  # imported here: SGBM-only use needs no onnxruntime session stack

    estimator = DepthEstimator(model=model, calibration=None, providers=providers)
    return lambda left, right: estimator.predict(left, right).disparity


def select_pairs(data: Path, limit: int | None = None) -> list[PairFiles]:
    """The pairs of ``data`` that have GT disparity, at most the first ``limit`` of them."""
    pairs = [p for p in find_pairs(data) if p.disparity is not None]
    if not pairs:
        raise ImageError("no pair has a ground-truth disparity map", data)
    return pairs[:limit]


def write_results(out: Path, rows: Sequence[Row], summary: Mapping[str, object]) -> None:
    """``out/per_pair.csv`` from the rows and ``out/summary.json`` from the summary document (NaN as null)."""
    try:
        out.mkdir(parents=True, exist_ok=True)
        atomic_write(out / "per_pair.csv", rows_to_csv(rows).encode())
        atomic_write(out / "summary.json", (json.dumps(_json_safe(summary), indent=2) + "\n").encode())
    except OSError as e:
        raise RRESMError(f"cannot write results ({e.strerror or e})", out) from None


@click.command()
@click.argument("data", type=click.Path(path_type=Path))
@click.option("--model", "model", required=True, type=click.Path(path_type=Path), help="RRESM ONNX model.")
@click.option("--max-disparity", default=DEFAULT_MAX_DISPARITY, show_default=True,
              type=click.FloatRange(min=0, min_open=True), help="GT pixels with disparity >= this are not scored.")
@click.option("--limit", type=click.IntRange(min=1), default=None, help="Evaluate only the first N pairs.")
@click.option("--out", "out", type=click.Path(path_type=Path, file_okay=False), default=Path("rresm-eval"),
              show_default=True, help="Folder for per_pair.csv and summary.json.")
@click.option("--providers", default="auto", show_default=True,
              help="onnxruntime execution providers: auto, cpu, cuda or tensorrt.")
def main(data: Path, model: Path, max_disparity: float, limit: int | None, out: Path, providers: str) -> None:
    """Evaluate the RRESM model and StereoSGBM (holes filled, and raw) on the rectified pairs with GT disparity in
    DATA: left/ right/ disparity/ [occlusion/, 255 = occluded], or Middlebury scene folder(s) (im0.png im1.png
    disp0GT.pfm [mask0nocc.png]). Writes OUT/per_pair.csv and OUT/summary.json; exit status 2 on bad input."""
    try:
        pairs = select_pairs(data, limit)  # bad data fails here, before the model is loaded
        sgbm_config = SGBMConfig()
        predictors = {"model": model_predictor(model, providers), **sgbm_predictors(sgbm_config)}
        samples = (load_sample(p) for p in tqdm(pairs, desc="pairs", unit="pair", disable=None))
        rows = evaluate_pairs(samples, predictors, max_disparity)
        summary = summarize(rows)
        write_results(out, rows, {
            "data": str(data), "model": str(model), "max_disparity": max_disparity,
            "sgbm": asdict(sgbm_config), "methods": summary,
        })
    except RRESMError as e:
        click.echo(f"error: {e}", err=True)
        raise SystemExit(2) from None
    click.echo(format_table(summary))
    click.echo(f"results in {out}")
