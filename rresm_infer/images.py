"""Input images: a path or a numpy array -> uint8 H x W x 3 in the caller's colour order (BGR unless told RGB)."""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from .errors import ImageError

COLOR_ORDERS = ("BGR", "RGB")
_PNG_END = b"IEND\xaeB`\x82"
_JPEG_END = b"\xff\xd9"


def check_color_order(color_order: str) -> str:
    order = color_order.upper()
    if order not in COLOR_ORDERS:
        raise ValueError(f"color_order must be 'BGR' or 'RGB', got {color_order!r}")
    return order


def load_image(source: str | Path | np.ndarray, color_order: str = "BGR") -> np.ndarray:
    """Read or accept an image as uint8 H x W x 3 in ``color_order``.

    Files are decoded with OpenCV (BGR) and reordered if RGB is asked for. Arrays are taken to be in
    ``color_order`` already. Greyscale is replicated to 3 channels, alpha dropped, 16-bit scaled to 8-bit,
    palette images expanded (OpenCV does that on decode).
    """
    order = check_color_order(color_order)
    if isinstance(source, np.ndarray):
        return to_uint8_3channel(source, order, name="array")
    path = Path(source)
    image = _read_file(path)
    image = to_uint8_3channel(image, "BGR", name=str(path))
    return convert_color_order(image, "BGR", order)


def _read_file(path: Path) -> np.ndarray:
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise ImageError("image file not found", path) from None
    except OSError as e:
        raise ImageError(f"cannot read image ({e.strerror or e})", path) from None
    if not data:
        raise ImageError("image file is empty", path)
    # OpenCV decodes a truncated JPEG into a half-grey image with only a warning on stderr; check the end marker.
    # Some cameras append a little metadata after it, hence a window rather than the last two bytes.
    if data[:3] == b"\xff\xd8\xff" and _JPEG_END not in data[-1024:]:
        raise ImageError("JPEG file is truncated (no end-of-image marker)", path)
    if data[:8] == b"\x89PNG\r\n\x1a\n" and _PNG_END not in data[-32:]:
        raise ImageError("PNG file is truncated (no IEND chunk)", path)
    image = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_UNCHANGED)
    if image is None or image.size == 0:
        raise ImageError("not a readable image (unknown format or corrupt data)", path)
    return image


def to_uint8_3channel(image: np.ndarray, color_order: str, name: str = "array") -> np.ndarray:
    """Normalise depth and channels; colour order is kept (an RGBA input in RGB order gives RGB)."""
    if image.ndim == 3 and image.shape[2] == 1:
        image = image[..., 0]
    if image.ndim not in (2, 3) or (image.ndim == 3 and image.shape[2] not in (3, 4)):
        raise ImageError(f"expected H x W, H x W x 3 or H x W x 4 image, got shape {image.shape}", name)
    if image.shape[0] == 0 or image.shape[1] == 0:
        raise ImageError(f"image is empty (shape {image.shape})", name)
    if image.dtype == np.uint16:
        # 65535 -> 255 exactly; the network was trained on 8-bit frames.
        image = ((image.astype(np.uint32) * 255 + 32767) // 65535).astype(np.uint8)
    elif image.dtype != np.uint8:
        raise ImageError(f"unsupported pixel type {image.dtype} (use uint8 or uint16)", name)
    if image.ndim == 2:
        image = np.repeat(image[..., None], 3, axis=2)
    elif image.shape[2] == 4:
        image = image[..., :3]
    return np.ascontiguousarray(image)


def convert_color_order(image: np.ndarray, src: str, dst: str) -> np.ndarray:
    """Reorder H x W x 3 channels from ``src`` to ``dst`` (each "BGR" or "RGB")."""
    if check_color_order(src) == check_color_order(dst):
        return image
    return np.ascontiguousarray(image[..., ::-1])
