"""The SDK's exceptions. Every message is one line that names the file (where there is one) and the problem."""
from __future__ import annotations

from pathlib import Path


class RRESMError(Exception):
    """Base of every error the SDK raises on purpose; callers catch this one type."""

    def __init__(self, message: str, path: str | Path | None = None) -> None:
        self.path = None if path is None else str(path)
        text = " ".join(str(message).split())  # one line, always
        super().__init__(f"{self.path}: {text}" if self.path else text)


class CalibrationError(RRESMError):
    """A calibration file is missing, unreadable, incomplete or physically implausible."""


class ImageError(RRESMError):
    """An input image or video is missing, unreadable, of an unsupported kind or of the wrong size."""


class ModelError(RRESMError):
    """A model file is missing, corrupt, not ONNX, breaks the graph contract, or fails its checksum."""


class ProviderError(RRESMError):
    """An execution provider that was asked for explicitly is not available."""


class InferenceError(RRESMError):
    """The model produced output that cannot be trusted (non-finite values, wrong shape)."""
