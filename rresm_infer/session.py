"""An onnxruntime session for an RRESM stereo graph, with the graph contract (``network.py``) checked on load; the
shipped model's files and card; and ``open_session``, which picks this runtime or OpenVINO's (``openvino_session``).
"""
from __future__ import annotations

import hashlib
import json
import logging
import re
from collections.abc import Sequence
from importlib.resources import files
from pathlib import Path
from types import MappingProxyType
from typing import Mapping, NamedTuple

import numpy as np

from .errors import InferenceError, ModelError, ProviderError
from .formats import c_stderr_captured, library_said
from .network import (CONFIDENCE_NAME, INPUT_NAMES, MAX_PAD_MULTIPLE, OUTPUT_NAME, NetworkOutput, NetworkSession,
                      check_metadata, check_model_file, check_pair, checked_output, first_line, int_metadata)

log = logging.getLogger(__name__)
# onnxruntime prints its own coloured warnings and errors on stderr unasked, even on import (its telemetry's "Failed
# to persist telemetry device ID" where the home folder is not writable); every failure reaches the caller as one of
# our errors instead (4 = fatal only, for the sessions' options and the default logger: an error it logs is also
# raised, and said by that).
with c_stderr_captured() as _said_on_import:
    import onnxruntime as ort
if library_said("".join(_said_on_import)):
    log.debug("onnxruntime on import: %s", library_said("".join(_said_on_import)))
_ORT_LOG_SEVERITY = 4
ort.set_default_logger_severity(_ORT_LOG_SEVERITY)

_PROVIDER_ALIASES = {
    "cpu": "CPUExecutionProvider",
    "cuda": "CUDAExecutionProvider",
    "tensorrt": "TensorrtExecutionProvider",
}
_CPU, _CUDA, _TRT = "CPUExecutionProvider", "CUDAExecutionProvider", "TensorrtExecutionProvider"
# Not onnxruntime providers: these run the same graph through OpenVINO's CPU runtime (``openvino_session``), at the
# inference precision given.
OPENVINO_PROVIDERS = {"openvino": "f32", "openvino-bf16": "bf16"}
# Providers whose memory is on a CUDA device: IO binding puts the output there.
_CUDA_DEVICE_PROVIDERS = (_CUDA, _TRT)
# TensorRT engines are keyed by model, GPU and TensorRT version inside the folder, so one per-user folder serves all
# models; building a 1280x1024 engine takes minutes, loading a cached one seconds.
DEFAULT_TRT_ENGINE_CACHE_PATH = Path("~/.cache/rresm_infer/trt")
ProviderSpec = str | tuple[str, Mapping[str, object]]


class ProviderPlan(NamedTuple):
    """What to hand to ``ort.InferenceSession``, and the provider that must come first in ``get_providers()``."""

    providers: list[str]
    provider_options: list[dict[str, str]]
    required: str | None  # None for "auto": whatever it gets is logged, not enforced


def provider_defaults(
    name: str, *, trt_fp16_enable: bool = True, trt_engine_cache_path: str | Path | None = None
) -> dict[str, str]:
    """The SDK's provider_options for one execution provider (strings, as onnxruntime stores them)."""
    if name == _CUDA:
        # EXHAUSTIVE: a stream has one input size, so cuDNN's one-off search per shape (paid by the warm-up)
        # buys the fastest convolutions for every later frame. kSameAsRequested: the default arena doubles on
        # growth, which at 1280x1024 reserves far more than the model needs.
        return {"device_id": "0", "cudnn_conv_algo_search": "EXHAUSTIVE", "arena_extend_strategy": "kSameAsRequested"}
    if name == _TRT:
        cache = str(Path(trt_engine_cache_path or DEFAULT_TRT_ENGINE_CACHE_PATH).expanduser())
        return {
            "device_id": "0",
            "trt_fp16_enable": str(bool(trt_fp16_enable)),
            "trt_engine_cache_enable": "True",
            "trt_engine_cache_path": cache,
            # The timing cache speeds up engine builds for new shapes; without a path it lands in the working dir.
            "trt_timing_cache_enable": "True",
            "trt_timing_cache_path": cache,
        }
    return {}


