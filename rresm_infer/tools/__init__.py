"""Graph tools layer: ONNX rewriting (optimize), int8 quantisation, per-node profiling, FLOP counting and the
benchmark (``rresm-bench``, ``rresm-quantize``, ``python -m rresm_infer.tools.X``).

It may import the runtime and ``rresm_infer.evaluation``, and needs ``onnx`` (``pip install "rresm-infer[tools]"``).
It never imports the training package ``export`` at module level: the few repo-only features (the torch benchmark
row, the random-weight graph, synthetic calibration pairs) import it inside a function, from a checkout only.
"""
from __future__ import annotations

import importlib.util
import sys
from types import ModuleType

ONNX_MISSING = 'onnx is not installed; the graph tools need it: pip install "rresm-infer[tools]"'
CHECKOUT_ONLY = ("{feature} needs the training package export/, which only a repository checkout has: run "
                 "python -m rresm_infer.tools.{module} from the checkout's root")


def require_onnx(command: str | None = None) -> ModuleType:
    """The ``onnx`` module. Without it a command (``command`` names it) prints one line and exits 2; a library
    caller gets ModuleNotFoundError carrying that line instead of a bare "No module named 'onnx'"."""
    try:
        import onnx
    except ImportError:
        if command:
            print(f"{command}: {ONNX_MISSING}", file=sys.stderr)
            raise SystemExit(2) from None
        raise ModuleNotFoundError(ONNX_MISSING, name="onnx") from None
    return onnx


def require_export(feature: str, module: str) -> None:
    """ModuleNotFoundError (one line) unless the training package is importable: the wheel does not install it."""
    if importlib.util.find_spec("export") is None:
        raise ModuleNotFoundError(CHECKOUT_ONLY.format(feature=feature, module=module), name="export")
