"""The SDK's front door: a stereo pair in, disparity and depth in millimetres out.

Without a calibration the inputs are taken as already rectified. Depth then needs ``focal_px`` and ``baseline_mm``
(and ``doffs_px`` where the principal points differ), or a Middlebury ``calib.txt`` as the calibration; without
them ``StereoResult.depth`` is None (disparity is still returned) and the result carries a warning, so a caller
never gets depth in made-up units.
"""
from __future__ import annotations

import logging
import threading
import time
from collections import OrderedDict
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from types import MappingProxyType

import numpy as np

from .alignment import AlignmentCheck, RowFit, aligned_right, check_alignment
from .arguments import (check_align_rows, check_flag, check_image_source, check_initial, check_min_confidence,
                        check_min_network_side, check_target_disparity, checked_fit, model_min_side,
                        rectified_geometry, speed_choice)
from .calibration import RectifiedCalibration, StereoCalibration, read_calibration
from .cascade import PRESETS, Preset, budget_size, pyramid, refine_up
from .depth import depth_and_valid, image_evidence, q_matrix, valid_disparity
from .diagnostics import input_warnings, output_warnings
from .errors import CalibrationError, ImageError, InferenceError
from .field_stop import find_field_stop
from .images import DEFAULT_MAX_PIXELS, check_color_order, check_max_pixels, load_pair
from .latency import choose_preset
from .memory import check_aspect, check_fits_in_memory
from .network import resize_confidence, run_network, to_network
from .padding import (MAX_DISPARITY_ENLARGEMENT, MAX_UPSCALE, disparity_enlargement, network_size, pad_to_multiple,
                      padding_for, resize_disparity, unpad)
from .range_check import beyond_range, beyond_range_warning, matched_better, probe_size, range_symptom
from .rectification import MAX_CACHED_RECTIFIERS, StereoRectifier
from .result import StereoResult, frozen
from .session import default_model_path, open_session

log = logging.getLogger(__name__)

ImageSource = str | Path | np.ndarray
# An earlier frame's (disparity, confidence or None) at input size and the levels to refine it up: a warm start.
# The disparity may be a function of this frame's rectified left view (an optical flow from the earlier one), so
# that the view is rectified once, here.
Initial = tuple[np.ndarray | Callable[[np.ndarray], np.ndarray], np.ndarray | None, tuple[tuple[int, int], ...]]
# Pixels whose network confidence (graph output ``confidence``, metadata ``confidence_definition``) is below this
# are not valid. Measured with the shipped graph (14,325 steps, rows re-aligned) on the four shared real GT frames
# (Middlebury Motorcycle, Teddy, Cones, KITTI 000005): 0.8 drops 7.7-12.0 % of their GT pixels, 46-59 % of the
# dropped with an error over 3 px; the EPE of what stays is 0.68-0.76 of the whole.
DEFAULT_MIN_CONFIDENCE = 0.8


@contextmanager
def _timed(timings: dict[str, float], stage: str) -> Iterator[None]:
    """Adds the block's wall time (ms) to ``timings[stage]`` (a second network pass adds to the first's)."""
    start = time.perf_counter()
    yield
    timings[stage] = timings.get(stage, 0.0) + (time.perf_counter() - start) * 1e3