def resolve_providers(
    providers: str | Sequence[ProviderSpec] = "auto",
    *,
    trt_fp16_enable: bool = True,
    trt_engine_cache_path: str | Path | None = None,
    available: Sequence[str] | None = None,
) -> ProviderPlan:
    """The (providers, provider_options) for ``ort.InferenceSession``; no session is made, nothing is written.

    "auto": CUDA where this onnxruntime has it, else CPU (where CUDA then cannot start, having no GPU,
    StereoSession builds on CPU and logs why). Never TensorRT: onnxruntime-gpu lists it as available
    whether or not the TensorRT libraries are installed. "tensorrt" is TensorRT with CUDA and CPU as fallbacks for
    the nodes TensorRT does not take; "cuda" is CUDA with CPU. A list takes aliases, onnxruntime names or
    (name, options) pairs whose options override the SDK's. ``available`` defaults to
    ``ort.get_available_providers()``.
    """
    available = list(ort.get_available_providers() if available is None else available)
    user_options: dict[str, Mapping[str, object]] = {}
    required: str | None
    if isinstance(providers, str):
        key = providers.lower()
        if key == "auto":
            names, required = ([_CUDA] if _CUDA in available else []), None
        elif key not in _PROVIDER_ALIASES:
            raise ProviderError(f"unknown provider {providers!r}; use auto, cpu, cuda, tensorrt, openvino, "
                                f"openvino-bf16 or a list")
        else:
            names = [_PROVIDER_ALIASES[key]]
            if names[0] == _TRT and _CUDA in available:
                names.append(_CUDA)
            required = names[0]
    else:
        names = []
        for spec in providers:
            name, options = (spec, {}) if isinstance(spec, str) else (spec[0], spec[1])
            name = _PROVIDER_ALIASES.get(name.lower(), name)
            names.append(name)
            user_options[name] = options
        if not names:
            raise ProviderError("the provider list is empty")
        required = names[0]
    missing = [p for p in names if p not in available]
    if missing:
        raise ProviderError(
            f"execution provider {', '.join(missing)} is not available in this onnxruntime "
            f"(available: {', '.join(available)})"
        )
    if _CPU not in names:
        names.append(_CPU)  # the fallback for ops the accelerator lacks
    options = [
        {**provider_defaults(n, trt_fp16_enable=trt_fp16_enable, trt_engine_cache_path=trt_engine_cache_path),
         **{str(k): str(v) for k, v in user_options.get(n, {}).items()}}
        for n in names
    ]
    return ProviderPlan(names, options, required)


