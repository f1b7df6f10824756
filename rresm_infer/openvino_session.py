"""The same RRESM graph through OpenVINO's CPU runtime instead of onnxruntime (optional: ``rresm-infer[openvino]``).

Why a second runtime: onnxruntime's CPU provider runs 3-D convolutions as im2col + GEMM, which with this model's
8-16 channels is bound by the copies; OpenVINO's CPU plugin (oneDNN) has blocked 3-D kernels and, on CPUs with
AVX-512 BF16 / AMX, bf16 kernels. Measured on this project's 2-core Xeon at 512x640 (docs/openvino.md): fp32 1.25x
onnxruntime's fp32 with the same output to 0.01 px; bf16 2.6x, at a mean disparity change of 0.07-0.13 px (most of
it the bf16 rounding of the output disparity itself: 8 bits of mantissa are 0.25 px at 40 px and 0.5 px past 64).

Same contract and checks as ``StereoSession`` (inputs ``left``/``right`` float32 [N, 3, H, W], output
``disparity`` and the optional ``confidence``, metadata ``pad_multiple`` and ``max_disparity``). The graph is compiled once per input shape (a
static shape lets the plugin pick its kernels; a stream keeps one shape; the ``MAX_COMPILED_SHAPES`` most recently
used stay compiled) and ``run`` is safe from many threads: each call takes an inference request of its own from a
per-shape pool.
"""
from __future__ import annotations

import logging
import queue
import re
import threading
from collections import OrderedDict
from collections.abc import Mapping
from pathlib import Path
from types import MappingProxyType

import numpy as np

from .errors import InferenceError, ModelError, ProviderError
from .formats import c_stderr_captured
from .network import (CONFIDENCE_NAME, INPUT_NAMES, MAX_PAD_MULTIPLE, OUTPUT_NAME, NetworkOutput, NetworkSession,
                      check_metadata, check_model_file, check_pair, checked_output, first_line, int_metadata)

log = logging.getLogger(__name__)

PRECISIONS = ("f32", "bf16")
# Input shapes kept compiled at once; each holds the plugin's kernels and buffers (1-2 GB at 1024x1280), so a
# caller that feeds many sizes (a folder of mixed images) drops the least recently used instead of growing.
MAX_COMPILED_SHAPES = 4


def _openvino():
    try:
        import openvino
    except ImportError:
        raise ProviderError("OpenVINO is not installed (pip install 'rresm-infer[openvino]')") from None
    return openvino


# The lines of an OpenVINO exception that say where in OpenVINO's sources it was raised, not what went wrong.
_OPENVINO_WHERE = re.compile(r"^(Exception from \S+:\d+:|Check '.*' failed at \S+:\d+:)$")


def openvino_reason(e: BaseException) -> str:
    """An OpenVINO exception's message in one line: its text lines without the source locations that start it
    (``Exception from src/inference/src/cpp/core.cpp:84:`` alone says nothing)."""
    lines = [" ".join(line.split()) for line in str(e).splitlines()]
    useful = [line.rstrip(":") for line in lines if line and not _OPENVINO_WHERE.match(line)]
    return "; ".join(useful)[:300] if useful else first_line(e)


