import cv2
import numpy as np
import pytest

from rresm_infer.errors import ImageError
from rresm_infer.images import convert_color_order, load_image, load_pair


@pytest.fixture
def bgr():
    img = np.zeros((6, 8, 3), np.uint8)
    img[..., 0], img[..., 1], img[..., 2] = 10, 20, 30  # B G R
    return img


def test_png_as_bgr_and_rgb(tmp_path, bgr):
    p = tmp_path / "a.png"
    cv2.imwrite(str(p), bgr)
    np.testing.assert_array_equal(load_image(p), bgr)
    np.testing.assert_array_equal(load_image(str(p), color_order="RGB")[0, 0], [30, 20, 10])


def test_grey_rgba_16bit(tmp_path, bgr):
    grey = np.arange(48, dtype=np.uint8).reshape(6, 8)
    cv2.imwrite(str(tmp_path / "g.png"), grey)
    out = load_image(tmp_path / "g.png")
    assert out.shape == (6, 8, 3)
    np.testing.assert_array_equal(out[..., 1], grey)

    rgba = np.dstack([bgr, np.full((6, 8), 255, np.uint8)])  # opaque, like SCARED's raw frames
    cv2.imwrite(str(tmp_path / "a.png"), rgba)
    np.testing.assert_array_equal(load_image(tmp_path / "a.png"), bgr)
    rgba[2, 3, 3] = 254  # one pixel not quite opaque: its colour is undefined, the image refused
    with pytest.raises(ImageError, match="transparent"):
        load_image(rgba)

    sixteen = np.zeros((6, 8, 3), np.uint16)
    sixteen[..., 0], sixteen[..., 1], sixteen[..., 2] = 65535, 257 * 100, 128
    cv2.imwrite(str(tmp_path / "s.png"), sixteen)
    np.testing.assert_array_equal(load_image(tmp_path / "s.png")[0, 0], [255, 100, 0])
    with pytest.raises(ImageError, match="10/12-bit"):
        load_image(np.full((6, 8), 4095, np.uint16))
    np.testing.assert_array_equal(load_image(np.full((6, 8), 4096, np.uint16)), 16)  # 4096 * 255 / 65535 = 15.9


def test_pair_must_match_in_size_and_kind(bgr):
    left, right = load_pair(bgr, bgr)
    np.testing.assert_array_equal(left, right)
    with pytest.raises(ImageError, match="left is 8x6 but right is 8x5"):
        load_pair(bgr, bgr[:5])
    with pytest.raises(ImageError, match="left is 8-bit colour but right is 8-bit greyscale"):
        load_pair(bgr, bgr[..., 0])
    with pytest.raises(ImageError, match="left is 16-bit colour but right is 8-bit colour"):
        load_pair(bgr.astype(np.uint16) * 257, bgr)


def test_palette_png(tmp_path):
    # A hand-built 2x2 palette PNG (colour type 3): palette entry 0 red, 1 green.
    import struct
    import zlib

    def chunk(kind, data):
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)

    raw = b"\x00\x00\x01" + b"\x00\x01\x00"
    png = (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", 2, 2, 8, 3, 0, 0, 0))
           + chunk(b"PLTE", bytes([255, 0, 0, 0, 255, 0])) + chunk(b"IDAT", zlib.compress(raw)) + chunk(b"IEND", b""))
    (tmp_path / "p.png").write_bytes(png)
    out = load_image(tmp_path / "p.png", color_order="RGB")
    np.testing.assert_array_equal(out[0, 0], [255, 0, 0])
    np.testing.assert_array_equal(out[0, 1], [0, 255, 0])
    np.testing.assert_array_equal(out[1, 0], [0, 255, 0])


def test_arrays_taken_in_given_order(bgr):
    np.testing.assert_array_equal(load_image(bgr), bgr)
    np.testing.assert_array_equal(load_image(bgr, "RGB"), bgr)  # an array is already in the stated order
    assert load_image(bgr[..., 0]).shape == (6, 8, 3)
    np.testing.assert_array_equal(convert_color_order(bgr, "BGR", "RGB")[0, 0], [30, 20, 10])
    with pytest.raises(ImageError, match="unsupported pixel type float32"):
        load_image(bgr.astype(np.float32))
    with pytest.raises(ImageError, match="shape"):
        load_image(np.zeros((4, 4, 2), np.uint8))
    with pytest.raises(ImageError, match="empty"):
        load_image(np.zeros((0, 4, 3), np.uint8))


@pytest.mark.parametrize("name", ["missing.png", "empty.png", "trunc.png", "trunc.jpg", "text.png"])
def test_unreadable_files(tmp_path, bgr, name):
    big = np.random.default_rng(0).integers(0, 255, (64, 64, 3), dtype=np.uint8)
    p = tmp_path / name
    if name == "empty.png":
        p.write_bytes(b"")
    elif name.startswith("trunc"):
        ok, buf = cv2.imencode(p.suffix, big)
        p.write_bytes(buf.tobytes()[: len(buf) // 2])
    elif name == "text.png":
        p.write_text("hello")
    with pytest.raises(ImageError) as e:
        load_image(p)
    assert str(e.value).startswith(f"{p}: ") and "\n" not in str(e.value)