class StereoSession(NetworkSession):
    """Loads and checks an RRESM ONNX graph; ``run`` is safe to call from many threads at once.

    ``io_binding`` (default: on when the session runs on CUDA or TensorRT) runs through an onnxruntime IOBinding:
    inputs bound from numpy, the output left on the device by the run and copied to the host once afterwards.
    ``trt_fp16_enable`` (default True) and ``trt_engine_cache_path`` (default ``~/.cache/rresm_infer/trt``) apply
    to the TensorRT provider only.
    """

    def __init__(
        self,
        path: str | Path,
        providers: str | Sequence[ProviderSpec] = "auto",
        intra_op_threads: int | None = None,
        *,
        trt_fp16_enable: bool = True,
        trt_engine_cache_path: str | Path | None = None,
        io_binding: bool | None = None,
    ) -> None:
        self.path = Path(path)
        check_model_file(self.path)
        plan = resolve_providers(
            providers, trt_fp16_enable=trt_fp16_enable, trt_engine_cache_path=trt_engine_cache_path
        )
        for name, opts in zip(plan.providers, plan.provider_options):
            if name == _TRT and opts.get("trt_engine_cache_path"):  # made here, not left to each onnxruntime version
                Path(opts["trt_engine_cache_path"]).mkdir(parents=True, exist_ok=True)
        options = ort.SessionOptions()
        if intra_op_threads is not None:
            options.intra_op_num_threads = int(intra_op_threads)
        options.log_severity_level = _ORT_LOG_SEVERITY
        # A memory pattern is one block planned per input shape and kept in the CPU arena: over many sizes the
        # arena holds their largest (docs/robustness.md), and on CPU the plan saves next to nothing.
        options.enable_mem_pattern = plan.providers[0] != _CPU
        self._session = self._create(options, plan)
        self.providers: tuple[str, ...] = tuple(self._session.get_providers())
        if plan.required is not None and (not self.providers or self.providers[0] != plan.required):
            raise ProviderError(
                f"asked for {plan.required} but onnxruntime fell back to {', '.join(self.providers)}", self.path
            )
        if plan.required is None:
            log.info("%s: running on %s", self.path, ", ".join(self.providers))
        first = self.providers[0] if self.providers else _CPU
        self.io_binding: bool = first in _CUDA_DEVICE_PROVIDERS if io_binding is None else bool(io_binding)
        device_id = int(dict(zip(plan.providers, plan.provider_options)).get(first, {}).get("device_id", "0"))
        self._output_device = ("cuda", device_id) if first in _CUDA_DEVICE_PROVIDERS else ("cpu", 0)
        self._check_contract()
        self.metadata: Mapping[str, str] = MappingProxyType(dict(self._session.get_modelmeta().custom_metadata_map))
        self.pad_multiple = int_metadata(self.metadata, "pad_multiple", self.path, MAX_PAD_MULTIPLE)
        self.max_disparity = int_metadata(self.metadata, "max_disparity", self.path)
        check_metadata(self.metadata, self.path)

    def _create(self, options: ort.SessionOptions, plan: ProviderPlan) -> ort.InferenceSession:
        """The session, with onnxruntime's own fallback off: it prints to stdout and, at run time, silently
        switches to CPU behind ``self.providers``. An accelerator that cannot start is told apart from a bad
        model by building the CPU session alone."""
        def make(providers: list[str], provider_options: list[dict[str, str]]) -> ort.InferenceSession:
            session = ort.InferenceSession(str(self.path), sess_options=options, providers=providers,
                                           provider_options=provider_options, enable_fallback=0)
            session.disable_fallback()  # for onnxruntime versions that ignore the keyword
            return session

        try:
            return make(plan.providers, plan.provider_options)
        except Exception as e:  # onnxruntime raises its own pybind types (InvalidProtobuf, Fail, ...)
            error = e
        if plan.providers != [_CPU]:
            options.enable_mem_pattern = False  # a CPU session, as above
            try:
                session = make([_CPU], [{}])
            except Exception:
                pass  # the model itself is bad: report the first error below
            else:
                accelerators = ", ".join(p for p in plan.providers if p != _CPU)
                if plan.required is not None:
                    raise ProviderError(f"{accelerators} could not start ({first_line(error)})", self.path)
                log.warning("%s: %s could not start (%s); running on CPU", self.path, accelerators,
                            first_line(error))
                return session
        raise ModelError(f"onnxruntime cannot load the model ({first_line(error)})", self.path) from None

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
        self.has_confidence = CONFIDENCE_NAME in outputs
        if self.has_confidence:
            _check_arg(outputs[CONFIDENCE_NAME], channels=1, path=self.path)
        self._outputs = [OUTPUT_NAME, CONFIDENCE_NAME] if self.has_confidence else [OUTPUT_NAME]

    def run_outputs(self, left: np.ndarray, right: np.ndarray) -> NetworkOutput:
        """N x 3 x H x W float32 RGB [0, 1] pair -> the disparity and (where the graph has it) the confidence."""
        check_pair(left, right, self.pad_multiple, self.max_disparity, self.path)
        try:
            if self.io_binding:
                maps = self._run_with_iobinding(left, right)
            else:
                maps = self._session.run(self._outputs, {"left": left, "right": right})
        except Exception as e:
            raise InferenceError(_run_failure(e), self.path) from None
        return checked_output(maps, left.shape, self.path)

    def _run_with_iobinding(self, left: np.ndarray, right: np.ndarray) -> list[np.ndarray]:
        # A new binding per call: an IOBinding holds its inputs and outputs, so one shared binding would mix up
        # concurrent calls. Binding the output to the device lets the provider write it where it computes it; the
        # one copy to the host comes after the run, not as a host allocation inside it.
        binding = self._session.io_binding()
        binding.bind_cpu_input("left", np.ascontiguousarray(left))
        binding.bind_cpu_input("right", np.ascontiguousarray(right))
        for name in self._outputs:
            binding.bind_output(name, *self._output_device)
        self._session.run_with_iobinding(binding)
        return binding.copy_outputs_to_cpu()