class OpenVINOSession(NetworkSession):
    """Loads and checks an RRESM ONNX graph for OpenVINO's CPU plugin; ``run`` is safe to call from many threads.

    ``precision``: ``"f32"`` (the default) or ``"bf16"`` (OpenVINO's inference precision hint; refused where the
    CPU has no bf16 support, so it never falls back silently). ``threads``: the plugin's inference threads
    (default: its own choice, the physical cores).
    """

    def __init__(self, path: str | Path, precision: str = "f32", threads: int | None = None) -> None:
        self.path = Path(path)
        check_model_file(self.path)
        if precision not in PRECISIONS:
            raise ProviderError(f"unknown OpenVINO precision {precision!r}; use {' or '.join(PRECISIONS)}")
        ov = _openvino()
        self._core = ov.Core()
        if precision == "bf16" and "BF16" not in self._core.get_property("CPU", "OPTIMIZATION_CAPABILITIES"):
            raise ProviderError("this CPU has no bf16 support in OpenVINO (OPTIMIZATION_CAPABILITIES lacks BF16)")
        try:
            with c_stderr_captured():  # its TensorFlow frontend logs parse errors on stderr while probing formats
                self._model = self._core.read_model(str(self.path))
        except Exception as e:
            raise ModelError(f"OpenVINO cannot load the model ({openvino_reason(e)})", self.path) from None
        self.precision = precision
        self._config = {"INFERENCE_PRECISION_HINT": precision, "PERFORMANCE_HINT": "LATENCY"}
        if threads is not None:
            self._config["INFERENCE_NUM_THREADS"] = int(threads)
        self.providers: tuple[str, ...] = (f"OpenVINO-{ov.__version__.split('-')[0]}-CPU-{precision}",)
        self.io_binding = False
        self._check_contract()
        framework = self._model.get_rt_info()["framework"] if self._model.has_rt_info("framework") else {}
        self.metadata: Mapping[str, str] = MappingProxyType({k: v.astype(str) for k, v in framework.items()})
        self.pad_multiple = int_metadata(self.metadata, "pad_multiple", self.path, MAX_PAD_MULTIPLE)
        self.max_disparity = int_metadata(self.metadata, "max_disparity", self.path)
        check_metadata(self.metadata, self.path)
        self._lock = threading.Lock()
        self._compiled: OrderedDict[tuple[int, ...], tuple[object, queue.SimpleQueue]] = OrderedDict()

    def _check_contract(self) -> None:
        inputs = {i.get_any_name(): i for i in self._model.inputs}
        outputs = {o.get_any_name(): o for o in self._model.outputs}
        if sorted(inputs) != sorted(INPUT_NAMES):
            raise ModelError(f"graph inputs are {sorted(inputs)}, expected ['left', 'right']", self.path)
        if OUTPUT_NAME not in outputs:
            raise ModelError(f"graph outputs are {sorted(outputs)}, expected 'disparity'", self.path)
        self.has_confidence = CONFIDENCE_NAME in outputs
        self._outputs = [OUTPUT_NAME, CONFIDENCE_NAME] if self.has_confidence else [OUTPUT_NAME]
        for name, port, channels in (*((n, inputs[n], 3) for n in INPUT_NAMES),
                                     *((n, outputs[n], 1) for n in self._outputs)):
            if port.get_element_type().get_type_name() != "f32":
                raise ModelError(f"{name} must be a float32 tensor, got {port.get_element_type()}", self.path)
            shape = port.get_partial_shape()
            if shape.rank.is_dynamic or shape.rank.get_length() != 4:
                raise ModelError(f"{name} must have rank 4 [N, C, H, W], got shape {shape}", self.path)
            if shape[1].is_static and shape[1].get_length() != channels:
                raise ModelError(f"{name} must have {channels} channel(s), got {shape[1]}", self.path)

    def _compiled_for(self, shape: tuple[int, ...]):
        with self._lock:  # one compile per shape, even when many threads bring a new shape at once
            entry = self._compiled.get(shape)
            if entry is not None:
                self._compiled.move_to_end(shape)
            else:
                model = self._model.clone()
                model.reshape({name: list(shape) for name in INPUT_NAMES})
                entry = (self._core.compile_model(model, "CPU", self._config), queue.SimpleQueue())
                self._compiled[shape] = entry
                if len(self._compiled) > MAX_COMPILED_SHAPES:  # a run still using the evicted one keeps it alive
                    self._compiled.popitem(last=False)
                log.info("%s: compiled for %s on %s", self.path, "x".join(map(str, shape)), self.providers[0])
            return entry

    def run_outputs(self, left: np.ndarray, right: np.ndarray) -> NetworkOutput:
        """N x 3 x H x W float32 RGB [0, 1] pair -> the disparity and (where the graph has it) the confidence."""
        check_pair(left, right, self.pad_multiple, self.max_disparity, self.path)
        try:
            compiled, requests = self._compiled_for(tuple(left.shape))
            try:
                request = requests.get_nowait()
            except queue.Empty:
                request = compiled.create_infer_request()
            try:
                request.infer({"left": np.ascontiguousarray(left), "right": np.ascontiguousarray(right)})
                # The output tensors are the request's own memory, reused by its next inference: copy them out.
                maps = [np.array(request.get_tensor(n).data, dtype=np.float32, copy=True) for n in self._outputs]
            finally:
                requests.put(request)
        except Exception as e:
            raise InferenceError(f"OpenVINO run failed ({openvino_reason(e)})", self.path) from None
        return checked_output(maps, left.shape, self.path)
