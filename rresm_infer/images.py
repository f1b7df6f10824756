"""Input images: a path or a numpy array -> uint8 H x W x 3 in the caller's colour order (BGR unless told RGB).

What is accepted, and why (anything else is an ImageError naming the file):
- 8-bit colour: as is.
- Greyscale (incl. 8-bit grey PNG/JPEG, H x W or H x W x 1 arrays): replicated to 3 channels; both views must then
  be greyscale, because matching a grey view against a colour one compares different intensities.
- RGBA / BGRA: alpha dropped, but only when every pixel is opaque (SCARED's raw frames carry an all-255 alpha);
  under a transparent pixel the colour is undefined, so such images are refused.
- Palette PNGs: expanded to colour by the decoder (with transparency they are RGBA, see above).
- 16-bit: scaled by 255/65535, both views alike. Refused when nothing exceeds 4095: that is 10/12-bit sensor data
  stored in 16 bits, which full-range scaling would turn into a nearly black frame and a plausible-looking but
  meaningless disparity.
- Float, signed and other pixel types, and 2-channel arrays: refused; their range is not knowable.
"""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from .errors import ImageError

COLOR_ORDERS = ("BGR", "RGB")
_PNG_END = b"IEND\xaeB`\x82"
_LOW_BITS_MAX = 4095  # the largest value of 12-bit data
_JPEG_END = b"\xff\xd9"


def check_color_order(color_order: str) -> str:
    order = color_order.upper()
    if order not in COLOR_ORDERS:
        raise ValueError(f"color_order must be 'BGR' or 'RGB', got {color_order!r}")
    return order


def load_image(source: str | Path | np.ndarray, color_order: str = "BGR") -> np.ndarray:
    """Read or accept an image as uint8 H x W x 3 in ``color_order``.

    Files are decoded with OpenCV (BGR) and reordered if RGB is asked for. Arrays are taken to be in
    ``color_order`` already. See the module docstring for which kinds are converted and which refused.
    """
    return _load(source, check_color_order(color_order))[0]


def load_pair(
    left: str | Path | np.ndarray, right: str | Path | np.ndarray, color_order: str = "BGR"
) -> tuple[np.ndarray, np.ndarray]:
    """Both views of a stereo pair, checked to be of the same size and the same kind (bit depth, colour/grey)."""
    order = check_color_order(color_order)
    left_img, left_kind = _load(left, order)
    right_img, right_kind = _load(right, order)
    right_name = None if isinstance(right, np.ndarray) else right
    if left_img.shape != right_img.shape:
        (lh, lw), (rh, rw) = left_img.shape[:2], right_img.shape[:2]
        raise ImageError(f"left is {lw}x{lh} but right is {rw}x{rh}", right_name)
    if left_kind != right_kind:
        raise ImageError(
            f"left is {left_kind} but right is {right_kind}; both views must come from the same camera pipeline",
            right_name,
        )
    return left_img, right_img


def _load(source: str | Path | np.ndarray, order: str) -> tuple[np.ndarray, str]:
    """(uint8 H x W x 3 in ``order``, a description of the source's kind such as "8-bit colour")."""
    if isinstance(source, np.ndarray):
        return to_uint8_3channel(source, order, name="array"), _kind(source)
    path = Path(source)
    image = _read_file(path)
    converted = to_uint8_3channel(image, "BGR", name=str(path))
    return convert_color_order(converted, "BGR", order), _kind(image)


def _kind(image: np.ndarray) -> str:
    grey = image.ndim == 2 or image.shape[2] == 1
    bits = 8 * image.dtype.itemsize
    return f"{bits}-bit {'greyscale' if grey else 'colour'}"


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
    try:
        image = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_UNCHANGED)
    except cv2.error as e:  # e.g. a header that declares more pixels than OpenCV's decoding limit
        raise ImageError(f"not a readable image ({_cv_reason(e)})", path) from None
    if image is None or image.size == 0:
        raise ImageError("not a readable image (unknown format or corrupt data)", path)
    return image


def _cv_reason(e: cv2.error) -> str:
    text = str(getattr(e, "err", "") or e).strip()
    return text.splitlines()[-1] if text else "OpenCV error"


def to_uint8_3channel(image: np.ndarray, color_order: str, name: str = "array") -> np.ndarray:
    """Normalise depth and channels; colour order is kept (an RGBA input in RGB order gives RGB)."""
    if image.ndim == 3 and image.shape[2] == 1:
        image = image[..., 0]
    if image.ndim not in (2, 3) or (image.ndim == 3 and image.shape[2] not in (3, 4)):
        raise ImageError(f"expected H x W, H x W x 3 or H x W x 4 image, got shape {image.shape}", name)
    if image.shape[0] == 0 or image.shape[1] == 0:
        raise ImageError(f"image is empty (shape {image.shape})", name)
    if image.ndim == 3 and image.shape[2] == 4:
        opaque = np.iinfo(image.dtype).max if image.dtype in (np.uint8, np.uint16) else None
        if opaque is not None and not np.all(image[..., 3] == opaque):
            raise ImageError("image has transparent pixels (alpha < max), whose colour is undefined", name)
    if image.dtype == np.uint16:
        brightest = int((image if image.ndim == 2 else image[..., :3]).max())  # alpha does not count
        if brightest <= _LOW_BITS_MAX:
            raise ImageError(
                f"16-bit image whose largest value is {brightest} (<= {_LOW_BITS_MAX}): 10/12-bit data "
                "in 16 bits; convert it to 8-bit with its real range",
                name,
            )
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
