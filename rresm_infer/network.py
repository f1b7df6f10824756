"""The graph contract every runtime's session follows, and what both sessions share to check it.

Contract: inputs ``left`` and ``right`` float32 [N, 3, H, W] RGB in [0, 1], output ``disparity`` float32
[N, 1, H, W] in pixels (left view) and, in graphs exported since the confidence map, ``confidence`` float32
[N, 1, H, W] in [0, 1] (metadata ``confidence_definition`` says what it is; older graphs without it still load,
and give None); H and W multiples of metadata ``pad_multiple``. ``session`` (onnxruntime) and ``openvino_session``
import this module and not each other, except where ``session.open_session`` picks OpenVINO's. Also the tensors an
image becomes on the way in (``to_network``) and what a run's maps become on the way out.
"""
from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Mapping, NamedTuple

import cv2
import numpy as np

from .errors import InferenceError, ModelError
from .formats import require_regular_file
from .images import convert_color_order
from .memory import check_fits_in_memory
from .padding import resize_image

INPUT_NAMES = ("left", "right")
OUTPUT_NAME = "disparity"
CONFIDENCE_NAME = "confidence"  # optional second output
_ONNX_MAGIC_MIN_BYTES = 16
# A graph's padding multiple above this is no RRESM graph (the shipped one pads to 32): 100000 would pad every
# frame to 100000 x 100000, a 112 GiB input.
MAX_PAD_MULTIPLE = 256


class NetworkOutput(NamedTuple):
    """One run's maps: disparity N x 1 x H x W float32 px; confidence the same shape in [0, 1], or None for a
    graph without that output."""

    disparity: np.ndarray
    confidence: np.ndarray | None


class NetworkSession:
    """What a session of either runtime offers the estimator: the graph's metadata (``model_name``,
    ``model_version``, ...), ``run_outputs`` (each runtime's own) and ``run`` and ``warmup`` in its terms."""

    metadata: Mapping[str, str]

    @property
    def model_name(self) -> str | None:
        return self.metadata.get("model_name")

    @property
    def model_version(self) -> str | None:
        return self.metadata.get("model_version")

    def run_outputs(self, left: np.ndarray, right: np.ndarray) -> NetworkOutput:
        """N x 3 x H x W float32 RGB [0, 1] pair -> the disparity and (where the graph has it) the confidence."""
        raise NotImplementedError

    def run(self, left: np.ndarray, right: np.ndarray) -> np.ndarray:
        """N x 3 x H x W float32 RGB [0, 1] pair -> N x 1 x H x W float32 disparity."""
        return self.run_outputs(left, right).disparity

    def warmup(self, height: int, width: int) -> None:
        """One run at this (padded) network size, so the first real frame does not pay for allocation, cuDNN's
        algorithm search, a TensorRT engine build or OpenVINO's compilation at that shape. Without it the first
        ``run`` pays instead."""
        zeros = np.zeros((1, 3, height, width), dtype=np.float32)
        self.run(zeros, zeros)


def checked_output(maps: Sequence[np.ndarray], shape: tuple[int, ...], path: Path | None = None) -> NetworkOutput:
    """A run's [disparity] or [disparity, confidence] as float32 N x 1 x H x W for an N x 3 x H x W input, or an
    InferenceError naming the model."""
    expected = (shape[0], 1, shape[2], shape[3])
    for name, m in zip((OUTPUT_NAME, CONFIDENCE_NAME), maps):
        if m.shape != expected:
            raise InferenceError(f"model returned {name} of shape {m.shape}, expected {expected}", path)
    disparity = maps[0].astype(np.float32, copy=False)
    return NetworkOutput(disparity, maps[1].astype(np.float32, copy=False) if len(maps) > 1 else None)


def check_pair(left: np.ndarray, right: np.ndarray, pad_multiple: int, max_disparity: int,
               path: Path | None = None) -> None:
    """A network input pair as the graph contract wants it and that fits in memory, or an InferenceError."""
    for name, x in (("left", left), ("right", right)):
        if x.dtype != np.float32 or x.ndim != 4 or x.shape[1] != 3:
            raise InferenceError(f"{name} must be float32 N x 3 x H x W, got {x.dtype} {x.shape}")
        if x.shape[2] % pad_multiple or x.shape[3] % pad_multiple:
            raise InferenceError(f"{name} H and W must be multiples of {pad_multiple}, got {x.shape}")
    if left.shape != right.shape:
        raise InferenceError(f"left {left.shape} and right {right.shape} differ")
    check_fits_in_memory(left.shape[2], left.shape[3], max_disparity, path, batch=left.shape[0])


def int_metadata(metadata: Mapping[str, str], key: str, path: Path, maximum: int | None = None) -> int:
    """A positive integer (at most ``maximum``) from the graph's metadata, or a ModelError naming the file."""
    raw = metadata.get(key)
    if raw is None:
        raise ModelError(f"metadata {key} is missing", path)
    try:
        value = int(raw) if len(raw) <= 20 else None
    except ValueError:
        value = None
    if value is None:
        raise ModelError(f"metadata {key} must be an integer, got {raw[:40]!r}", path) from None
    if value < 1:
        raise ModelError(f"metadata {key} must be positive, got {value}", path)
    if maximum is not None and value > maximum:
        raise ModelError(f"metadata {key} is {value}, more than any RRESM graph uses ({maximum})", path)
    return value


def check_metadata(metadata: Mapping[str, str], path: Path) -> None:
    """The input convention the graph declares must be the one this runtime feeds."""
    for key, expected in (("input_color_order", "RGB"), ("input_range", "0..1")):
        value = metadata.get(key)
        if value is not None and value != expected:
            raise ModelError(f"metadata {key} is {value!r}; this runtime feeds {expected!r}", path)


def check_model_file(path: Path) -> None:
    """A regular file of a plausible size: a directory, FIFO or /dev/zero is named as what it is."""
    size = require_regular_file(path, ModelError, "model").st_size
    if size < _ONNX_MAGIC_MIN_BYTES:
        raise ModelError(f"model file is empty or truncated ({size} bytes)", path)


def first_line(e: BaseException) -> str:
    text = str(e).strip()
    return text.splitlines()[0] if text else type(e).__name__


def to_network(image: np.ndarray, size: tuple[int, int], color_order: str) -> np.ndarray:
    """uint8 H x W x 3 in ``color_order`` -> float32 1 x 3 x h x w RGB in [0, 1] at ``size`` (width, height)."""
    rgb = convert_color_order(resize_image(image, size), color_order, "RGB")
    return (np.transpose(rgb, (2, 0, 1))[None].astype(np.float32)) / np.float32(255.0)


def run_network(session, left: np.ndarray, right: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
    """(disparity, confidence or None) from the session; a stand-in with ``run`` alone (the benchmark's PyTorch
    session) gives no confidence."""
    run_outputs = getattr(session, "run_outputs", None)
    if run_outputs is None:
        return session.run(left, right), None
    out = run_outputs(left, right)
    return out.disparity, out.confidence


def resize_confidence(confidence: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """The network-resolution confidence on the (width, height) input grid, bilinearly, clipped to [0, 1]."""
    if confidence.shape[::-1] != tuple(size):
        confidence = cv2.resize(confidence, size, interpolation=cv2.INTER_LINEAR)
    return np.clip(confidence, 0.0, 1.0).astype(np.float32, copy=False)
