"""rresm-infer: depth in millimetres from a stereo endoscope.

    from rresm_infer import DepthEstimator
    result = DepthEstimator("model.onnx", "endoscope_calibration.yaml").predict("left.png", "right.png")
    result.depth  # float32 mm, NaN where invalid

The heavy classes load on first use, so ``import rresm_infer`` (e.g. for the errors) pulls in neither
onnxruntime nor OpenCV.
"""
from __future__ import annotations

from importlib import import_module
from typing import TYPE_CHECKING, Any

from .errors import CalibrationError, ImageError, InferenceError, ModelError, ProviderError, RRESMError

__version__ = "0.1.0"

_LAZY = {
    "DepthEstimator": "estimator",
    "StereoResult": "result",
    "StereoCalibration": "calibration",
    "RectifiedCalibration": "calibration",
    "read_calibration": "calibration",
    "StereoRectifier": "rectification",
    "StereoSession": "session",
    "OutputError": "formats",
    "iter_stereo_video": "stream",
    "WarmStart": "warm_start",
}

__all__ = [
    "RRESMError", "CalibrationError", "ImageError", "ModelError", "ProviderError", "InferenceError",
    *_LAZY,
]

if TYPE_CHECKING:
    from .calibration import RectifiedCalibration, StereoCalibration, read_calibration
    from .estimator import DepthEstimator
    from .formats import OutputError
    from .rectification import StereoRectifier
    from .result import StereoResult
    from .session import StereoSession
    from .stream import iter_stereo_video
    from .warm_start import WarmStart


def __getattr__(name: str) -> Any:
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module 'rresm_infer' has no attribute {name!r}")
    value = getattr(import_module(f".{module}", __name__), name)
    globals()[name] = value
    return value
