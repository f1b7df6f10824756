"""Input images: a path or a numpy array -> uint8 H x W x 3 in the caller's colour order (BGR unless told RGB).

What is accepted, and why (anything else is an ImageError naming the file):
- 8-bit colour: as is.
- Greyscale (incl. 8-bit grey PNG/JPEG, H x W or H x W x 1 arrays): replicated to 3 channels; both views must then
  be greyscale, because matching a grey view against a colour one compares different intensities.
- RGBA / BGRA: alpha dropped, but only when every pixel is opaque (SCARED's raw frames carry an all-255 alpha);
  under a transparent pixel the colour is undefined, so such images are refused.
- Palette PNGs: expanded to colour by the decoder (with transparency they are RGBA, see above).
- 16-bit: scaled by 255/65535, both views alike. Refused when at most 0.1 % of the values exceed 4095: that is
  10/12-bit sensor data stored in 16 bits (a few hot or saturated pixels at 65535 included), which full-range
  scaling would turn into a nearly black frame and a plausible-looking but meaningless disparity.
- Float, signed and other pixel types, and 2-channel arrays: refused; their range is not knowable.

Files are read only when they are regular files (a FIFO would block, /dev/zero read without end), and only after
the header's width x height (PNG IHDR, JPEG SOF, TIFF IFD0, BMP) is within ``max_pixels`` per view. The default,
:data:`DEFAULT_MAX_PIXELS`, is DCI 4K (4096 x 2160), the largest sensor of current surgical endoscopes: the network
needs about 1.3 KB of memory per pixel (``memory.py``), so that is ~11 GiB; pass ``max_pixels`` (or
``rresm-infer --max-pixels``) to go beyond it. A JPEG's or PNG's EXIF orientation (APP1 Exif segment, eXIf
chunk) turns it upright as ``cv2.imread`` does, which ``cv2.imdecode(..., IMREAD_UNCHANGED)`` (keeping 16 bits and
alpha) does not: a file and ``cv2.imread`` of it give the same pair. Decoders' own messages (libpng, libjpeg write
to stderr) are captured and folded into the one-line ImageError.
"""
from __future__ import annotations

import struct
import zlib
from pathlib import Path
from typing import NamedTuple

import cv2
import numpy as np

from .errors import ImageError
from .formats import c_stderr_captured, library_said, read_regular_file

COLOR_ORDERS = ("BGR", "RGB")
_LOW_BITS_MAX = 4095  # the largest value of 12-bit data
# 12-bit data may hold a few values above 4095 (hot pixels, a sensor's saturation code at 65535): by the maximum alone
# one hot pixel would pass a frame that full-range scaling leaves at ~4 effective bits. A full-range 16-bit frame with
# at most 0.1 % of its values above 4095 (grey 16 of 255) is black but for those: nothing real is refused by it.
_LOW_BITS_OUTLIER_FRACTION = 0.001
_JPEG_END = b"\xff\xd9"
_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
DEFAULT_MAX_PIXELS = 4096 * 2160
# The most bytes a file of max_pixels can need: uncompressed 16-bit RGBA (8 bytes a pixel) plus room for metadata.
_BYTES_PER_PIXEL_BOUND = 8
_METADATA_ALLOWANCE = 1 << 20
# JPEG start-of-frame markers (baseline, progressive, lossless, arithmetic); C4, C8 and CC are other segments.
_JPEG_SOF = frozenset(range(0xC0, 0xD0)) - {0xC4, 0xC8, 0xCC}
_JPEG_STANDALONE = frozenset([0x01, *range(0xD0, 0xD8)])
_JPEG_APP1 = 0xE1
_EXIF_HEADER = b"Exif\x00\x00"
# TIFF tags (ImageWidth, ImageLength, Orientation) and the value types they come in.
_WIDTH, _HEIGHT, _ORIENTATION = 256, 257, 0x0112
_SHORT, _LONG = 3, 4


def check_color_order(color_order: str) -> str:
    order = color_order.upper()
    if order not in COLOR_ORDERS:
        raise ValueError(f"color_order must be 'BGR' or 'RGB', got {color_order!r}")
    return order


def check_max_pixels(max_pixels: int) -> int:
    """A pixel limit must be a positive integer; a float such as 1e8 is taken when it is a whole number."""
    if isinstance(max_pixels, bool) or not float(max_pixels).is_integer() or max_pixels < 1:
        raise ValueError(f"max_pixels must be a positive integer, got {max_pixels!r}")
    return int(max_pixels)


def load_image(
    source: str | Path | np.ndarray, color_order: str = "BGR", max_pixels: int = DEFAULT_MAX_PIXELS
) -> np.ndarray:
    """Read or accept an image as uint8 H x W x 3 in ``color_order``.

    Files are decoded with OpenCV (BGR) and reordered if RGB is asked for. Arrays are taken to be in
    ``color_order`` already. See the module docstring for which kinds are converted and which refused.
    """
    return _load(source, check_color_order(color_order), check_max_pixels(max_pixels))[0]