class DepthEstimator:
    """Loads a model once; ``predict`` may be called from many threads at once on one estimator.

    Args:
        model: ONNX file; None: the shipped model (checked against its card's sha256 and size).
        calibration: a calibration file (any :func:`read_calibration` reads), a ``StereoCalibration`` or a
            ``RectifiedCalibration``; None: the inputs are rectified already.
        providers: "auto", "cpu", "cuda", "tensorrt", "openvino", "openvino-bf16", or onnxruntime provider names.
        alpha: ``cv2.stereoRectify``'s alpha: -1 OpenCV's default scaling, 0 crop, 1 keep every pixel.
        preset: "fast", "balanced" (the default) or "full": how many pixels the network runs at (below).
        scale: instead of a preset, run the network at this fraction of the input, in (0, 1].
        latency_ms: instead of a preset, the largest network size whose measured time per pair fits (below).
        color_order: "BGR" (OpenCV's) or "RGB": the order of the arrays passed in and of the images returned.
        warmup, warmup_size: run the network once at construction (below).
        focal_px, baseline_mm, doffs_px: the geometry of rectified inputs without a calibration (below).
        intra_op_threads: onnxruntime's (or OpenVINO's) thread count; None: its own choice.
        alignment_check: measure the rectified rows' vertical misalignment and warn when it is large (below).
        align_rows: fit the rows' residual vertical offset and resample the right view to remove it; or a
            ``RowFit`` (another pair's ``result.rows``) to apply to every pair without fitting (below).
        trt_fp16_enable, trt_engine_cache_path, io_binding: GPU options (below).
        max_pixels: the largest view (width x height) accepted, read from the file header before decoding.
        min_confidence: ``valid`` also needs the network's confidence at least this (below).
        min_network_side: enlarge inputs whose shorter side is under this for the network (below).
        target_disparity: run pairs with small disparities again, enlarged (below).
        range_check: look for disparities beyond the network's range when the first pass shows a symptom (below).

    Speed (one of ``preset``, ``scale`` and ``latency_ms``; none given: ``preset="balanced"``): the network's time
    grows with its pixels, so the presets run it on a smaller copy of the pair and bring its disparity up to the
    input with the graph's own photometric refinement at each level of a pyramid (``cascade.py``), edge-snapped at
    the last level up to 640 x 512. ``"full"`` runs the network at the input's size (the most exact, the slowest);
    ``"balanced"`` at up to 640 x 384 pixels' worth; ``"fast"`` at 160 x 128, refined up to 480 x 384 and resized
    from there. ``scale`` runs it at that fraction of the input and refines up the same way. ``latency_ms`` picks
    the largest of ``cascade.LATENCY_LADDER`` whose measured time per pair (the whole ``predict``, on a synthetic
    pair of the input's size, before the first pair or at ``warmup``) fits, and keeps it for every later pair of
    that size. ``result.network_size`` and ``result.levels`` say what ran, ``result.preset`` which preset; the
    confidence of a refined result is the network's, upsampled, times the last level's photometric agreement.

    ``alignment_check`` (default on, a few ms per pair) measures the vertical misalignment of the rectified pair
    and adds a warning to the result (and the log) when the rows disagree: the calibration does not fit the images.

    ``align_rows`` (default on; 30 ms per pair at 640 x 512, 52 ms at 1280 x 1024 on two cores): even a calibration
    that fits leaves the rows tenths of a pixel apart (SCARED d1k1: 0.33 px), and the graph's last stages, block
    matches, lose accuracy to that (Motorcycle Q, 0.3 px: EPE 2.28 -> 2.13 px once removed; docs/accuracy.md).
    Features tracked between the views give the offset as a plane over the image (``alignment.fit_rows``); where it
    reaches 0.1 px and stays within the alignment threshold (2 px; beyond, the calibration does not fit and the
    warning stands) the right view is resampled vertically before the network. Disparities stay on the left's grid.
    ``result.rows`` holds the fit, ``result.rows_realigned`` whether it was applied (also an INFO log line), and
    ``result.rectified_right`` is the view the network saw. The offset belongs to the cameras and their
    calibration, not to the scene: where those stay (a video), ``align_rows=result.rows`` of one well-textured pair
    applies that fit to every later pair of its size, and only the resampling is paid.

    Rectified inputs: ``focal_px`` and ``baseline_mm`` (and ``doffs_px``, default 0, the x-difference cx1 - cx0 of
    the principal points) give depth = f * B / (d + doffs); so does a Middlebury ``calib.txt`` as ``calibration``.

    Warm-up: ``warmup=True`` (or a ``warmup_size=(height, width)``, which implies it) runs :meth:`warmup` at
    construction at ``warmup_size`` or else the calibration's image size. Where neither is known (SCARED's yaml
    records no size) the warm-up is left to the first pair, which pays it at its own size, and an INFO log line says
    so: a guessed size would warm nothing on CPU (measured: the first run after a warm-up at another shape took as
    long as a cold one, ~0.65 s at 320 x 256) and would build a TensorRT engine no frame uses. Without warm-up the
    first ``predict`` at each size pays it.

    GPU: ``providers="cuda"`` runs CUDA with IO binding; ``"tensorrt"`` runs TensorRT with CUDA and CPU fallbacks,
    fp16 unless ``trt_fp16_enable=False``, engines cached in ``trt_engine_cache_path`` (default
    ``~/.cache/rresm_infer/trt``). ``io_binding`` overrides the default (on for CUDA and TensorRT, off for CPU).

    OpenVINO (``pip install 'rresm-infer[openvino]'``): ``providers="openvino"`` runs the same graph through
    OpenVINO's CPU runtime in f32, ``"openvino-bf16"`` in bf16 (faster, less exact: docs/openvino.md);
    ``intra_op_threads`` sets its thread count. Neither is ever chosen by ``"auto"``.

    ``max_pixels`` (per view, default ``images.DEFAULT_MAX_PIXELS``, DCI 4K) refuses larger images from their header,
    before they are decoded or reach the network.

    ``min_confidence`` (default ``DEFAULT_MIN_CONFIDENCE``, in [0, 1]; 0 keeps every pixel): ``valid`` also needs the
    network's confidence at least this, where the graph has a confidence output.

    ``min_network_side`` (px; None: the model's metadata ``min_network_side``, 0 where it has none; 0 turns it off):
    input images whose shorter side is smaller are enlarged to it (at most 4x, before ``scale``) for the network,
    and its disparity is brought back down, because the network is more exact on larger disparities than a small
    camera gives it; ``result.network_size`` says what it ran at.

    ``target_disparity`` (px; None, the default: off): where the 99th percentile of the network's disparities is
    below it, the pair runs a second time enlarged so that it reaches it (at most 1.5x, 4x the input and 1920 x
    1080 network pixels; ``padding.disparity_enlargement``), and that pass is the result. It trades time (1 + up
    to 2.25 passes) for accuracy on pairs with small disparities (70 kept or improved every frame in
    docs/accuracy.md). ``result.network_size`` says which size ran, and an INFO log line says when a second pass
    did.

    ``range_check`` (default on): where the first pass looks partly beyond the network's disparity range (much of
    the content unconfident, or some near the range's top), a pass at a quarter of the network's size, with four
    times the range, runs, and what it puts beyond the range is not valid, with a warning
    (``range_check.py``); ``result.beyond_range_fraction`` says how much, None where it did not run. The
    laparoscope's field stop (``field_stop.py``) is never valid; ``result.field_stop_fraction`` says how much of
    the frame it took.
    """

    def __init__(
        self,
        model: str | Path | None = None,
        calibration: str | Path | StereoCalibration | None = None,
        providers: str | Sequence[str] = "auto",
        alpha: float = -1.0,
        scale: float | None = None,
        color_order: str = "BGR",
        warmup: bool = False,
        *,
        warmup_size: tuple[int, int] | None = None,
        focal_px: float | None = None,
        baseline_mm: float | None = None,
        doffs_px: float | None = None,
        intra_op_threads: int | None = None,
        alignment_check: bool = True,
        align_rows: bool | RowFit = True,
        trt_fp16_enable: bool = True,
        trt_engine_cache_path: str | Path | None = None,
        io_binding: bool | None = None,
        max_pixels: int = DEFAULT_MAX_PIXELS,
        min_confidence: float = DEFAULT_MIN_CONFIDENCE,
        min_network_side: int | None = None,
        target_disparity: float | None = None,
        preset: str | None = None,
        latency_ms: float | None = None,
        range_check: bool = True,
    ) -> None:
        min_network_side = check_min_network_side(min_network_side)
        self.min_confidence = check_min_confidence(min_confidence)
        self.target_disparity = check_target_disparity(target_disparity)
        self.range_check = check_flag("range_check", range_check)
        self.max_pixels = check_max_pixels(max_pixels)  # per view; see rresm_infer.images
        self.alignment_check = bool(alignment_check)
        self.align_rows, self.fixed_rows = check_align_rows(align_rows)
        self.color_order = check_color_order(color_order)
        self.preset = speed_choice(preset, scale, latency_ms)
        self.scale = 1.0 if scale is None else float(scale)
        self.latency_ms = None if latency_ms is None else float(latency_ms)
        self._latency_budgets: dict[tuple[int, int], Preset] = {}  # (w, h) -> what latency_ms chose, once measured
        self.alpha = float(alpha)
        if calibration is not None and not isinstance(calibration, (StereoCalibration, RectifiedCalibration)):
            calibration = read_calibration(calibration)
        self.calibration: StereoCalibration | RectifiedCalibration | None = calibration
        self._rectified = rectified_geometry(calibration, focal_px, baseline_mm, doffs_px)
        geometry = self._rectified
        self.focal_px = None if geometry is None else geometry.focal_px
        self.baseline_mm = None if geometry is None else geometry.baseline_mm
        self.doffs_px = None if geometry is None else geometry.doffs_px
        self.model_path = Path(model) if model is not None else default_model_path()
        self.session = open_session(
            self.model_path, providers=providers, intra_op_threads=intra_op_threads,
            trt_fp16_enable=trt_fp16_enable, trt_engine_cache_path=trt_engine_cache_path, io_binding=io_binding,
        )
        self.min_network_side = model_min_side(self.session) if min_network_side is None else int(min_network_side)
        self._rectifiers: OrderedDict[tuple[int, int], StereoRectifier] = OrderedDict()  # LRU, bounded
        self._lock = threading.Lock()
        self._latency_lock = threading.Lock()  # apart: the measurement's pairs take ``_lock`` for their maps
        if warmup_size is not None or (warmup and self._image_size is not None):
            self.warmup(warmup_size)
        elif warmup:
            where = "no calibration was given" if calibration is None else f"{self._source} records no image size"
            log.info("warm-up left to the first pair: %s (pass warmup_size=(height, width))", where)

    @property
    def providers(self) -> tuple[str, ...]:
        return self.session.providers

    @property
    def _image_size(self) -> tuple[int, int] | None:
        """(width, height) the calibration is for, None where it does not say."""
        return None if self.calibration is None else self.calibration.image_size

    @property
    def _source(self) -> str | None:
        return None if self.calibration is None else self.calibration.source

    def rectifier(self, image_size: tuple[int, int]) -> StereoRectifier:
        """The (cached) rectifier for this (width, height); requires a calibration. The MAX_CACHED_RECTIFIERS most
        recently used sizes stay cached, so a folder of mixed sizes does not grow memory without bound."""
        if not isinstance(self.calibration, StereoCalibration):
            raise CalibrationError("no calibration was given" if self.calibration is None else
                                   "the calibration is of a rectified pair: nothing to rectify", self._source)
        with self._lock:
            rect = self._rectifiers.get(image_size)
            if rect is None:
                rect = StereoRectifier(self.calibration, image_size, alpha=self.alpha)
                self._rectifiers[image_size] = rect
                while len(self._rectifiers) > MAX_CACHED_RECTIFIERS:
                    self._rectifiers.popitem(last=False)
            else:
                self._rectifiers.move_to_end(image_size)
            return rect

    def warmup(self, image_size: tuple[int, int] | None = None) -> None:
        """Build the rectification maps and run the network once for input images of ``image_size``.

        ``image_size`` is (height, width) of the input images, as ``image.shape[:2]``; None takes the calibration's
        image size. Safe to call while other threads predict.
        """
        calib_size = self._image_size  # (width, height)
        if image_size is None:
            if calib_size is None:
                where = ("no calibration was given" if self.calibration is None
                         else f"calibration {self._source} has no image size")
                raise CalibrationError(f"warm-up needs the input image size: {where}; pass (height, width)")
            w, h = calib_size
        else:
            if len(image_size) != 2 or not all(isinstance(v, (int, np.integer)) and v > 0 for v in image_size):
                raise ValueError(f"warm-up size must be (height, width), positive integers; got {image_size!r}")
            h, w = (int(v) for v in image_size)
            if calib_size is not None and calib_size != (w, h):
                raise ImageError(f"warm-up size is {w}x{h} but the calibration {self._source} is for "
                                 f"{calib_size[0]}x{calib_size[1]}")
        if isinstance(self.calibration, StereoCalibration):
            self.rectifier((w, h))
        nw, nh = self.network_size(w, h)
        pad = padding_for(nh, nw, self.session.pad_multiple)
        self.session.warmup(nh + pad.bottom, nw + pad.right)  # the padded size predict will feed

    def predict(self, left: ImageSource, right: ImageSource, *, rows: RowFit | None = None,
                initial: Initial | None = None) -> StereoResult:
        """Disparity, depth and validity of one pair; each view is a file path or a uint8/uint16 image array.

        ``rows``: apply this row fit (an earlier pair's ``result.rows``, same cameras and size) instead of fitting
        the rows again, for this pair only; what ``align_rows=`` does for every pair. Ignored with
        ``align_rows=False``. ``initial``: (disparity, confidence or None, levels): input-size maps of an earlier
        frame, refined up ``levels`` (``cascade.refine_up``) instead of running the network; the warm start of
        ``warm_start.WarmStart``, which chooses them. The disparity may be given as a function of this pair's
        rectified left view that returns it."""
        if rows is not None and not isinstance(rows, RowFit):
            raise ValueError(f"rows must be a RowFit (a result's rows) or None, got {rows!r}")
        fit = checked_fit(rows, "rows") if rows is not None else self.fixed_rows
        left_img, right_img = self._load(left, right, fit)
        h, w = left_img.shape[:2]
        if initial is not None and not callable(initial[0]):
            check_initial(initial[0], initial[2], w, h)
        name = None if isinstance(left, np.ndarray) else left
        check_aspect(w, h, name)
        try:
            result = self._predict(left_img, right_img, self.network_size(w, h), self.preset_for(w, h), fit,
                                   initial)
        except InferenceError as e:  # a run refused for memory names the network size; the input is named here
            if e.path is None and name is not None:
                raise InferenceError(str(e), name) from None
            raise
        for message in result.warnings:
            log.warning("%s: %s", left if not isinstance(left, np.ndarray) else "pair", message)
        return result

    def _predict(self, left_img: np.ndarray, right_img: np.ndarray, net_size: tuple[int, int],
                 preset: Preset, rows: RowFit | None = None, initial: Initial | None = None) -> StereoResult:
        """``predict`` of a loaded pair with the network at ``net_size`` (width, height), refined up to the input as
        ``preset`` says (``cascade.pyramid``, ``cascade.refine_up``); ``rows``: a row fit to apply, None: fit."""
        timings: dict[str, float] = {}
        h, w = left_img.shape[:2]
        levels = pyramid(net_size, (w, h), preset.refine_pixels) if initial is None else initial[2]
        warnings = input_warnings(left_img, right_img, net_size, self.scale, cascade=bool(levels))
        with _timed(timings, "rectify"):
            rect, left_r, right_r = self._rectify(left_img, right_img)
        window = rect.valid_left() if rect is not None else None
        content = image_evidence(left_r) if window is None else window & image_evidence(left_r)
        with _timed(timings, "field_stop"):
            stop = find_field_stop(left_r, window)
        if stop is not None:
            content &= ~stop
        alignment: AlignmentCheck | None = None
        if self.alignment_check:
            with _timed(timings, "alignment"):
                alignment = check_alignment(left_r, right_r, content, rectifier=rect)
            warnings += alignment.warnings()
        rows, aligned = self._realigned(left_r, right_r, content, timings, rows)
        realigned, right_r = aligned is not right_r, aligned
        if initial is None:
            raw = self._run_at(left_r, right_r, net_size, timings)
        else:
            with _timed(timings, "motion"):
                start = initial[0](left_r) if callable(initial[0]) else initial[0]
            check_initial(start, initial[2], w, h)
            raw = start, initial[1]
        if self.target_disparity is not None and initial is None:
            raw, net_size = self._second_pass(left_r, right_r, raw, net_size, timings)
            levels = pyramid(net_size, (w, h), preset.refine_pixels)
        if levels:
            disparity, confidence = self._refined_up(left_r, right_r, raw, levels, preset.snap_pixels, timings)
        else:
            disparity, confidence = self._input_resolution(raw, (w, h))
        with _timed(timings, "depth"):
            # max_disparity is in network pixels; at input resolution it grows with the same width ratio.
            max_disp = self.session.max_disparity * (w / net_size[0])
            valid = valid_disparity(disparity, max_disp, content)
            if confidence is not None:
                valid &= confidence >= self.min_confidence
        beyond_fraction = None
        if self.range_check and confidence is not None and range_symptom(disparity, confidence, content, max_disp,
                                                                         self.min_confidence):
            beyond_fraction = self._beyond_range(left_r, right_r, disparity, net_size, max_disp, valid, warnings,
                                                 timings)
        with _timed(timings, "depth"):
            focal, baseline, doffs, Q = self._geometry(rect, w, h)
            depth = None
            if focal is not None:
                depth, valid = depth_and_valid(disparity, focal, baseline, valid, doffs)
            warnings += output_warnings(disparity, valid, content, max_disp, focal, baseline, doffs)
        return StereoResult(
            disparity=frozen(disparity.astype(np.float32, copy=False)),
            depth=frozen(depth),
            valid=frozen(valid),
            rectified_left=frozen(left_r),
            rectified_right=frozen(right_r),
            Q=frozen(None if Q is None else np.array(Q, dtype=np.float64)),
            focal_px=focal,
            baseline_mm=baseline,
            providers=self.providers,
            timings=MappingProxyType(timings),
            warnings=tuple(warnings),
            color_order=self.color_order,
            alignment=alignment,
            confidence=frozen(confidence),
            network_size=net_size,
            doffs_px=doffs,
            rows=rows,
            rows_realigned=realigned,
            preset=self.preset,
            levels=levels,
            field_stop_fraction=0.0 if stop is None else float(stop.mean()),
            beyond_range_fraction=beyond_fraction,
            source="network" if initial is None else "warm",
            _rectifier=rect,
        )

    def _beyond_range(self, left: np.ndarray, right: np.ndarray, disparity: np.ndarray, net_size: tuple[int, int],
                      max_disp: float, valid: np.ndarray, warnings: list[str],
                      timings: dict[str, float]) -> float | None:
        """Runs the smaller probe pass (``range_check.py``) and takes out of ``valid`` (in place, with a warning) what
        it puts beyond ``max_disp`` (input px), where the views match its disparity better than the first pass's
        ``disparity``; gives that share of the frame, None where no probe fits."""
        size = probe_size(net_size)
        if size is None:
            return None
        with _timed(timings, "range_check"):
            probe = self._input_resolution(self._run_at(left, right, size, {}), (left.shape[1], left.shape[0]))
            beyond = beyond_range(probe[0], probe[1], max_disp, self.min_confidence)  # type: ignore[arg-type]
            beyond = matched_better(beyond, probe[0], disparity, left, right, self.color_order)
            valid &= ~beyond
        width = left.shape[1]
        enlargement = network_size(width, left.shape[0], 1.0, self.min_network_side)[0] / width
        message = beyond_range_warning(beyond, probe[0], max_disp, net_size[0] / width, enlargement)
        if message is not None:
            warnings.append(message)
        return float(beyond.mean())

    def _realigned(self, left: np.ndarray, right: np.ndarray, content: np.ndarray, timings: dict[str, float],
                   fit: RowFit | None = None) -> tuple[RowFit | None, np.ndarray]:
        """(the rows' fit or None, the right view with its rows moved onto the left's where the fit says so)."""
        if not self.align_rows:
            return None, right
        with _timed(timings, "rows"):
            rows, realigned = aligned_right(left, right, content, fit=fit)
        if realigned is not right:
            log.info("rows re-aligned: the right view moved %+.2f px at the centre (tilt %+.2f, stretch %+.2f px "
                     "across the image; %d features)", rows.offset_px, rows.tilt_px, rows.stretch_px, rows.inliers)
        return rows, realigned

    def _latency_preset(self, width: int, height: int) -> Preset:
        """The network pixels ``latency_ms`` allows at this input size: measured once per size, on a textured
        synthetic pair through the whole ``predict``, the ladder climbed from its smallest rung until one is too
        slow; kept for every later pair of that size (a video does not change its network between frames)."""
        key = (width, height)
        with self._latency_lock:
            if key not in self._latency_budgets:
                self._latency_budgets[key] = self._measure_latency(width, height)
            return self._latency_budgets[key]

    def remeasure_latency(self, image_size: tuple[int, int] | None = None) -> None:
        """Forget what ``latency_ms`` chose for this (height, width), or for every size: the next pair of that size
        measures again (after the machine's load changed, say). Without ``latency_ms`` there is nothing to forget."""
        with self._latency_lock:
            if image_size is None:
                self._latency_budgets.clear()
            else:
                self._latency_budgets.pop((int(image_size[1]), int(image_size[0])), None)

    def _measure_latency(self, width: int, height: int) -> Preset:
        full = network_size(width, height, 1.0, self.min_network_side)
        return choose_preset(lambda left, right, size, rung: self._predict(left, right, size, rung), width, height,
                             full, self.latency_ms)  # type: ignore[arg-type]

    def _load(self, left: ImageSource, right: ImageSource,
              fixed: RowFit | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Both views decoded in the estimator's colour order, checked against each other and the calibration."""
        for side, source in (("left", left), ("right", right)):
            check_image_source(source, side)
        left_img, right_img = load_pair(left, right, self.color_order, self.max_pixels)
        h, w = left_img.shape[:2]
        if self._image_size not in (None, (w, h)):
            cw, ch = self._image_size  # type: ignore[misc]
            raise ImageError(
                f"images are {w}x{h} but the calibration {self._source} is for {cw}x{ch}",
                left if not isinstance(left, np.ndarray) else None,
            )
        if fixed is not None and (fixed.width, fixed.height) != (w, h):
            raise ImageError(f"images are {w}x{h} but the row fit given is for {fixed.width}x{fixed.height}",
                             left if not isinstance(left, np.ndarray) else None)
        return left_img, right_img

    def _rectify(self, left: np.ndarray, right: np.ndarray) -> tuple[StereoRectifier | None, np.ndarray, np.ndarray]:
        """(the rectifier or None, rectified left, rectified right); without a calibration the views as given."""
        if not isinstance(self.calibration, StereoCalibration):
            # Copies: the result freezes its arrays, and these may be the caller's own.
            return None, left.copy(), right.copy()
        h, w = left.shape[:2]
        rect = self.rectifier((w, h))
        return (rect, *rect.rectify(left, right))

    def _run_at(self, left: np.ndarray, right: np.ndarray, net_size: tuple[int, int],
                timings: dict[str, float]) -> tuple[np.ndarray, np.ndarray | None]:
        """The network's (disparity, confidence or None) for the rectified pair resized to ``net_size``, unpadded
        and checked finite (the padded border is not ours to judge): H x W maps at network resolution. Refused
        before anything is allocated where the machine has not the memory the run needs (``memory.py``)."""
        pad = padding_for(net_size[1], net_size[0], self.session.pad_multiple)
        check_fits_in_memory(net_size[1] + pad.bottom, net_size[0] + pad.right, self.session.max_disparity,
                             what=f"for a {left.shape[1]}x{left.shape[0]} pair, the network input")
        with _timed(timings, "preprocess"):
            batch_l, pad = pad_to_multiple(to_network(left, net_size, self.color_order), self.session.pad_multiple)
            batch_r, _ = pad_to_multiple(to_network(right, net_size, self.color_order), self.session.pad_multiple)
        with _timed(timings, "inference"):
            raw_disparity, raw_confidence = run_network(self.session, batch_l, batch_r)
        disparity = self._finite(unpad(raw_disparity, pad)[0, 0], "disparities")
        if raw_confidence is None:
            return disparity, None
        return disparity, self._finite(unpad(raw_confidence, pad)[0, 0], "confidences")

    def _second_pass(self, left: np.ndarray, right: np.ndarray, raw: tuple[np.ndarray, np.ndarray | None],
                     net_size: tuple[int, int], timings: dict[str, float],
                     ) -> tuple[tuple[np.ndarray, np.ndarray | None], tuple[int, int]]:
        """``raw`` and ``net_size`` again where the first pass's disparities reach ``target_disparity``; else the
        pair run again at the enlarged size (:func:`rresm_infer.padding.disparity_enlargement`) and that size."""
        # Past MAX_UPSCALE times the input an enlargement adds pixels and no detail (measured: a 160 x 128 pair
        # already at 4x lost 0.002 px over 8 synthetic pairs).
        most = min(MAX_DISPARITY_ENLARGEMENT, MAX_UPSCALE * left.shape[1] / net_size[0])
        factor = disparity_enlargement(raw[0], self.target_disparity, net_size,  # type: ignore[arg-type]
                                       max_factor=max(1.0, most))
        if factor == 1.0:
            return raw, net_size
        size = (max(1, int(round(net_size[0] * factor))), max(1, int(round(net_size[1] * factor))))
        log.info("disparities below target_disparity %g px at %dx%d: ran again at %dx%d (%.2fx)",
                 self.target_disparity, *net_size, *size, factor)
        return self._run_at(left, right, size, timings), size

    def _refined_up(self, left: np.ndarray, right: np.ndarray, raw: tuple[np.ndarray, np.ndarray | None],
                    levels: tuple[tuple[int, int], ...], snap_pixels: int, timings: dict[str, float],
                    ) -> tuple[np.ndarray, np.ndarray | None]:
        """The network's (disparity, confidence or None) refined up the pyramid ``levels`` to the input's size
        (``cascade.refine_up``). The confidence is the network's, upsampled, times the last level's photometric
        agreement: the views are checked again where the disparity was last moved."""
        raw_disparity, raw_confidence = raw
        cascaded = refine_up(left, right, raw_disparity, levels, timings, color_order=self.color_order,
                             snap_pixels=snap_pixels)
        if raw_confidence is None:
            return cascaded.disparity, None
        size = (left.shape[1], left.shape[0])
        return cascaded.disparity, resize_confidence(raw_confidence, size) * cascaded.agreement

    @staticmethod
    def _input_resolution(raw: tuple[np.ndarray, np.ndarray | None],
                          size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray | None]:
        """The network's (disparity, confidence or None) resized to the input's (width, height)."""
        raw_disparity, raw_confidence = raw
        disparity = resize_disparity(raw_disparity, size)
        if raw_confidence is None:
            return disparity, None
        return disparity, resize_confidence(raw_confidence, size)

    def network_size(self, width: int, height: int) -> tuple[int, int]:
        """(width, height) the network runs at for input images of ``width`` x ``height``: the input (enlarged
        where small, ``min_network_side``) times ``scale``, or shrunk to the preset's or the latency's pixels."""
        return budget_size(network_size(width, height, self.scale, self.min_network_side),
                           self.preset_for(width, height).network_pixels)

    def preset_for(self, width: int, height: int) -> Preset:
        """The preset in force for this input size: the named one, the latency budget's choice, or (an explicit
        ``scale``) no bound on the network and every level refined."""
        if self.latency_ms is not None:
            return self._latency_preset(width, height)
        return Preset(None) if self.preset is None else PRESETS[self.preset]

    def _finite(self, net_map: np.ndarray, what: str) -> np.ndarray:
        """The network's map, or an InferenceError naming the model where any value is NaN or infinite."""
        if not np.all(np.isfinite(net_map)):
            bad = int(np.count_nonzero(~np.isfinite(net_map)))
            raise InferenceError(f"model output has {bad} non-finite {what} of {net_map.size}", self.model_path)
        return net_map

    def _geometry(
        self, rect: StereoRectifier | None, w: int, h: int
    ) -> tuple[float | None, float | None, float, np.ndarray | None]:
        """(focal px, baseline mm, doffs px, Q) of the rectified frame: the rectifier's (doffs 0: CALIB_ZERO_DISPARITY),
        the rectified pair's, or None for none."""
        if rect is not None:
            return rect.focal_px, rect.baseline_mm, 0.0, rect.Q
        g = self._rectified
        if g is None:
            return None, None, 0.0, None
        cx = (w - 1) / 2.0 if g.cx is None else g.cx
        cy = (h - 1) / 2.0 if g.cy is None else g.cy
        return g.focal_px, g.baseline_mm, g.doffs_px, q_matrix(g.focal_px, g.baseline_mm, cx, cy, g.doffs_px)

