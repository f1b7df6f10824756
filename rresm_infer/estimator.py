"""The SDK's front door: a stereo pair in, disparity and depth in millimetres out.

Without a calibration the inputs are taken as already rectified. Depth then needs ``focal_px`` and ``baseline_mm``;
without them ``StereoResult.depth`` is None (disparity is still returned) and the result carries a warning, so a
caller never gets depth in made-up units.
"""
from __future__ import annotations

import logging
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from types import MappingProxyType
from typing import Mapping

import numpy as np

from .alignment import AlignmentCheck, check_alignment
from .calibration import StereoCalibration
from .depth import depth_from_disparity, points_from_disparity, q_matrix, valid_disparity
from .errors import CalibrationError, ImageError, InferenceError
from .images import check_color_order, convert_color_order, load_pair
from .padding import pad_to_multiple, padding_for, resize_disparity, resize_image, scaled_size, unpad
from .rectification import StereoRectifier
from .session import default_model_path, open_session

log = logging.getLogger(__name__)

ImageSource = str | Path | np.ndarray
# Below this share of pixels with a depth the result is more likely a failure (wrong calibration, swapped
# cameras, lens covered) than a scene.
_LOW_VALID_FRACTION = 0.2


def _frozen(a: np.ndarray | None) -> np.ndarray | None:
    if a is not None:
        a.setflags(write=False)
    return a


@dataclass(frozen=True, eq=False)
class StereoResult:
    """One pair's output. Arrays are read-only; every map is on the rectified-left grid at input resolution."""

    disparity: np.ndarray  # float32 px, left view
    depth: np.ndarray | None  # float32 mm, NaN where invalid; None without calibration or focal/baseline
    valid: np.ndarray  # bool, where depth (or disparity, without depth) can be trusted
    rectified_left: np.ndarray  # uint8 H x W x 3 in the estimator's colour order
    rectified_right: np.ndarray
    Q: np.ndarray | None  # 4 x 4 reprojection matrix, None when depth is None
    focal_px: float | None
    baseline_mm: float | None
    providers: tuple[str, ...]
    timings: Mapping[str, float]  # ms per stage: rectify, alignment (when checked), preprocess, inference, depth
    warnings: tuple[str, ...]
    color_order: str = "BGR"
    alignment: AlignmentCheck | None = None  # None when the estimator was built with alignment_check=False
    _rectifier: StereoRectifier | None = field(default=None, repr=False)

    def depth_original(self) -> np.ndarray | None:
        """Depth (Z of the original left camera, mm) resampled onto the original distorted left pixel grid.

        This is the grid the SCARED ground truth is on. Without a calibration the input grid is the rectified one,
        so this is ``depth`` itself.
        """
        if self.depth is None:
            return None
        if self._rectifier is None:
            return self.depth.copy()
        return self._rectifier.depth_to_original(self.depth)

    def points(self) -> np.ndarray:
        """N x 3 float32 points in mm (rectified-left camera frame) of the valid pixels, row-major order."""
        if self.Q is None:
            raise CalibrationError("no calibration and no focal_px/baseline_mm given: there is no 3-D geometry")
        return points_from_disparity(self.disparity, self.Q, self.valid)

    def point_colors(self) -> np.ndarray:
        """N x 3 uint8 RGB colours matching :meth:`points`."""
        rgb = convert_color_order(self.rectified_left, self.color_order, "RGB")
        return np.ascontiguousarray(rgb[self.valid])


