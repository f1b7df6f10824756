"""Bad input, table-driven, through both front doors: the API (a typed RRESMError) and the CLI (one line naming the
file and the problem, exit status 2, no traceback, no output files). Plus the kinds that are accepted and converted,
and failures midway through a run, which must leave only whole files behind.
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import struct
import zlib
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np
import pytest
from click.testing import CliRunner
from onnx import TensorProto

from rresm_infer import DepthEstimator
from rresm_infer import session as session_mod
from rresm_infer.calibration import StereoCalibration
from rresm_infer.cli import main
from rresm_infer.errors import CalibrationError, ImageError, InferenceError, ModelError, RRESMError

from conftest import make_model

H, W = 48, 64


def write_calibration(path: Path, c: StereoCalibration, **override) -> Path:
    """SCARED layout (M1 D1 M2 D2 R T) written by OpenCV; override a key with None to leave it out."""
    values = {"M1": c.K1, "D1": c.D1, "M2": c.K2, "D2": c.D2, "R": c.R, "T": c.T, **override}
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    for key, value in values.items():
        if value is not None:
            fs.write(key, np.asarray(value, dtype=np.float64))
    fs.release()
    return path


def palette_png(indices: np.ndarray, palette: list[tuple[int, int, int]]) -> bytes:
    def chunk(kind, data):
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)

    h, w = indices.shape
    raw = b"".join(b"\x00" + bytes(row) for row in indices.astype(np.uint8))
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 3, 0, 0, 0))
            + chunk(b"PLTE", bytes(np.array(palette, np.uint8).ravel())) + chunk(b"IDAT", zlib.compress(raw))
            + chunk(b"IEND", b""))


@dataclasses.dataclass
class Ctx:
    """A good set of inputs; each case spoils one of them."""

    tmp: Path
    left: Path
    right: Path
    calib: Path | None
    model: Path | None
    calibration: StereoCalibration
    named: Path | None = None  # the file the error must name

    def file(self, name: str, data: bytes) -> Path:
        p = self.tmp / name
        p.write_bytes(data)
        return p

    def image(self, name: str, image: np.ndarray) -> Path:
        p = self.tmp / name
        assert cv2.imwrite(str(p), image)
        return p

    def bad_calibration(self, **override) -> None:
        self.calib = self.named = write_calibration(self.tmp / "bad_calib.yaml", self.calibration, **override)

    def bad_model(self, **kwargs) -> None:
        self.model = self.named = make_model(self.tmp / "bad_model.onnx", **kwargs)


def _png(image: np.ndarray) -> bytes:
    return cv2.imencode(".png", image)[1].tobytes()


def _jpeg(image: np.ndarray) -> bytes:
    return cv2.imencode(".jpg", image)[1].tobytes()


def _texture(seed: int) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (H, W, 3), dtype=np.uint8)


def _spoil_left(ctx: Ctx, name: str, data: bytes | None) -> None:
    ctx.left = ctx.named = ctx.tmp / name if data is None else ctx.file(name, data)


def _spoil_right_image(ctx: Ctx, name: str, image: np.ndarray) -> None:
    ctx.right = ctx.named = ctx.image(name, image)


def _both_images(ctx: Ctx, left: np.ndarray, right: np.ndarray, named: str = "left") -> None:
    ctx.left, ctx.right = ctx.image("bad_l.png", left), ctx.image("bad_r.png", right)
    ctx.named = {"left": ctx.left, "right": ctx.right, "calib": ctx.calib}[named]


def _sized_json_calibration(ctx: Ctx, width: int, height: int) -> None:
    c = ctx.calibration
    doc = {k: np.asarray(getattr(c, k)).tolist() for k in ("K1", "D1", "K2", "D2", "R", "T")}
    doc.update(image_width=width, image_height=height)
    ctx.calib = ctx.file("sized.json", json.dumps(doc).encode())
    ctx.named = ctx.left


def _k(fx: float = 60.0, fy: float = 60.0, cx: float = 31.5, cy: float = 23.5) -> np.ndarray:
    return np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]])


def _default_model_with_wrong_card(ctx: Ctx, monkeypatch) -> None:
    folder = ctx.tmp / "models"
    folder.mkdir()
    onnx_path = folder / "rresm_default.onnx"
    onnx_path.write_bytes(ctx.model.read_bytes())
    card = {"files": {"rresm_default.onnx": {"sha256": hashlib.sha256(b"another model").hexdigest()}}}
    (folder / "rresm_default.json").write_text(json.dumps(card))
    monkeypatch.setattr(session_mod, "models_folder", lambda: folder)
    ctx.model, ctx.named = None, onnx_path


@dataclasses.dataclass(frozen=True)
class Case:
    name: str
    spoil: Callable[..., None]
    error: type[RRESMError]
    fragment: str


GOOD_PNG = _png(_texture(0))
CASES = [
    # --- images
    Case("missing image", lambda c: _spoil_left(c, "nope.png", None), ImageError, "not found"),
    Case("empty image", lambda c: _spoil_left(c, "empty.png", b""), ImageError, "empty"),
    Case("truncated png", lambda c: _spoil_left(c, "t.png", GOOD_PNG[: len(GOOD_PNG) // 2]), ImageError, "truncated"),
    Case("truncated jpeg", lambda c: _spoil_left(c, "t.jpg", _jpeg(_texture(0))[:300]), ImageError, "truncated"),
    Case("not an image", lambda c: _spoil_left(c, "notes.png", b"surgery notes, not a picture\n" * 9), ImageError,
         "not a readable image"),
    Case("png header, garbage body", lambda c: _spoil_left(c, "g.png", GOOD_PNG[:40] + bytes(200) + GOOD_PNG[-12:]),
         ImageError, "not a readable image"),
    Case("transparent rgba", lambda c: _spoil_right_image(
        c, "alpha.png", np.dstack([_texture(1), np.full((H, W), 128, np.uint8)])), ImageError, "transparent"),
    Case("12-bit data in 16 bits", lambda c: _spoil_right_image(
        c, "twelve.png", (_texture(1).astype(np.uint16) * 16)), ImageError, "10/12-bit"),
    Case("float tiff", lambda c: _spoil_right_image(c, "f.tiff", _texture(1).astype(np.float32) / 255),
         ImageError, "unsupported pixel type float32"),
    Case("left/right sizes differ", lambda c: _spoil_right_image(c, "small.png", _texture(1)[:40]), ImageError,
         "left is 64x48 but right is 64x40"),
    Case("colour vs grey", lambda c: _spoil_right_image(c, "grey.png", _texture(1)[..., 0]), ImageError,
         "left is 8-bit colour but right is 8-bit greyscale"),
    Case("images vs calibration's recorded size", lambda c: _sized_json_calibration(c, 128, 96), ImageError,
         "calibration"),
    Case("images vs calibration, no recorded size", lambda c: _both_images(
        c, _texture(0)[:24, :32], _texture(1)[:24, :32], named="calib"),
         ImageError, "another image size"),
    # --- calibrations
    Case("missing calibration", lambda c: setattr(c, "calib", c.tmp / "none.yaml") or setattr(c, "named", c.calib),
         CalibrationError, "not found"),
    Case("empty calibration", lambda c: setattr(c, "calib", c.file("e.yaml", b"")) or setattr(c, "named", c.calib),
         CalibrationError, "empty"),
    Case("binary calibration", lambda c: setattr(c, "calib", c.file("b.yaml", GOOD_PNG)) or setattr(c, "named", c.calib),
         CalibrationError, "not"),
    Case("malformed matrix", lambda c: setattr(c, "calib", c.file("m.yaml", b"%YAML:1.0\n---\nM1: !!opencv-matrix\n"
                                                                        b"   cols: 3\n   dt: d\n   data: [1, 2]\n"))
         or setattr(c, "named", c.calib), CalibrationError, "malformed entry 'M1'"),
    # OpenCV's FileNode.mat() corrupts the heap (process abort) on this one; the SDK must never call it on such data.
    Case("matrix cols overflow int", lambda c: setattr(c, "calib", c.file("o.yaml", (
        "%YAML:1.0\n---\nT: !!opencv-matrix\n   rows: 3\n   cols: 99999999999999999999\n   dt: d\n"
        "   data: [ -4.1, -0.02, 0. ]\n").encode())) or setattr(c, "named", c.calib), CalibrationError,
        "malformed entry 'T' (cols must be an integer"),
    Case("matrix data nested", lambda c: setattr(c, "calib", c.file("n.yaml", (
        "%YAML:1.0\n---\nR: !!opencv-matrix\n   rows: 1\n   cols: 3\n   dt: d\n"
        "   data: [ 1.0, 2.0, [1, 2] ]\n").encode())) or setattr(c, "named", c.calib), CalibrationError,
        "malformed entry 'R'"),
    Case("missing key R", lambda c: c.bad_calibration(R=None), CalibrationError, "missing key R"),
    Case("missing key M2", lambda c: c.bad_calibration(M2=None), CalibrationError, "missing key K2 or M2"),
    Case("K1 wrong shape", lambda c: c.bad_calibration(M1=np.eye(4)), CalibrationError, "K1 must be 3x3"),
    Case("T wrong shape", lambda c: c.bad_calibration(T=np.array([[-4.0], [0.0]])), CalibrationError, "3 values"),
    Case("D1 wrong count", lambda c: c.bad_calibration(D1=np.zeros((1, 3))), CalibrationError, "coefficients"),
    Case("NaN in K2", lambda c: c.bad_calibration(M2=_k(cx=np.nan)), CalibrationError, "K2 holds non-finite"),
    Case("inf in T", lambda c: c.bad_calibration(T=np.array([[-np.inf], [0.0], [0.0]])), CalibrationError,
         "T holds non-finite"),
    Case("zero focal", lambda c: c.bad_calibration(M1=_k(fx=0.0)), CalibrationError, "focal lengths must be positive"),
    Case("negative focal", lambda c: c.bad_calibration(M2=_k(fy=-60.0)), CalibrationError, "focal lengths must be"),
    Case("zero baseline", lambda c: c.bad_calibration(T=np.zeros((3, 1))), CalibrationError, "baseline |T| is zero"),
    Case("R not a rotation", lambda c: c.bad_calibration(R=np.diag([1.0, 1.0, -1.0])), CalibrationError,
         "not a rotation"),
    Case("R scaled", lambda c: c.bad_calibration(R=np.eye(3) * 1.01), CalibrationError, "not a rotation"),
    Case("T in metres", lambda c: c.bad_calibration(T=np.array([[-0.004], [0.0], [0.0]])), CalibrationError,
         "looks like metres"),
    Case("cameras swapped", lambda c: c.bad_calibration(T=np.array([[4.0], [0.0], [0.0]])), CalibrationError,
         "swapped"),
    # --- models
    Case("missing model", lambda c: setattr(c, "model", c.tmp / "none.onnx") or setattr(c, "named", c.model),
         ModelError, "model file not found"),
    Case("empty model", lambda c: setattr(c, "model", c.file("e.onnx", b"")) or setattr(c, "named", c.model),
         ModelError, "empty or truncated"),
    Case("truncated model", lambda c: setattr(c, "model", c.file("t.onnx", c.model.read_bytes()[:200]))
         or setattr(c, "named", c.model), ModelError, "cannot load"),
    Case("not onnx", lambda c: setattr(c, "model", c.file("x.onnx", b"PK\x03\x04 a zip, not a model" * 8))
         or setattr(c, "named", c.model), ModelError, "cannot load"),
    Case("graph input names", lambda c: c.bad_model(input_names=("l", "r")), ModelError, "graph inputs are"),
    Case("graph output name", lambda c: c.bad_model(output_name="depth"), ModelError, "expected 'disparity'"),
    Case("graph output rank", lambda c: c.bad_model(output_rank=3), ModelError, "rank 4"),
    Case("graph input type", lambda c: c.bad_model(input_type=TensorProto.DOUBLE), ModelError, "float32"),
    Case("metadata missing", lambda c: c.bad_model(metadata={"max_disparity": None}), ModelError,
         "max_disparity is missing"),
    Case("metadata colour order", lambda c: c.bad_model(metadata={"input_color_order": "BGR"}), ModelError,
         "input_color_order"),
    Case("non-finite model output", lambda c: c.bad_model(nan=True), InferenceError, "non-finite"),
]


@pytest.fixture
def ctx(tmp_path, toy_calibration) -> Ctx:
    tmp = tmp_path / "in"
    tmp.mkdir()
    c = Ctx(tmp=tmp, left=tmp / "l.png", right=tmp / "r.png", calib=None, model=None,
            calibration=dataclasses.replace(toy_calibration, image_size=None))
    c.image("l.png", _texture(0))
    c.image("r.png", _texture(1))
    c.calib = write_calibration(tmp / "cam.yaml", c.calibration)
    c.model = make_model(tmp / "model.onnx", c=10.0)
    return c


def spoiled(ctx: Ctx, case: Case, monkeypatch) -> Ctx:
    case.spoil(ctx)
    assert ctx.named is not None, case.name
    return ctx


def assert_one_line_naming(message: str, ctx: Ctx, case: Case) -> None:
    assert "\n" not in message
    assert str(ctx.named) in message, message
    assert case.fragment in message, message


@pytest.mark.parametrize("case", CASES, ids=[c.name for c in CASES])
def test_api(ctx, case, monkeypatch):
    spoiled(ctx, case, monkeypatch)
    with pytest.raises(case.error) as e:
        DepthEstimator(ctx.model, ctx.calib).predict(ctx.left, ctx.right)
    assert_one_line_naming(str(e.value), ctx, case)


def run_cli(ctx: Ctx, out: Path, *extra):
    args = [ctx.left, ctx.right, "-o", out, *extra]
    if ctx.calib is not None:
        args += ["--calib", ctx.calib]
    if ctx.model is not None:
        args += ["--model", ctx.model]
    return CliRunner().invoke(main, [str(a) for a in args])


def assert_cli_failed_cleanly(res, out: Path, status: int = 2) -> str:
    assert res.exit_code == status, res.output
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("rresm-infer: "), res.stderr
    assert "Traceback" not in res.output and res.stdout == ""
    assert not out.exists() or list(out.iterdir()) == []
    return lines[0]


@pytest.mark.parametrize("case", CASES, ids=[c.name for c in CASES])
def test_cli(ctx, case, monkeypatch, tmp_path):
    spoiled(ctx, case, monkeypatch)
    out = tmp_path / "out"
    line = assert_cli_failed_cleanly(run_cli(ctx, out, "--json"), out)
    assert line.startswith("rresm-infer: error: ")
    assert_one_line_naming(line, ctx, case)


def test_default_model_checksum_mismatch(ctx, monkeypatch, tmp_path):
    _default_model_with_wrong_card(ctx, monkeypatch)
    with pytest.raises(ModelError, match="does not match the model card") as e:
        DepthEstimator(None, ctx.calib)
    assert str(e.value).startswith(f"{ctx.named}: ")
    out = tmp_path / "out"
    line = assert_cli_failed_cleanly(run_cli(ctx, out), out)
    assert f"{ctx.named}: sha256" in line and "does not match the model card" in line


# --- accepted and converted: the result must equal that of the plain 8-bit colour pair


def _accepted_variants(left: np.ndarray, right: np.ndarray) -> dict[str, tuple[bytes, bytes, np.ndarray, np.ndarray]]:
    """name -> (left file, right file, expected 8-bit BGR left, right)."""
    grey_l, grey_r = left[..., 1], right[..., 1]
    opaque = np.full(left.shape[:2], 255, np.uint8)
    palette = [(0, 0, 0), (200, 30, 90), (20, 220, 140), (250, 250, 10)]
    idx_l, idx_r = left[..., 0] % 4, right[..., 0] % 4
    bgr_palette = np.array([p[::-1] for p in palette], np.uint8)
    return {
        "16-bit": (_png(left.astype(np.uint16) * 257), _png(right.astype(np.uint16) * 257), left, right),
        "greyscale": (_png(grey_l), _png(grey_r), np.dstack([grey_l] * 3), np.dstack([grey_r] * 3)),
        "opaque rgba": (_png(np.dstack([left, opaque])), _png(np.dstack([right, opaque])), left, right),
        "palette": (palette_png(idx_l, palette), palette_png(idx_r, palette), bgr_palette[idx_l], bgr_palette[idx_r]),
    }


@pytest.mark.parametrize("kind", ["16-bit", "greyscale", "opaque rgba", "palette"])
def test_accepted_kinds_match_the_8bit_pair(ctx, kind, tmp_path):
    red = make_model(ctx.tmp / "red.onnx", a=100.0)  # disparity = 100 * red / 255: the conversion shows exactly
    l_bytes, r_bytes, l_ref, r_ref = _accepted_variants(_texture(0), _texture(1))[kind]
    left, right = ctx.file(f"{kind}_l.png", l_bytes), ctx.file(f"{kind}_r.png", r_bytes)
    est = DepthEstimator(red, ctx.calib)
    got, ref = est.predict(left, right), est.predict(l_ref, r_ref)
    np.testing.assert_array_equal(got.disparity, ref.disparity)
    np.testing.assert_array_equal(got.rectified_right, ref.rectified_right)
    ctx.left, ctx.right, ctx.model = left, right, red
    res = run_cli(ctx, tmp_path / "out", "--json")
    assert res.exit_code == 0, res.output


# --- failures midway through a run


def _folders(ctx: Ctx, n: int) -> tuple[Path, Path]:
    lf, rf = ctx.tmp / "L", ctx.tmp / "R"
    lf.mkdir()
    rf.mkdir()
    for i in range(n):
        cv2.imwrite(str(lf / f"f{i}.png"), _texture(2 * i))
        cv2.imwrite(str(rf / f"f{i}.png"), _texture(2 * i + 1))
    return lf, rf


def _outputs_are_whole(out: Path, stems: list[str]) -> None:
    names = sorted(p.name for p in out.iterdir())
    assert not [n for n in names if n.startswith(".") or n.endswith(".part")], names  # no temp files
    expected = sorted(f"{s}_{kind}" for s in stems
                      for kind in ("depth.png", "depth.tiff", "disparity.png", "depth_color.png"))
    assert names == expected
    for name in names:
        assert cv2.imread(str(out / name), cv2.IMREAD_UNCHANGED) is not None, name  # each decodes whole


def test_corrupt_pair_midway_stops_with_earlier_pairs_whole(ctx, tmp_path):
    lf, rf = _folders(ctx, 3)
    bad = rf / "f1.png"
    bad.write_bytes(bad.read_bytes()[:100])
    ctx.left, ctx.right = lf, rf
    out = tmp_path / "out"
    res = run_cli(ctx, out)
    assert res.exit_code == 2
    assert res.stderr.strip().splitlines()[-1] == f"rresm-infer: error: {bad}: PNG file is truncated (no IEND chunk)"
    _outputs_are_whole(out, ["f0"])


def test_disk_full_midway_leaves_no_partial_files(ctx, tmp_path, monkeypatch):
    """The 6th file written (2nd of pair f1) fails inside the write: pair f1 must vanish whole, f0 stay whole."""
    from rresm_infer import formats

    lf, rf = _folders(ctx, 3)
    ctx.left, ctx.right = lf, rf
    real_fdopen = formats.os.fdopen
    opened = []

    class FullDisk:
        def __init__(self, f):
            self.f = f

        def __enter__(self):
            return self

        def __exit__(self, *exc):
            self.f.close()

        def write(self, data):
            self.f.write(data[: len(data) // 2])  # half the bytes reach the temp file, then the disk is full
            raise OSError(28, "No space left on device", self.f.name)

    def fdopen(fd, mode="r", *args, **kwargs):
        f = real_fdopen(fd, mode, *args, **kwargs)
        opened.append(fd)
        return FullDisk(f) if len(opened) == 6 else f

    monkeypatch.setattr(formats.os, "fdopen", fdopen)
    out = tmp_path / "out"
    res = run_cli(ctx, out)
    assert res.exit_code == 2 and "No space left on device" in res.stderr
    assert len(res.stderr.strip().splitlines()[-1:]) == 1 and "Traceback" not in res.output
    _outputs_are_whole(out, ["f0"])


def test_unexpected_exception_is_one_internal_error_line(ctx, tmp_path, monkeypatch):
    def broken(self, left, right, **kwargs):
        raise RuntimeError("something the SDK did not foresee")

    monkeypatch.setattr(DepthEstimator, "predict", broken)
    out = tmp_path / "out"
    line = assert_cli_failed_cleanly(run_cli(ctx, out), out, status=1)
    assert line == ("rresm-infer: internal error: RuntimeError: something the SDK did not foresee "
                    "(a bug; RRESM_INFER_TRACEBACK=1 shows where)")


def test_bad_option_values_are_usage_errors(ctx, tmp_path):
    out = tmp_path / "out"
    for extra in (["--scale", "0"], ["--scale", "abc"], ["--provider", "gpu"], ["--focal-px", "100"],
                  ["--target-disparity", "0"], ["--target-disparity", "-70"]):
        line = assert_cli_failed_cleanly(run_cli(ctx, out, *extra), out)
        assert line.startswith("rresm-infer: error: ")