def open_session(
    path: str | Path,
    providers: str | Sequence[ProviderSpec] = "auto",
    intra_op_threads: int | None = None,
    **onnxruntime_options,
):
    """The session ``providers`` asks for: ``"openvino"`` / ``"openvino-bf16"`` an ``OpenVINOSession`` (OpenVINO's
    CPU runtime in f32 / bf16, ``intra_op_threads`` its thread count), anything else a ``StereoSession``, which
    takes ``onnxruntime_options`` (``trt_fp16_enable``, ``trt_engine_cache_path``, ``io_binding``)."""
    if isinstance(providers, str) and providers.lower() in OPENVINO_PROVIDERS:
        from .openvino_session import OpenVINOSession

        unset = {"trt_fp16_enable": (True,), "trt_engine_cache_path": (None,), "io_binding": (None, False)}
        misplaced = [k for k, v in onnxruntime_options.items() if v not in unset.get(k, ())]
        if misplaced:
            raise ProviderError(f"{', '.join(misplaced)} apply to onnxruntime's providers, not to {providers}")
        return OpenVINOSession(path, OPENVINO_PROVIDERS[providers.lower()], threads=intra_op_threads)
    return StereoSession(path, providers, intra_op_threads, **onnxruntime_options)


def _check_arg(arg: ort.NodeArg, channels: int, path: Path) -> None:
    if arg.type != "tensor(float)":
        raise ModelError(f"{arg.name} must be a float32 tensor, got {arg.type}", path)
    shape = arg.shape
    if shape is None or len(shape) != 4:
        raise ModelError(f"{arg.name} must have rank 4 [N, C, H, W], got shape {shape}", path)
    if isinstance(shape[1], int) and shape[1] != channels:
        raise ModelError(f"{arg.name} must have {channels} channel(s), got {shape[1]}", path)


# onnxruntime's allocation failure names its own source file and function before the size it could not get.
_ALLOCATION_FAILURE = re.compile(r"Failed to allocate memory for requested buffer of size (\d+)")


def _run_failure(e: BaseException) -> str:
    """Why a run failed, in words: out of memory said as such, anything else as onnxruntime's first line."""
    found = _ALLOCATION_FAILURE.search(str(e))
    if found is None:
        return f"onnxruntime run failed ({first_line(e)})"
    return (f"out of memory: the network could not allocate {int(found.group(1)) / 2**30:.2f} GiB more; use a "
            "smaller image or a faster preset")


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
    """The shipped model, checked against the sha256 and size in its model card. Every runtime loads this one graph:
    OpenVINO too, which would run the ConvTranspose3d of a graph exported without the rewrites (``--plain``) a little
    faster, but not enough to ship the weights twice (docs/openvino.md)."""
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
    if expected_bytes is not None and (isinstance(expected_bytes, bool) or not isinstance(expected_bytes, int)):
        raise ModelError(f"model card's files.{onnx_path.name}.bytes must be an integer, got {expected_bytes!r:.40}",
                         card_path)
    if expected_bytes is not None and expected_bytes != size:
        raise ModelError(
            f"model is {size} bytes, its card says {expected_bytes}: incomplete or replaced file", onnx_path
        )
    digest = hashlib.sha256()
    with open(onnx_path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            digest.update(chunk)
    if digest.hexdigest() != expected_sha:
        raise ModelError(f"sha256 {digest.hexdigest()} does not match the model card ({expected_sha})", onnx_path)
