"""Stereo evaluation metrics: disparity errors against ground truth, and the SCARED depth MAE.

Pure numpy functions; nothing here reads files or runs a model.

Conventions
-----------
- A ground-truth (GT) pixel is one where ``0 < gt < max_disparity`` (NaN / inf / <= 0 = unknown). Optional masks
  (e.g. non-occluded) restrict that set further.
- A prediction is *valid* where it is finite and > 0. A missing prediction (NaN, inf, <= 0) is never ignored:
  for EPE and RMS it counts as disparity 0, so its error is the GT disparity itself; for Bad-n and D1 it is always an
  error, whatever the GT (a small GT disparity would otherwise make "no answer" look like a good one).
  ``coverage`` says how many GT pixels had a valid prediction, ``epe_valid`` is the EPE over those pixels only
  (the number sparse methods such as raw SGBM usually quote).
- Bad-n and D1 are percentages (0..100); ``coverage`` is a fraction (0..1). Every metric over an empty set is NaN.
"""
from __future__ import annotations

import math
from collections import defaultdict
from collections.abc import Hashable, Iterable
from dataclasses import asdict, dataclass

import numpy as np

DEFAULT_MAX_DISPARITY = 192.0
MIN_GT_COVERAGE = 0.10  # SCARED frames whose GT covers less than this fraction of the image are skipped
BAD_THRESHOLDS_PX = (1.0, 2.0, 3.0)
D1_ABS_PX = 3.0
D1_REL = 0.05
# GT disparity bands (px) of band_epe, and the boundary band of boundary_mask.
DISPARITY_BANDS_PX = (0.0, 8.0, 16.0, 32.0, 64.0, math.inf)
EDGE_JUMP_PX = 1.0
EDGE_RADIUS_PX = 2


@dataclass(frozen=True)
class DisparityMetrics:
    """Disparity errors over one set of GT pixels (see the module docstring for the conventions)."""

    n_gt: int  # number of GT pixels evaluated
    coverage: float  # fraction of GT pixels with a valid prediction
    epe: float  # mean |d_pred - d_gt| (px), missing prediction = 0
    epe_valid: float  # mean |d_pred - d_gt| (px) over GT pixels with a valid prediction only
    rms: float  # sqrt(mean (d_pred - d_gt)^2) (px), missing prediction = 0
    bad1: float  # % of GT pixels with |err| > 1 px or no prediction
    bad2: float  # % with |err| > 2 px or no prediction
    bad3: float  # % with |err| > 3 px or no prediction
    d1: float  # % with (|err| > 3 px and |err| > 5 % of d_gt) or no prediction (KITTI D1)

    def as_dict(self, prefix: str = "") -> dict[str, float | int]:
        return {f"{prefix}{k}": v for k, v in asdict(self).items()}


def ground_truth_mask(gt: np.ndarray, max_disparity: float = DEFAULT_MAX_DISPARITY) -> np.ndarray:
    """Boolean mask of usable GT disparity: finite and ``0 < gt < max_disparity``."""
    gt = np.asarray(gt)
    with np.errstate(invalid="ignore"):
        return np.isfinite(gt) & (gt > 0) & (gt < max_disparity)


def valid_prediction_mask(pred: np.ndarray) -> np.ndarray:
    """Boolean mask of valid predictions: finite and > 0."""
    pred = np.asarray(pred)
    with np.errstate(invalid="ignore"):
        return np.isfinite(pred) & (pred > 0)


def _check_same_shape(*arrays: np.ndarray | None) -> None:
    shapes = {a.shape for a in arrays if a is not None}
    if len(shapes) > 1:
        raise ValueError(f"maps of different shapes: {sorted(shapes)}")


