"""An onnxruntime session for an RRESM stereo graph, with the graph contract checked on load.

Contract: inputs ``left`` and ``right`` float32 [N, 3, H, W] RGB in [0, 1], output ``disparity`` float32
[N, 1, H, W] in pixels (left view); H and W multiples of metadata ``pad_multiple``.
"""
from __future__ import annotations

import hashlib
import json
import logging
from collections.abc import Sequence
from importlib.resources import files
from pathlib import Path
from types import MappingProxyType
from typing import Mapping

import numpy as np
import onnxruntime as ort

from .errors import InferenceError, ModelError, ProviderError

log = logging.getLogger(__name__)

INPUT_NAMES = ("left", "right")
OUTPUT_NAME = "disparity"
_PROVIDER_ALIASES = {
    "cpu": "CPUExecutionProvider",
    "cuda": "CUDAExecutionProvider",
    "tensorrt": "TensorrtExecutionProvider",
}
_AUTO_PREFERENCE = ("TensorrtExecutionProvider", "CUDAExecutionProvider", "CPUExecutionProvider")
_ONNX_MAGIC_MIN_BYTES = 16


def resolve_providers(providers: str | Sequence[str]) -> tuple[list[str], str | None]:
    """The provider list to hand to onnxruntime, and the one that must end up first (None for "auto")."""
    available = ort.get_available_providers()
    if isinstance(providers, str):
        key = providers.lower()
        if key == "auto":
            return [p for p in _AUTO_PREFERENCE if p in available], None
        if key not in _PROVIDER_ALIASES:
            raise ProviderError(f"unknown provider {providers!r}; use auto, cpu, cuda, tensorrt or a list")
        requested = [_PROVIDER_ALIASES[key]]
    else:
        requested = [_PROVIDER_ALIASES.get(p.lower(), p) for p in providers]
        if not requested:
            raise ProviderError("the provider list is empty")
    missing = [p for p in requested if p not in available]
    if missing:
        raise ProviderError(
            f"execution provider {', '.join(missing)} is not available in this onnxruntime "
            f"(available: {', '.join(available)})"
        )
    if "CPUExecutionProvider" not in requested:
        requested.append("CPUExecutionProvider")  # the fallback for ops the accelerator lacks
    return requested, requested[0]


class StereoSession:
    """Loads and checks an RRESM ONNX graph; ``run`` is safe to call from many threads at once."""

    def __init__(
        self,
        path: str | Path,
        providers: str | Sequence[str] = "auto",
        intra_op_threads: int | None = None,
    ) -> None:
        self.path = Path(path)
        _check_file(self.path)
        provider_list, required = resolve_providers(providers)
        options = ort.SessionOptions()
        if intra_op_threads is not None:
            options.intra_op_num_threads = int(intra_op_threads)
        options.log_severity_level = 3  # onnxruntime's own warnings go to stderr unasked; we report ours
        try:
            self._session = ort.InferenceSession(str(self.path), sess_options=options, providers=provider_list)
        except Exception as e:  # onnxruntime raises its own pybind types (InvalidProtobuf, Fail, ...)
            raise ModelError(f"onnxruntime cannot load the model ({_first_line(e)})", self.path) from None
        self.providers: tuple[str, ...] = tuple(self._session.get_providers())
        if required is not None and (not self.providers or self.providers[0] != required):
            raise ProviderError(
                f"asked for {required} but onnxruntime fell back to {', '.join(self.providers)}", self.path
            )
        if required is None:
            log.info("%s: running on %s", self.path, ", ".join(self.providers))
        self._check_contract()
        self.metadata: Mapping[str, str] = MappingProxyType(dict(self._session.get_modelmeta().custom_metadata_map))
        self.pad_multiple = self._int_metadata("pad_multiple")
        self.max_disparity = self._int_metadata("max_disparity")
        for key, expected in (("input_color_order", "RGB"), ("input_range", "0..1")):
            value = self.metadata.get(key)
            if value is not None and value != expected:
                raise ModelError(f"metadata {key} is {value!r}; this runtime feeds {expected!r}", self.path)

    @property
    def model_name(self) -> str | None:
        return self.metadata.get("model_name")

    @property
    def model_version(self) -> str | None:
        return self.metadata.get("model_version")

    def _check_contract(self) -> None:
        inputs = {i.name: i for i in self._session.get_inputs()}
        outputs = {o.name: o for o in self._session.get_outputs()}
        if sorted(inputs) != sorted(INPUT_NAMES):
            raise ModelError(f"graph inputs are {sorted(inputs)}, expected ['left', 'right']", self.path)
        if OUTPUT_NAME not in outputs:
            raise ModelError(f"graph outputs are {sorted(outputs)}, expected 'disparity'", self.path)
        for name in INPUT_NAMES:
            _check_arg(inputs[name], channels=3, path=self.path)
        _check_arg(outputs[OUTPUT_NAME], channels=1, path=self.path)

    def _int_metadata(self, key: str) -> int:
        raw = self.metadata.get(key)
        if raw is None:
            raise ModelError(f"metadata {key} is missing", self.path)
        try:
            value = int(raw)
        except ValueError:
            raise ModelError(f"metadata {key} must be an integer, got {raw!r}", self.path) from None
        if value < 1:
            raise ModelError(f"metadata {key} must be positive, got {value}", self.path)
        return value

    def warmup(self, height: int, width: int) -> None:
        """One run at this size so the first real frame does not pay for allocation and kernel selection."""
        zeros = np.zeros((1, 3, height, width), dtype=np.float32)
        self.run(zeros, zeros)

    def run(self, left: np.ndarray, right: np.ndarray) -> np.ndarray:
        """N x 3 x H x W float32 RGB [0, 1] pair -> N x 1 x H x W float32 disparity."""
        for name, x in (("left", left), ("right", right)):
            if x.dtype != np.float32 or x.ndim != 4 or x.shape[1] != 3:
                raise InferenceError(f"{name} must be float32 N x 3 x H x W, got {x.dtype} {x.shape}")
            if x.shape[2] % self.pad_multiple or x.shape[3] % self.pad_multiple:
                raise InferenceError(f"{name} H and W must be multiples of {self.pad_multiple}, got {x.shape}")
        if left.shape != right.shape:
            raise InferenceError(f"left {left.shape} and right {right.shape} differ")
        try:
            (disparity,) = self._session.run([OUTPUT_NAME], {"left": left, "right": right})
        except Exception as e:
            raise InferenceError(f"onnxruntime run failed ({_first_line(e)})", self.path) from None
        expected = (left.shape[0], 1, left.shape[2], left.shape[3])
        if disparity.shape != expected:
            raise InferenceError(f"model returned disparity of shape {disparity.shape}, expected {expected}", self.path)
        return disparity.astype(np.float32, copy=False)


