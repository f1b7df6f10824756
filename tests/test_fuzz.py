"""Property-based fuzzing of the two parsers that read files from outside: calibrations and images.

Random bytes and mutated real files (truncated, bytes flipped, numbers replaced by nan/inf/huge, keys dropped) must
either parse or raise the SDK's own error, never anything else, and never take long (hypothesis deadline).
"""
from __future__ import annotations

import os
import re
import tempfile
from pathlib import Path

import cv2
import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from rresm_infer.calibration import StereoCalibration
from rresm_infer.errors import RRESMError
from rresm_infer.images import load_image

SHARED_DATA = Path(__file__).parents[1] / ".." / "shared" / "data"  # as in conftest; tests are no package

# Modest by default (the whole file runs in ~10 s); RRESM_FUZZ_EXAMPLES=5000 for a long, non-derandomized hunt.
_EXAMPLES = int(os.environ.get("RRESM_FUZZ_EXAMPLES", "120"))
FUZZ = settings(max_examples=_EXAMPLES, deadline=2000, suppress_health_check=[HealthCheck.too_slow],
                derandomize="RRESM_FUZZ_EXAMPLES" not in os.environ, database=None)


def _toy_yaml() -> str:
    """A SCARED-layout yaml written by OpenCV, so the seeds do not depend on the shared data being present."""
    fs = cv2.FileStorage("x.yaml", cv2.FILE_STORAGE_WRITE | cv2.FILE_STORAGE_MEMORY)
    K = np.array([[1035.3, 0, 597.0], [0, 1035.1, 520.4], [0, 0, 1]])
    for key, value in (("M1", K), ("D1", np.zeros((1, 5))), ("M2", K), ("D2", np.zeros((1, 5))),
                       ("R", np.eye(3)), ("T", np.array([[-4.14], [-0.02], [0.0]]))):
        fs.write(key, value)
    return fs.releaseAndGetString()


def _seed_texts() -> list[str]:
    texts = [_toy_yaml()]
    for name in ("scared_d1k1_raw_rectified/endoscope_calibration_RECONSTRUCTED.yaml",
                 "scared_d1k1_raw_rectified/scared_toolkit_test_calib.json"):
        if (SHARED_DATA / name).is_file():
            texts.append((SHARED_DATA / name).read_text())
    return texts


def _seed_png() -> bytes:
    rng = np.random.default_rng(0)
    ok, buf = cv2.imencode(".png", rng.integers(0, 256, (12, 16, 3), dtype=np.uint8))
    return buf.tobytes()


SEED_TEXTS = _seed_texts()
SEED_PNG = _seed_png()
_NUMBER = re.compile(r"-?\d+\.?\d*(?:[eE][-+]?\d+)?")
_KEY = re.compile(r"^\s*\"?(\w+)\"?\s*:", re.M)


def parse_calibration(data: bytes, suffix: str) -> None:
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / f"calib{suffix}"
        path.write_bytes(data)
        try:
            StereoCalibration.from_file(path)
        except RRESMError as e:
            assert "\n" not in str(e)


def read_image(data: bytes, suffix: str) -> None:
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / f"image{suffix}"
        path.write_bytes(data)
        try:
            image = load_image(path)
        except RRESMError as e:
            assert "\n" not in str(e)
        else:
            assert image.dtype == np.uint8 and image.ndim == 3 and image.shape[2] == 3


@st.composite
def mutated_text(draw) -> str:
    text = draw(st.sampled_from(SEED_TEXTS))
    for _ in range(draw(st.integers(1, 4))):
        op = draw(st.sampled_from(["number", "drop_key", "truncate", "flip", "insert"]))
        if op == "number":
            spans = [m.span() for m in _NUMBER.finditer(text)]
            if not spans:
                continue
            a, b = draw(st.sampled_from(spans))
            new = draw(st.sampled_from([".nan", ".inf", "-.inf", "nan", "inf", "1e308", "1e999", "-0", "0",
                                        "-1", "99999999999999999999", "abc", "", "[1, 2]"]))
            text = text[:a] + new + text[b:]
        elif op == "drop_key":
            keys = [m.group(1) for m in _KEY.finditer(text)]
            if keys:
                key = draw(st.sampled_from(keys))
                text = re.sub(rf"^\s*\"?{key}\"?\s*:.*?(?=^\s*\"?\w+\"?\s*:|\Z)", "", text, count=1,
                              flags=re.M | re.S)
        elif op == "truncate":
            text = text[: draw(st.integers(0, len(text)))]
        elif op == "flip":
            i = draw(st.integers(0, max(len(text) - 1, 0)))
            text = text[:i] + draw(st.characters(codec="ascii")) + text[i + 1:]
        else:
            i = draw(st.integers(0, len(text)))
            text = text[:i] + draw(st.sampled_from(["{", "}", "[", "]", ":", "\n", "!!opencv-matrix", "rows: 3",
                                                    "dt: i", "data: []", '"K1": {}', "---"])) + text[i:]
    return text


@FUZZ
@given(st.binary(max_size=512), st.sampled_from([".yaml", ".json", ".xml"]))
def test_calibration_random_bytes(data, suffix):
    parse_calibration(data, suffix)


@FUZZ
@given(mutated_text(), st.sampled_from([".yaml", ".json"]))
def test_calibration_mutated_real_files(text, suffix):
    parse_calibration(text.encode("utf-8", "surrogateescape"), suffix)


@FUZZ
@given(st.binary(max_size=512), st.sampled_from([".png", ".jpg", ".tiff", ".bmp"]))
def test_image_random_bytes(data, suffix):
    read_image(data, suffix)


@st.composite
def mutated_png(draw) -> bytes:
    data = bytearray(SEED_PNG)
    for _ in range(draw(st.integers(1, 6))):
        op = draw(st.sampled_from(["flip", "truncate", "zero", "insert"]))
        i = draw(st.integers(0, len(data) - 1))
        if op == "flip":
            data[i] ^= 1 << draw(st.integers(0, 7))
        elif op == "truncate":
            data = data[: i + 1]
        elif op == "zero":
            data[i : i + 4] = b"\x00\x00\x00\x00"
        else:
            data[i:i] = draw(st.binary(min_size=1, max_size=8))
    return bytes(data)


@FUZZ
@given(mutated_png())
def test_image_mutated_png(data):
    read_image(data, ".png")


def test_fuzz_seeds_parse():
    """The unmutated seeds are good files: the fuzzing starts from something the parsers accept."""
    for text in SEED_TEXTS:
        suffix = ".json" if text.lstrip().startswith("{") else ".yaml"
        with tempfile.TemporaryDirectory() as d:
            (Path(d) / f"c{suffix}").write_text(text)
            StereoCalibration.from_file(Path(d) / f"c{suffix}")
    with tempfile.TemporaryDirectory() as d:
        (Path(d) / "i.png").write_bytes(SEED_PNG)
        assert load_image(Path(d) / "i.png").shape == (12, 16, 3)