def disparity_metrics(
    pred: np.ndarray,
    gt: np.ndarray,
    mask: np.ndarray | None = None,
    max_disparity: float = DEFAULT_MAX_DISPARITY,
) -> DisparityMetrics:
    """EPE, RMS, Bad-1/2/3, D1 and coverage of ``pred`` over GT pixels (``ground_truth_mask(gt) & mask``).

    With ``e = |d_pred - d_gt|`` (``d_pred = 0`` where the prediction is missing) over the N evaluated pixels:
    EPE = sum(e) / N, RMS = sqrt(sum(e^2) / N), Bad-n = 100 * #(e > n or missing) / N,
    D1 = 100 * #((e > 3 and e > 0.05 * d_gt) or missing) / N, coverage = #valid / N.
    """
    pred = np.asarray(pred, dtype=np.float64)
    gt = np.asarray(gt, dtype=np.float64)
    mask = None if mask is None else np.asarray(mask, dtype=bool)
    _check_same_shape(pred, gt, mask)
    sel = ground_truth_mask(gt, max_disparity)
    if mask is not None:
        sel &= mask
    d_gt = gt[sel]
    n = int(d_gt.size)
    if n == 0:
        nan = math.nan
        return DisparityMetrics(0, nan, nan, nan, nan, nan, nan, nan, nan)
    valid = valid_prediction_mask(pred)[sel]
    d_pred = np.where(valid, pred[sel], 0.0)
    err = np.abs(d_pred - d_gt)
    missing = ~valid

    def percent(wrong: np.ndarray) -> float:
        return 100.0 * float(np.count_nonzero(wrong | missing)) / n

    bad1, bad2, bad3 = (percent(err > t) for t in BAD_THRESHOLDS_PX)
    return DisparityMetrics(
        n_gt=n,
        coverage=float(np.count_nonzero(valid)) / n,
        epe=float(err.mean()),
        epe_valid=float(err[valid].mean()) if valid.any() else math.nan,
        rms=float(np.sqrt(np.mean(err**2))),
        bad1=bad1,
        bad2=bad2,
        bad3=bad3,
        d1=percent((err > D1_ABS_PX) & (err > D1_REL * d_gt)),
    )


def band_epe(
    pred: np.ndarray,
    gt: np.ndarray,
    bands: tuple[float, ...] = DISPARITY_BANDS_PX,
    max_disparity: float = DEFAULT_MAX_DISPARITY,
) -> dict[str, float]:
    """EPE over the GT pixels whose disparity falls in each band ``[bands[i], bands[i + 1])`` (px), with the same
    conventions as :func:`disparity_metrics`: keys ``epe_d<lo>_<hi>`` (``epe_d64_`` for an open end), NaN where a
    band holds no GT pixel. Where the error lives by disparity: small disparities are far tissue, or a small image."""
    out = {}
    for lo, hi in zip(bands[:-1], bands[1:]):
        with np.errstate(invalid="ignore"):
            in_band = (np.asarray(gt) >= lo) & (np.asarray(gt) < hi)
        out[f"epe_d{lo:g}_{'' if math.isinf(hi) else f'{hi:g}'}"] = disparity_metrics(pred, gt, in_band, max_disparity).epe
    return out


def boundary_mask(gt: np.ndarray, jump_px: float = EDGE_JUMP_PX, radius: int = EDGE_RADIUS_PX) -> np.ndarray:
    """Pixels within ``radius`` px (Chebyshev) of a GT disparity jump of more than ``jump_px`` between two known
    4-neighbours: the band where a windowed matcher fattens foreground edges and where fuzzy tissue boundaries sit."""
    gt = np.asarray(gt, dtype=np.float64)
    known = np.isfinite(gt) & (gt > 0)
    edge = np.zeros(gt.shape, dtype=bool)
    with np.errstate(invalid="ignore"):
        dx = known[:, 1:] & known[:, :-1] & (np.abs(np.diff(gt, axis=1)) > jump_px)
        dy = known[1:] & known[:-1] & (np.abs(np.diff(gt, axis=0)) > jump_px)
    edge[:, 1:] |= dx
    edge[:, :-1] |= dx
    edge[1:] |= dy
    edge[:-1] |= dy
    grown = edge.copy()
    h, w = gt.shape
    for oy in range(-radius, radius + 1):
        for ox in range(-radius, radius + 1):
            src = edge[max(0, -oy):h - max(0, oy), max(0, -ox):w - max(0, ox)]
            grown[max(0, oy):h - max(0, -oy), max(0, ox):w - max(0, -ox)] |= src
    return grown