def _check_file(path: Path) -> None:
    if not path.is_file():
        raise ModelError("model file not found", path)
    size = path.stat().st_size
    if size < _ONNX_MAGIC_MIN_BYTES:
        raise ModelError(f"model file is empty or truncated ({size} bytes)", path)


def _check_arg(arg: ort.NodeArg, channels: int, path: Path) -> None:
    if arg.type != "tensor(float)":
        raise ModelError(f"{arg.name} must be a float32 tensor, got {arg.type}", path)
    shape = arg.shape
    if shape is None or len(shape) != 4:
        raise ModelError(f"{arg.name} must have rank 4 [N, C, H, W], got shape {shape}", path)
    if isinstance(shape[1], int) and shape[1] != channels:
        raise ModelError(f"{arg.name} must have {channels} channel(s), got {shape[1]}", path)


def _first_line(e: BaseException) -> str:
    text = str(e).strip()
    return text.splitlines()[0] if text else type(e).__name__


DEFAULT_MODEL_FILE = "rresm_default.onnx"
DEFAULT_MODEL_CARD = "rresm_default.json"


def models_folder() -> Path:
    """Where the shipped model lives: the ``rresm_infer.models`` package when installed, else ``<repo>/models``."""
    fallback = Path(__file__).resolve().parents[1] / "models"
    try:
        # Joining a name first: for a namespace package files() gives a MultiplexedPath, whose str() is no path,
        # while its joinpath() returns a real one.
        probe = files("rresm_infer.models") / DEFAULT_MODEL_CARD
    except ModuleNotFoundError:
        return fallback
    folder = Path(str(probe)).parent
    return folder if folder.is_dir() else fallback


def default_model_path() -> Path:
    """The default model, checked against the sha256 and size in its model card."""
    folder = models_folder()
    onnx_path, card_path = folder / DEFAULT_MODEL_FILE, folder / DEFAULT_MODEL_CARD
    if not onnx_path.is_file():
        raise ModelError(
            f"no default model is installed (expected {DEFAULT_MODEL_FILE}); give a model path (--model)", folder
        )
    verify_against_card(onnx_path, card_path)
    return onnx_path


def verify_against_card(onnx_path: Path, card_path: Path) -> None:
    """Raise ModelError unless ``onnx_path`` has the sha256 (and size) that the model card records for it."""
    try:
        card = json.loads(card_path.read_text(encoding="utf-8"))
        entry = card["files"][onnx_path.name]
        expected_sha, expected_bytes = str(entry["sha256"]).lower(), entry.get("bytes")
    except FileNotFoundError:
        raise ModelError("model card is missing; cannot verify the model", card_path) from None
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise ModelError(
            f"model card has no usable files.{onnx_path.name}.sha256 ({type(e).__name__}: {e})", card_path
        ) from None
    size = onnx_path.stat().st_size
    if expected_bytes is not None and int(expected_bytes) != size:
        raise ModelError(
            f"model is {size} bytes, its card says {expected_bytes}: incomplete or replaced file", onnx_path
        )
    digest = hashlib.sha256()
    with open(onnx_path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            digest.update(chunk)
    if digest.hexdigest() != expected_sha:
        raise ModelError(f"sha256 {digest.hexdigest()} does not match the model card ({expected_sha})", onnx_path)