class DepthEstimator:
    """Loads a model once; ``predict`` may be called from many threads at once on one estimator.

    ``alignment_check`` (default on, a few ms per pair) measures the vertical misalignment of the rectified pair
    and adds a warning to the result (and the log) when the rows disagree: the calibration does not fit the images.

    Warm-up: ``warmup=True`` (or a ``warmup_size=(height, width)``, which implies it) runs :meth:`warmup` at
    construction; it needs an image size, from ``warmup_size`` or else the calibration's, and raises
    CalibrationError when neither is known. Without it the first ``predict`` at each size pays the warm-up.

    GPU: ``providers="cuda"`` runs CUDA with IO binding; ``"tensorrt"`` runs TensorRT with CUDA and CPU fallbacks,
    fp16 unless ``trt_fp16_enable=False``, engines cached in ``trt_engine_cache_path`` (default
    ``~/.cache/rresm_infer/trt``). ``io_binding`` overrides the default (on for CUDA and TensorRT, off for CPU).

    OpenVINO (``pip install 'rresm-infer[openvino]'``): ``providers="openvino"`` runs the same graph through
    OpenVINO's CPU runtime in f32, ``"openvino-bf16"`` in bf16 (faster, less exact: see the README's Speed section);
    ``intra_op_threads`` sets its thread count. Neither is ever chosen by ``"auto"``.
    """

    def __init__(
        self,
        model: str | Path | None = None,
        calibration: str | Path | StereoCalibration | None = None,
        providers: str | Sequence[str] = "auto",
        alpha: float = -1.0,
        scale: float = 1.0,
        color_order: str = "BGR",
        warmup: bool = False,
        *,
        warmup_size: tuple[int, int] | None = None,
        focal_px: float | None = None,
        baseline_mm: float | None = None,
        intra_op_threads: int | None = None,
        alignment_check: bool = True,
        trt_fp16_enable: bool = True,
        trt_engine_cache_path: str | Path | None = None,
        io_binding: bool | None = None,
    ) -> None:
        self.alignment_check = bool(alignment_check)
        self.color_order = check_color_order(color_order)
        if not (0 < scale <= 1):
            raise ValueError(f"scale must be in (0, 1], got {scale}")
        self.scale = float(scale)
        self.alpha = float(alpha)
        if calibration is not None and not isinstance(calibration, StereoCalibration):
            calibration = StereoCalibration.from_file(calibration)
        self.calibration: StereoCalibration | None = calibration
        if (focal_px is None) != (baseline_mm is None):
            raise ValueError("give both focal_px and baseline_mm, or neither")
        if calibration is not None and focal_px is not None:
            raise ValueError("focal_px/baseline_mm are for rectified inputs; with a calibration they come from it")
        if focal_px is not None and (focal_px <= 0 or baseline_mm <= 0):  # type: ignore[operator]
            raise ValueError("focal_px and baseline_mm must be positive")
        self.focal_px, self.baseline_mm = focal_px, baseline_mm
        self.model_path = Path(model) if model is not None else default_model_path(providers)
        self.session = open_session(
            self.model_path, providers=providers, intra_op_threads=intra_op_threads,
            trt_fp16_enable=trt_fp16_enable, trt_engine_cache_path=trt_engine_cache_path, io_binding=io_binding,
        )
        self._rectifiers: dict[tuple[int, int], StereoRectifier] = {}
        self._lock = threading.Lock()
        if warmup or warmup_size is not None:
            self.warmup(warmup_size)

    @property
    def providers(self) -> tuple[str, ...]:
        return self.session.providers

    def rectifier(self, image_size: tuple[int, int]) -> StereoRectifier:
        """The (cached) rectifier for this (width, height); requires a calibration."""
        if self.calibration is None:
            raise CalibrationError("no calibration was given")
        with self._lock:
            rect = self._rectifiers.get(image_size)
            if rect is None:
                rect = StereoRectifier(self.calibration, image_size, alpha=self.alpha)
                self._rectifiers[image_size] = rect
            return rect

    def warmup(self, image_size: tuple[int, int] | None = None) -> None:
        """Build the rectification maps and run the network once for input images of ``image_size``.

        ``image_size`` is (height, width) of the input images, as ``image.shape[:2]``; None takes the calibration's
        image size. Safe to call while other threads predict.
        """
        calib = self.calibration
        calib_size = None if calib is None else calib.image_size  # (width, height)
        if image_size is None:
            if calib is None or calib_size is None:
                where = "no calibration was given" if calib is None else f"calibration {calib.source} has no image size"
                raise CalibrationError(f"warm-up needs the input image size: {where}; pass (height, width)")
            w, h = calib_size
        else:
            if len(image_size) != 2 or not all(isinstance(v, (int, np.integer)) and v > 0 for v in image_size):
                raise ValueError(f"warm-up size must be (height, width), positive integers; got {image_size!r}")
            h, w = (int(v) for v in image_size)
            if calib_size is not None and calib_size != (w, h):
                raise ImageError(f"warm-up size is {w}x{h} but the calibration {calib.source} is for "
                                 f"{calib_size[0]}x{calib_size[1]}")
        if calib is not None:
            self.rectifier((w, h))
        nw, nh = scaled_size(w, h, self.scale)
        pad = padding_for(nh, nw, self.session.pad_multiple)
        self.session.warmup(nh + pad.bottom, nw + pad.right)  # the padded size predict will feed

    def predict(self, left: ImageSource, right: ImageSource) -> StereoResult:
        timings: dict[str, float] = {}
        warnings: list[str] = []
        left_img, right_img = load_pair(left, right, self.color_order)
        h, w = left_img.shape[:2]
        if self.calibration is not None and self.calibration.image_size not in (None, (w, h)):
            cw, ch = self.calibration.image_size
            raise ImageError(
                f"images are {w}x{h} but the calibration {self.calibration.source} is for {cw}x{ch}",
                left if not isinstance(left, np.ndarray) else None,
            )

        t0 = time.perf_counter()
        rect: StereoRectifier | None = None
        if self.calibration is not None:
            rect = self.rectifier((w, h))
            left_r, right_r = rect.rectify(left_img, right_img)
        else:
            # Copies: the result freezes its arrays, and these may be the caller's own.
            left_r, right_r = left_img.copy(), right_img.copy()
        t1 = time.perf_counter()
        timings["rectify"] = (t1 - t0) * 1e3
        window = rect.valid_left() if rect is not None else None
        alignment: AlignmentCheck | None = None
        if self.alignment_check:
            alignment = check_alignment(left_r, right_r, window)
            message = alignment.warning()
            if message is not None:
                warnings.append(message)
                log.warning("%s: %s", left if not isinstance(left, np.ndarray) else "pair", message)
            t1b = time.perf_counter()
            timings["alignment"] = (t1b - t1) * 1e3
            t1 = t1b

        net_size = scaled_size(w, h, self.scale)
        batch_l, pad = pad_to_multiple(self._to_network(left_r, net_size), self.session.pad_multiple)
        batch_r, _ = pad_to_multiple(self._to_network(right_r, net_size), self.session.pad_multiple)
        t2 = time.perf_counter()
        timings["preprocess"] = (t2 - t1) * 1e3

        raw = self.session.run(batch_l, batch_r)
        t3 = time.perf_counter()
        timings["inference"] = (t3 - t2) * 1e3
        net_disparity = unpad(raw, pad)[0, 0]  # the padded border is not ours to judge
        if not np.all(np.isfinite(net_disparity)):
            bad = int(np.count_nonzero(~np.isfinite(net_disparity)))
            raise InferenceError(
                f"model output has {bad} non-finite disparities of {net_disparity.size}", self.model_path
            )

        disparity = resize_disparity(net_disparity, (w, h))
        # max_disparity is in network pixels; at input resolution it grows with the same width ratio.
        max_disp = self.session.max_disparity * (w / net_size[0])
        valid = valid_disparity(disparity, max_disp, window)
        depth, Q, focal, baseline = None, None, None, None
        if rect is not None:
            focal, baseline, Q = rect.focal_px, rect.baseline_mm, rect.Q
        elif self.focal_px is not None:
            focal, baseline = self.focal_px, self.baseline_mm
            Q = q_matrix(focal, baseline, (w - 1) / 2.0, (h - 1) / 2.0)
        if focal is not None:
            depth = depth_from_disparity(disparity, focal, baseline, valid)
        else:
            warnings.append("no calibration and no focal_px/baseline_mm: depth not computed, disparity only")
        timings["depth"] = (time.perf_counter() - t3) * 1e3

        fraction = float(valid.mean())
        if fraction < _LOW_VALID_FRACTION:
            warnings.append(
                f"only {fraction:.0%} of pixels have a valid disparity; check the calibration and the left/right order"
            )
        saturated = float(np.mean(disparity >= max_disp))
        if saturated > 0.01:
            warnings.append(f"{saturated:.1%} of disparities reach max_disparity {max_disp:g} px: scene too close")

        return StereoResult(
            disparity=_frozen(disparity.astype(np.float32, copy=False)),
            depth=_frozen(depth),
            valid=_frozen(valid),
            rectified_left=_frozen(left_r),
            rectified_right=_frozen(right_r),
            Q=_frozen(None if Q is None else np.array(Q, dtype=np.float64)),
            focal_px=focal,
            baseline_mm=baseline,
            providers=self.providers,
            timings=MappingProxyType(timings),
            warnings=tuple(warnings),
            color_order=self.color_order,
            alignment=alignment,
            _rectifier=rect,
        )

    def _to_network(self, image: np.ndarray, size: tuple[int, int]) -> np.ndarray:
        """uint8 H x W x 3 (estimator order) -> float32 1 x 3 x h x w RGB in [0, 1]."""
        rgb = convert_color_order(resize_image(image, size), self.color_order, "RGB")
        return (np.transpose(rgb, (2, 0, 1))[None].astype(np.float32)) / np.float32(255.0)