def disparity_report(
    pred: np.ndarray,
    gt: np.ndarray,
    nonoccluded: np.ndarray | None = None,
    max_disparity: float = DEFAULT_MAX_DISPARITY,
) -> dict[str, DisparityMetrics]:
    """Metrics over all GT pixels (``"all"``) and, when a non-occluded mask is given, over those only (``"noc"``)."""
    report = {"all": disparity_metrics(pred, gt, None, max_disparity)}
    if nonoccluded is not None:
        report["noc"] = disparity_metrics(pred, gt, nonoccluded, max_disparity)
    return report


def enough_gt_depth(gt_depth: np.ndarray, min_gt_coverage: float = MIN_GT_COVERAGE) -> bool:
    """Whether a SCARED frame is scored: its known GT depth (finite, > 0) covers at least ``min_gt_coverage`` of its
    pixels (the toolkit's valid.csv rule: coverage >= 10 %)."""
    known = np.count_nonzero(valid_prediction_mask(gt_depth))
    return known > 0 and known >= min_gt_coverage * np.asarray(gt_depth).size


def depth_mae(
    pred_depth: np.ndarray,
    gt_depth: np.ndarray,
    min_gt_coverage: float = MIN_GT_COVERAGE,
) -> float | None:
    """SCARED per-frame depth error: mean |Z_pred - Z_gt| (mm) over the GT pixels (finite, > 0) of one frame.

    Returns None when the GT covers less than ``min_gt_coverage`` of the frame's pixels (SCARED skips such frames).
    A missing predicted depth (NaN, inf, <= 0) counts as Z_pred = 0, i.e. it costs the full GT depth, in line with
    the disparity rule: a method cannot lower its error by declining to answer.
    """
    pred = np.asarray(pred_depth, dtype=np.float64)
    gt = np.asarray(gt_depth, dtype=np.float64)
    _check_same_shape(pred, gt)
    if not enough_gt_depth(gt, min_gt_coverage):
        return None
    sel = valid_prediction_mask(gt)  # same rule for "known depth": finite and > 0
    z_pred = np.where(valid_prediction_mask(pred), pred, 0.0)[sel]
    return float(np.mean(np.abs(z_pred - gt[sel])))


def depth_coverage(pred_depth: np.ndarray, gt_depth: np.ndarray) -> float:
    """Fraction of the GT depth pixels (finite, > 0) that have a valid predicted depth; NaN when there is no GT."""
    pred = np.asarray(pred_depth, dtype=np.float64)
    gt = np.asarray(gt_depth, dtype=np.float64)
    _check_same_shape(pred, gt)
    sel = valid_prediction_mask(gt)
    n = int(np.count_nonzero(sel))
    return float(np.count_nonzero(valid_prediction_mask(pred)[sel])) / n if n else math.nan


def _usable(value: float | None) -> bool:
    return value is not None and math.isfinite(value)


def keyframe_means(frames: Iterable[tuple[Hashable, float | None]]) -> dict[Hashable, float]:
    """Mean per-frame MAE of each keyframe, from ``(keyframe_key, frame_mae)`` items; skipped frames (None/NaN) are
    left out, and a keyframe with no usable frame is absent from the result."""
    by_keyframe: dict[Hashable, list[float]] = defaultdict(list)
    for key, mae in frames:
        if _usable(mae):
            by_keyframe[key].append(float(mae))
    return {key: float(np.mean(values)) for key, values in by_keyframe.items()}


def scared_mae(frames: Iterable[tuple[Hashable, float | None]]) -> float:
    """SCARED score: plain mean over keyframes of the per-keyframe mean frame MAE (mm); NaN when no frame is usable.

    Each keyframe weighs the same however many frames it has: score = (1/K) * sum_k mean_{f in k} MAE_f.
    """
    means = keyframe_means(frames)
    return float(np.mean(list(means.values()))) if means else math.nan


# Removal fractions of a sparsification curve: 0, 0.05, ..., 0.95 (the field's usual 20 steps).
SPARSIFICATION_FRACTIONS = tuple(round(0.05 * i, 2) for i in range(20))
KEEP_HALF_FRACTION = 0.5