def load_pair(
    left: str | Path | np.ndarray,
    right: str | Path | np.ndarray,
    color_order: str = "BGR",
    max_pixels: int = DEFAULT_MAX_PIXELS,
) -> tuple[np.ndarray, np.ndarray]:
    """Both views of a stereo pair, checked to be of the same size and the same kind (bit depth, colour/grey)."""
    order, limit = check_color_order(color_order), check_max_pixels(max_pixels)
    left_img, left_kind = _load(left, order, limit)
    right_img, right_kind = _load(right, order, limit)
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


def _load(source: str | Path | np.ndarray, order: str, max_pixels: int) -> tuple[np.ndarray, str]:
    """(uint8 H x W x 3 in ``order``, a description of the source's kind such as "8-bit colour")."""
    if isinstance(source, np.ndarray):
        if source.ndim >= 2:
            _check_pixels(source.shape[1], source.shape[0], max_pixels, "array")
        return to_uint8_3channel(source, order, name="array"), _kind(source)
    path = Path(source)
    image = _read_file(path, max_pixels)
    converted = to_uint8_3channel(image, "BGR", name=str(path))
    return convert_color_order(converted, "BGR", order), _kind(image)


def _check_pixels(width: int, height: int, max_pixels: int, name: str | Path) -> None:
    if width * height > max_pixels:
        raise ImageError(
            f"image is {width}x{height} = {width * height / 1e6:.1f} MP, more than max_pixels {max_pixels} "
            f"({max_pixels / 1e6:.1f} MP; raise it with max_pixels / --max-pixels if the memory is there)",
            name,
        )


def _kind(image: np.ndarray) -> str:
    grey = image.ndim == 2 or image.shape[2] == 1
    bits = 8 * image.dtype.itemsize
    return f"{bits}-bit {'greyscale' if grey else 'colour'}"


def _read_file(path: Path, max_pixels: int) -> np.ndarray:
    data = read_regular_file(path, ImageError, "image", max_pixels * _BYTES_PER_PIXEL_BOUND + _METADATA_ALLOWANCE)
    if not data:
        raise ImageError("image file is empty", path)
    header = _read_header(data, path)
    if header.size is not None:
        _check_pixels(*header.size, max_pixels, path)
    try:
        image, said = _decode_quietly(data)
    except cv2.error as e:  # e.g. a header that declares more pixels than OpenCV's decoding limit
        raise ImageError(f"not a readable image ({_cv_reason(e)})", path) from None
    if image is None or image.size == 0:
        detail = f"; the decoder said: {said}" if said else ""
        raise ImageError(f"not a readable image (unknown format or corrupt data{detail})", path)
    _check_pixels(image.shape[1], image.shape[0], max_pixels, path)  # formats without a header parser here
    orientation = _ifd0(header.exif, (_ORIENTATION,)).get(_ORIENTATION, 1) if header.exif else 1
    return upright(image, orientation)


class _Header(NamedTuple):
    size: tuple[int, int] | None  # (width, height) the header declares; None for formats not parsed here
    exif: bytes | None = None  # a JPEG's or PNG's EXIF block (a TIFF structure)


def _read_header(data: bytes, path: Path) -> _Header:
    """What the header declares, checked for truncation on the way."""
    if data.startswith(_PNG_SIGNATURE):
        return _png_header(data, path)
    if data.startswith(b"\xff\xd8\xff"):
        return _jpeg_header(data, path)
    if data[:4] in (b"II*\x00", b"MM\x00*"):
        found = _ifd0(data, (_WIDTH, _HEIGHT))
        return _Header((found[_WIDTH], found[_HEIGHT]) if len(found) == 2 else None)  # else libtiff decides
    if data.startswith(b"BM") and len(data) >= 26:
        header = int.from_bytes(data[14:18], "little")
        if header == 12:
            return _Header(struct.unpack("<HH", data[18:22]))
        width, height = struct.unpack("<ii", data[18:26])
        return _Header((abs(width), abs(height)))
    return _Header(None)


def _png_header(data: bytes, path: Path) -> _Header:
    """IHDR's size and the eXIf chunk, after walking the chunks to IEND with their CRCs: libpng would otherwise
    print its own ``libpng error`` for a bad CRC, and a file cut short would decode as a partly grey image. Bytes
    after IEND (padding, appended text) are ignored, as libpng ignores them."""
    pos, size, exif = len(_PNG_SIGNATURE), None, None
    while pos + 12 <= len(data):
        length, kind = struct.unpack(">I4s", data[pos : pos + 8])
        end = pos + 12 + length
        if end > len(data):
            break
        (crc,) = struct.unpack(">I", data[end - 4 : end])
        if zlib.crc32(data[pos + 4 : end - 4]) != crc:
            name = kind.decode("latin-1") if kind.isalpha() else repr(kind)
            raise ImageError(f"not a readable image (PNG chunk {name} at byte {pos} has a bad CRC)", path)
        if kind == b"IHDR" and length >= 8:
            size = struct.unpack(">II", data[pos + 8 : pos + 16])
        if kind == b"eXIf":
            exif = data[pos + 8 : end - 4]
        if kind == b"IEND":
            if size is None:
                raise ImageError("not a readable image (PNG without an IHDR chunk)", path)
            return _Header(size, exif)
        pos = end
    if b"IEND" not in data:
        raise ImageError("PNG file is truncated (no IEND chunk)", path)
    raise ImageError(f"not a readable image (PNG chunks corrupt at byte {pos})", path)