@dataclass(frozen=True)
class Sparsification:
    """How well a confidence ranks a method's errors (Ilg et al. 2018; Poggi et al. 2020).

    ``curve[i]``: EPE (px) of the GT pixels left after removing the ``fractions[i]`` least confident; ``oracle[i]``
    the same removing the largest true errors first. ``ause``: area between the two over the fractions (px, 0 =
    the confidence orders the errors perfectly); ``epe_keep50_ratio``: EPE of the most confident half over the EPE
    of all (1 = no better than chance, the target is <= 0.5)."""

    fractions: tuple[float, ...]
    curve: tuple[float, ...]
    oracle: tuple[float, ...]
    ause: float
    epe_keep50_ratio: float


def remaining_epe(error: np.ndarray, ranking: np.ndarray, fractions: tuple[float, ...]) -> np.ndarray:
    """Mean of ``error`` over the pixels left after removing the ``floor(f n)`` lowest-``ranking`` ones, per f.

    Pixels of equal ranking are removed in no particular order, so a tie group that straddles the cut counts with
    its mean error (the expectation over orderings): SGBM's confidence is 0 on every pixel it left unanswered, and
    an argsort would otherwise decide by pixel position."""
    e = np.asarray(error, dtype=np.float64).ravel()
    r = np.asarray(ranking, dtype=np.float64).ravel()
    n = e.size
    if n == 0:
        return np.full(len(fractions), math.nan)
    order = np.argsort(-r, kind="stable")  # most confident first
    es, rs = e[order], r[order]
    cumulative = np.concatenate([[0.0], np.cumsum(es)])
    new_group = np.concatenate([[True], rs[1:] != rs[:-1]])
    starts = np.flatnonzero(new_group)
    ends = np.concatenate([starts[1:], [n]])
    group = np.cumsum(new_group) - 1  # group of each sorted position
    keep = np.maximum(n - np.floor(np.asarray(fractions) * n).astype(np.int64), 1)
    s, t = starts[group[keep - 1]], ends[group[keep - 1]]  # the group of the last kept pixel: [s, t)
    group_mean = (cumulative[t] - cumulative[s]) / (t - s)
    return (cumulative[s] + (keep - s) * group_mean) / keep


def sparsification(
    pred: np.ndarray,
    gt: np.ndarray,
    confidence: np.ndarray,
    mask: np.ndarray | None = None,
    max_disparity: float = DEFAULT_MAX_DISPARITY,
    fractions: tuple[float, ...] = SPARSIFICATION_FRACTIONS,
) -> Sparsification:
    """Sparsification of ``pred``'s errors by ``confidence`` (higher = more trusted; NaN counts as 0) over the GT
    pixels of :func:`disparity_metrics` (a missing prediction is disparity 0, as there). NaN fields when no GT
    pixel is left."""
    pred, gt = np.asarray(pred, dtype=np.float64), np.asarray(gt, dtype=np.float64)
    confidence = np.asarray(confidence, dtype=np.float64)
    _check_same_shape(pred, gt, confidence, mask)
    sel = ground_truth_mask(gt, max_disparity)
    if mask is not None:
        sel &= np.asarray(mask, dtype=bool)
    if not sel.any():
        nan = tuple(math.nan for _ in fractions)
        return Sparsification(tuple(fractions), nan, nan, math.nan, math.nan)
    error = np.abs(np.where(valid_prediction_mask(pred), pred, 0.0)[sel] - gt[sel])
    ranking = np.nan_to_num(confidence[sel], nan=0.0)
    curve = remaining_epe(error, ranking, fractions)
    oracle = remaining_epe(error, -error, fractions)
    f = np.asarray(fractions, dtype=np.float64)
    gap = curve - oracle
    ause = float(np.sum(0.5 * (gap[1:] + gap[:-1]) * np.diff(f)))
    half = remaining_epe(error, ranking, (KEEP_HALF_FRACTION,))[0]
    ratio = float(half / curve[0]) if curve[0] > 0 else math.nan
    return Sparsification(tuple(f.tolist()), tuple(curve.tolist()), tuple(oracle.tolist()), ause, ratio)