def _jpeg_header(data: bytes, path: Path) -> _Header:
    """SOF's size and the APP1 Exif block, walking the segments to the first scan; the file must hold an
    end-of-image marker after the scan starts (OpenCV decodes a truncated JPEG into a half-grey image with only a
    warning on stderr). Trailers after it, of any length, are accepted."""
    pos, size, exif = 2, None, None
    while pos + 4 <= len(data):
        if data[pos] != 0xFF:
            raise ImageError(f"not a readable image (JPEG segments corrupt at byte {pos})", path)
        marker = data[pos + 1]
        if marker == 0xFF:  # fill byte
            pos += 1
            continue
        if marker in _JPEG_STANDALONE:
            pos += 2
            continue
        (length,) = struct.unpack(">H", data[pos + 2 : pos + 4])
        if marker in _JPEG_SOF and pos + 9 <= len(data):
            height, width = struct.unpack(">HH", data[pos + 5 : pos + 9])
            size = (width, height)
        if marker == _JPEG_APP1 and exif is None and data.startswith(_EXIF_HEADER, pos + 4):
            exif = data[pos + 4 + len(_EXIF_HEADER) : pos + 2 + length]
        if marker == 0xDA:  # start of scan: the entropy-coded data follows
            if size is None:
                raise ImageError("not a readable image (JPEG scan before any frame header)", path)
            if data.find(_JPEG_END, pos) < 0:
                break
            return _Header(size, exif)
        pos += 2 + length
    raise ImageError("JPEG file is truncated (no end-of-image marker)", path)


def _ifd0(tiff: bytes, tags: tuple[int, ...]) -> dict[int, int]:
    """The SHORT or LONG values of ``tags`` in a TIFF structure's first IFD (a TIFF file, or an EXIF block);
    those that cannot be read are left out."""
    order = {b"II": "<", b"MM": ">"}.get(tiff[:2])
    found: dict[int, int] = {}
    if order is None:
        return found
    try:
        (offset,) = struct.unpack(order + "I", tiff[4:8])
        (count,) = struct.unpack(order + "H", tiff[offset : offset + 2])
        for i in range(count):
            entry = tiff[offset + 2 + 12 * i : offset + 14 + 12 * i]
            tag, kind = struct.unpack(order + "HH", entry[:4])
            if tag in tags and kind in (_SHORT, _LONG):
                short = kind == _SHORT
                found[tag] = struct.unpack(order + ("H" if short else "I"), entry[8:10] if short else entry[8:12])[0]
    except struct.error:
        pass
    return found


def upright(image: np.ndarray, orientation: int) -> np.ndarray:
    """``image`` shown as EXIF orientation ``orientation`` (1..8) says, as OpenCV's ``imread`` turns it; other
    values leave it as stored."""
    if orientation in (5, 6, 7, 8):  # the stored rows are the shown columns
        image = image.swapaxes(0, 1)
    flip = {2: (1,), 3: (0, 1), 4: (0,), 6: (1,), 7: (0, 1), 8: (0,)}.get(orientation, ())
    return np.ascontiguousarray(np.flip(image, flip)) if orientation in range(2, 9) else image


def _decode_quietly(data: bytes) -> tuple[np.ndarray | None, str]:
    """cv2.imdecode with what the C libraries print caught: (image or None, their error line or "").

    libpng and libjpeg print to stderr below Python (``libpng error: ...``) before OpenCV returns None; a caller
    of this SDK gets one line, so their words are folded into the ImageError instead.
    """
    with c_stderr_captured() as said:
        image = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_UNCHANGED)
    return image, library_said("".join(said))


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
        colour = image if image.ndim == 2 else image[..., :3]  # alpha does not count
        above = int(np.count_nonzero(colour > _LOW_BITS_MAX))
        if above <= _LOW_BITS_OUTLIER_FRACTION * colour.size:
            raise ImageError(
                f"16-bit image with {above} of its {colour.size} values above {_LOW_BITS_MAX} (at most "
                f"{_LOW_BITS_OUTLIER_FRACTION:.1%}; largest {int(colour.max())}): 10/12-bit data in 16 bits; convert "
                "it to 8-bit with its real range",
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
