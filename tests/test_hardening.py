"""Issue 14: hostile files, huge inputs, signals and re-runs, each through the REAL command in a subprocess.

CliRunner cannot see what C libraries (libpng, onnxruntime, OpenVINO) write to file descriptor 2, nor deliver a
signal, so every case here runs ``python -m rresm_infer`` and reads its stderr: exit status 2 and exactly one line
naming the file, within a few seconds (or exit 0 where the input is valid). Tiny images and the toy graphs of
conftest keep the file to a few seconds of inference in all.
"""
from __future__ import annotations

import gc
import json
import os
import signal
import struct
import subprocess
import sys
import tempfile
import time
import zlib
from pathlib import Path

import cv2
import numpy as np
import pytest

from rresm_infer import DepthEstimator
from rresm_infer import formats
from rresm_infer.calibration import StereoCalibration
from rresm_infer.rectification import MAX_CACHED_RECTIFIERS

from conftest import make_model

H, W = 48, 64
FAST_S = 10.0  # "within a few seconds", with room for a loaded 2-core machine
MAX_CHILD_RSS_MB = 600  # "without growing memory beyond a few hundred MB"
OUTPUTS = ("depth.png", "depth.tiff", "disparity.png", "depth_color.png")
DEPTH = ("--focal-px", "60", "--baseline-mm", "4")  # depth without a calibration: all four files


def texture(seed: int, h: int = H, w: int = W) -> np.ndarray:
    noise = np.random.default_rng(seed).random((h // 4 + 1, w // 4 + 1, 3)).astype(np.float32)
    return (cv2.resize(noise, (w, h), interpolation=cv2.INTER_CUBIC).clip(0, 1) * 255).astype(np.uint8)


def encode(suffix: str, image: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(suffix, image)
    assert ok
    return buf.tobytes()


def png_chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))


def declared_png(width: int, height: int, idat: bytes) -> bytes:
    """A greyscale PNG whose IHDR declares width x height, with the IDAT given."""
    header = struct.pack(">IIBBBBB", width, height, 8, 0, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + png_chunk(b"IHDR", header) + png_chunk(b"IDAT", idat) + png_chunk(b"IEND", b"")


def _peak_rss_mb(pid: int, argv: list[str]) -> float | None:
    """VmHWM (MB) of ``pid`` once it runs ``argv``, None before its exec or after it ended. Read from /proc rather
    than wait4's ru_maxrss: that counts the forking test process's own resident memory (900 MB after the export
    tests), which the kernel carries into the child's maximum at exec."""
    try:
        with open(f"/proc/{pid}/cmdline", "rb") as f:
            if f.read().split(b"\0")[:len(argv)] != [a.encode() for a in argv]:
                return None
        with open(f"/proc/{pid}/status", encoding="ascii") as f:
            return next(int(line.split()[1]) / 1024 for line in f if line.startswith("VmHWM:"))
    except (OSError, StopIteration):
        return None


def cli(*args, timeout: float = 60, script: str | None = None) -> subprocess.CompletedProcess:
    """The real command; ``script`` runs instead of ``-m rresm_infer`` (to inject a fault), with the same argv.

    ``peak_rss_mb`` on the result is that run's own peak resident memory, polled from /proc every 5 ms.
    """
    head = [sys.executable, "-c", script] if script else [sys.executable, "-m", "rresm_infer"]
    argv = [*head, *map(str, args)]
    peak = 0.0
    with tempfile.TemporaryFile("w+") as out, tempfile.TemporaryFile("w+") as err:
        proc = subprocess.Popen(argv, stdout=out, stderr=err, text=True)
        deadline = time.monotonic() + timeout
        while proc.poll() is None:
            peak = max(peak, _peak_rss_mb(proc.pid, argv) or 0.0)
            if time.monotonic() > deadline:
                proc.kill()
                proc.wait()
                raise subprocess.TimeoutExpired(argv, timeout)
            time.sleep(0.005)
        out.seek(0)
        err.seek(0)
        res = subprocess.CompletedProcess(argv, proc.returncode, out.read(), err.read())
    res.peak_rss_mb = peak  # type: ignore[attr-defined]
    return res


def one_line_error(res: subprocess.CompletedProcess, named: str | Path, fragment: str, status: int = 2) -> str:
    lines = res.stderr.splitlines()
    assert res.returncode == status, res.stderr
    assert len(lines) == 1, res.stderr
    assert lines[0].startswith("rresm-infer: error: "), lines[0]
    assert str(named) in lines[0] and fragment in lines[0], lines[0]
    return lines[0]


def timed_error(*args, named: str | Path, fragment: str, **kwargs) -> str:
    t0 = time.monotonic()
    res = cli(*args, **kwargs)
    elapsed = time.monotonic() - t0
    line = one_line_error(res, named, fragment)
    assert elapsed < FAST_S, f"{elapsed:.1f} s"
    assert res.peak_rss_mb < MAX_CHILD_RSS_MB, f"the run took {res.peak_rss_mb:.0f} MB"
    return line


@pytest.fixture
def pair(tmp_path) -> tuple[Path, Path]:
    left, right = tmp_path / "l.png", tmp_path / "r.png"
    left.write_bytes(encode(".png", texture(0)))
    right.write_bytes(encode(".png", texture(1)))
    return left, right


@pytest.fixture
def model(tmp_path) -> Path:
    return make_model(tmp_path / "model.onnx", c=10.0)


# --- images: only regular files, a pixel limit from the header, trailers accepted, decoders silenced


def test_fifo_as_left_image_fails_at_once(tmp_path, pair, model):
    fifo = tmp_path / "left.png"
    os.mkfifo(fifo)
    timed_error(fifo, pair[1], "--model", model, "-o", tmp_path / "out", named=fifo,
                fragment="is a FIFO (named pipe), not a regular file")


@pytest.mark.parametrize("how", ["device", "symlink"])
def test_dev_zero_as_left_image_is_not_read(tmp_path, pair, model, how):
    left = Path("/dev/zero")
    if how == "symlink":
        left = tmp_path / "left.png"
        left.symlink_to("/dev/zero")
    timed_error(left, pair[1], "--model", model, "-o", tmp_path / "out", named=left,
                fragment="is a character device (such as /dev/zero), not a regular file")


def test_folder_as_one_view_is_named(tmp_path, pair, model):
    folder = tmp_path / "left.png"
    folder.mkdir()
    timed_error(folder, pair[1], "--model", model, "-o", tmp_path / "out", named=folder, fragment="is a folder")


@pytest.mark.parametrize("width, height", [(20000, 20000), (10000, 10000), (4000, 4000)])
def test_huge_declared_size_is_refused_from_the_header(tmp_path, model, width, height):
    """A small file declaring a huge image: refused before decoding (the 20000x20000 one cost 12 GB before)."""
    big = tmp_path / "big.png"
    big.write_bytes(declared_png(width, height, zlib.compress(bytes(width + 1) * 64, 9)))
    line = timed_error(big, big, "--model", model, "-o", tmp_path / "out", named=big,
                       fragment=f"image is {width}x{height}")
    assert "more than max_pixels 8847360" in line and "--max-pixels" in line


def test_max_pixels_option_lowers_and_raises_the_limit(tmp_path, pair, model):
    out = tmp_path / "out"
    timed_error(*pair, "--model", model, "-o", out, "--max-pixels", "3000", named=pair[0],
                fragment="more than max_pixels 3000")
    assert cli(*pair, "--model", model, "-o", out, "--max-pixels", str(W * H), "--json").returncode == 0
    res = cli(*pair, "--model", model, "-o", out, "--max-pixels", "0")
    assert res.returncode == 2 and len(res.stderr.splitlines()) == 1 and "--max-pixels" in res.stderr


def test_valid_files_with_trailing_bytes_are_accepted(tmp_path, model):
    """libpng ignores bytes after IEND and libjpeg bytes after EOI; so do we (refused as "truncated" before)."""
    files = []
    for i, (suffix, tail) in enumerate([(".png", bytes(33) + b"appended text"), (".png", b"x" * 4000),
                                        (".jpg", b"trailer " * 300), (".jpg", b"\0" * 2000)]):
        f = tmp_path / f"v{i}{suffix}"
        f.write_bytes(encode(suffix, texture(i)) + tail)
        files.append(f)
    out = tmp_path / "out"
    for left, right in (files[:2], files[2:]):
        res = cli(left, right, "--model", model, "-o", out, *DEPTH, "--json")
        assert res.returncode == 0 and res.stderr == "", res.stderr
        assert len(json.loads(res.stdout)["pairs"][0]["files"]) == 4


def _bad_crc(png: bytes) -> bytes:
    spoiled = bytearray(png)
    spoiled[40] ^= 0xFF  # inside the IDAT data, its CRC no longer matches
    return bytes(spoiled)


@pytest.mark.parametrize("case", ["bad CRC", "corrupt body", "bomb"])
def test_decoder_messages_never_reach_stderr(tmp_path, pair, model, case):
    """libpng prints ``libpng error: ...`` itself; the command must still say one line."""
    bad = tmp_path / "bad.png"
    if case == "bad CRC":
        bad.write_bytes(_bad_crc(encode(".png", texture(0))))
        fragment = "bad CRC"
    elif case == "corrupt body":  # CRCs fine, the zlib stream inflates to too little image data
        bad.write_bytes(declared_png(W, H, zlib.compress(b"\x07" * 50)))
        fragment = "libpng error"
    else:  # 100000 x 100000 from 10 KB: libpng's own "exceeds user limit" must not show
        bad.write_bytes(declared_png(100000, 100000, zlib.compress(bytes(10 ** 4), 9)))
        fragment = "more than max_pixels"
    line = timed_error(bad, pair[1], "--model", model, "-o", tmp_path / "out", named=bad, fragment=fragment)
    assert line.count("libpng error") <= 1


def test_resized_images_against_a_sizeless_calibration_are_refused(tmp_path, model):
    """0.8x images rectify without complaint against a full-size calibration but give wrong depths."""
    K = np.array([[520.0, 0, 319.5], [0, 520.0, 255.5], [0, 0, 1]])
    calib = tmp_path / "cam.yaml"
    fs = cv2.FileStorage(str(calib), cv2.FILE_STORAGE_WRITE)
    for key, value in (("M1", K), ("D1", np.zeros((1, 5))), ("M2", K), ("D2", np.zeros((1, 5))), ("R", np.eye(3)),
                       ("T", np.array([[-4.1], [0.0], [0.0]]))):
        fs.write(key, value)
    fs.release()
    left, right = tmp_path / "l.png", tmp_path / "r.png"
    left.write_bytes(encode(".png", texture(0, 410, 512)))
    right.write_bytes(encode(".png", texture(1, 410, 512)))
    timed_error(left, right, "--calib", calib, "--model", model, "-o", tmp_path / "out", named=calib,
                fragment="look resized (0.80x)")


# --- models: what a path is, metadata and cards within bounds, runtimes' own logging silenced


@pytest.mark.parametrize("kind", ["directory", "fifo", "dev zero"])
def test_model_that_is_not_a_file_is_named_as_what_it_is(tmp_path, pair, kind):
    what = {"directory": "is a directory", "fifo": "is a FIFO", "dev zero": "is a character device"}[kind]
    path = Path("/dev/zero") if kind == "dev zero" else tmp_path / "m.onnx"
    if kind == "directory":
        path.mkdir()
    elif kind == "fifo":
        os.mkfifo(path)
    line = timed_error(*pair, "--model", path, "-o", tmp_path / "out", named=path, fragment=what)
    assert "not found" not in line


def test_huge_pad_multiple_is_a_model_error(tmp_path, pair):
    bad = make_model(tmp_path / "pad.onnx", c=10.0, metadata={"pad_multiple": "100000"})
    timed_error(*pair, "--model", bad, "-o", tmp_path / "out", named=bad,
                fragment="metadata pad_multiple is 100000, more than any RRESM graph uses")


CARD_SCRIPT = """
import sys
from pathlib import Path
from rresm_infer import session
folder = Path(sys.argv.pop())
session.models_folder = lambda: folder
from rresm_infer.cli import main
main()
"""


def test_model_card_with_a_non_integer_size_is_a_model_error(tmp_path, pair, model):
    folder = tmp_path / "models"
    folder.mkdir()
    (folder / "rresm_default.onnx").write_bytes(model.read_bytes())
    card = folder / "rresm_default.json"
    card.write_text(json.dumps({"files": {"rresm_default.onnx": {"sha256": "0" * 64, "bytes": "many"}}}))
    res = cli(*pair, "-o", tmp_path / "out", folder, script=CARD_SCRIPT)
    one_line_error(res, card, "files.rresm_default.onnx.bytes must be an integer, got 'many'")


def test_onnxruntime_load_errors_are_one_line(tmp_path, pair, model):
    truncated = tmp_path / "t.onnx"
    truncated.write_bytes(model.read_bytes()[:200])
    line = timed_error(*pair, "--model", truncated, "-o", tmp_path / "out", named=truncated,
                       fragment="onnxruntime cannot load the model")
    assert "\x1b[" not in line


def test_openvino_load_error_keeps_its_reason(tmp_path, pair):
    pytest.importorskip("openvino")
    line = timed_error(*pair, "--model", pair[0], "--provider", "openvino", "-o", tmp_path / "out", named=pair[0],
                       fragment="OpenVINO cannot load the model (Unable to read the model")
    assert "Exception from" not in line and "\x1b[" not in line


# --- outputs: -o checked first, a pair all or nothing, write errors name the output


def test_empty_output_name_is_refused(tmp_path, pair, model):
    res = cli(*pair, "--model", model, "-o", "")
    one_line_error(res, "-o", "the output folder name is empty")


@pytest.mark.parametrize("kind", ["file", "under a file"])
def test_bad_output_folder_is_found_before_any_inference(tmp_path, pair, kind):
    """A model whose output is NaN fails at inference: the -o error must come first."""
    nan_model = make_model(tmp_path / "nan.onnx", nan=True)
    blocker = tmp_path / "taken"
    blocker.write_text("a file")
    out = blocker if kind == "file" else blocker / "out"
    line = timed_error(*pair, "--model", nan_model, "-o", out, named=out, fragment="output folder")
    assert "non-finite" not in line


def _outputs(out: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(out.iterdir()) if p.is_file()}


def test_failed_rerun_keeps_the_previous_outputs(tmp_path, pair, model):
    """A directory in the way of one output (l.ply): the re-run fails naming it, the earlier files stay as they
    were (they were deleted before), and no temporary is left."""
    out = tmp_path / "out"
    assert cli(*pair, "--model", model, "-o", out, *DEPTH, "--json").returncode == 0
    before = _outputs(out)
    assert sorted(before) == sorted(f"l_{k}" for k in OUTPUTS)
    (out / "l.ply").mkdir()
    other = make_model(tmp_path / "other.onnx", c=20.0)  # a re-run that would change every file
    timed_error(*pair, "--model", other, "-o", out, *DEPTH, "--ply", named=out / "l.ply", fragment="is a directory")
    assert _outputs(out) == before
    assert sorted(p.name for p in out.iterdir()) == sorted([*before, "l.ply"])


DISK_FULL_SCRIPT = """
import errno, os, sys
real = os.fdopen
class Full:
    def __init__(self, f): self.f = f
    def __enter__(self): return self
    def __exit__(self, *exc): self.f.close()
    def write(self, data): raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
os.fdopen = lambda fd, mode="r", *a, **k: Full(real(fd, mode, *a, **k)) if "w" in mode else real(fd, mode, *a, **k)
from rresm_infer.cli import main
main()
"""


def test_disk_full_names_the_output_not_the_temporary(tmp_path, pair, model):
    out = tmp_path / "out"
    res = cli(*pair, "--model", model, "-o", out, *DEPTH, script=DISK_FULL_SCRIPT)
    line = one_line_error(res, out / "l_depth.png", "cannot write output (No space left on device)")
    assert ".part" not in line
    assert list(out.iterdir()) == []


def test_failed_rename_midway_puts_the_earlier_files_back(tmp_path, monkeypatch):
    """The 3rd of 4 renames fails: the two already renamed get their old contents back, nothing else remains."""
    old = {f"f{i}.bin": f"old {i}".encode() for i in range(3)}  # f3 did not exist before
    for name, data in old.items():
        (tmp_path / name).write_bytes(data)
    real, calls = formats._replace, []

    def flaky(tmp: Path, path: Path) -> None:
        calls.append(path)
        if len(calls) == 3:
            raise formats.OutputError("cannot write output (Input/output error)", path)
        real(tmp, path)

    monkeypatch.setattr(formats, "_replace", flaky)
    with pytest.raises(formats.OutputError, match="f2.bin"):
        formats.write_all_or_nothing({tmp_path / f"f{i}.bin": b"new" for i in range(4)})
    assert _outputs(tmp_path) == old
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(old)


# --- signals: a clean stop, only whole pairs, no temporaries


def _many_pairs(tmp_path: Path, n: int) -> tuple[Path, Path]:
    lf, rf = tmp_path / "L", tmp_path / "R"
    lf.mkdir()
    rf.mkdir()
    left, right = encode(".png", texture(0)), encode(".png", texture(1))
    for i in range(n):
        (lf / f"f{i:04d}.png").write_bytes(left)
        (rf / f"f{i:04d}.png").write_bytes(right)
    return lf, rf


@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGINT])
def test_stop_signal_leaves_only_whole_pairs(tmp_path, model, signum):
    n = 400
    lf, rf = _many_pairs(tmp_path, n)
    out = tmp_path / "out"
    args = [lf, rf, "--model", model, "-o", out, *DEPTH, "--json", "--no-alignment-check"]
    proc = subprocess.Popen([sys.executable, "-m", "rresm_infer", *map(str, args)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 30
        while not (out.is_dir() and len(os.listdir(out)) >= 12):  # a few pairs in: the run is writing
            assert proc.poll() is None and time.monotonic() < deadline, proc.stderr.read() if proc.stderr else ""
            time.sleep(0.005)
        proc.send_signal(signum)
        _, stderr = proc.communicate(timeout=20)
    finally:
        proc.kill() if proc.poll() is None else None
    name = signal.Signals(signum).name
    assert proc.returncode == 128 + signum, stderr
    assert stderr.splitlines() == [f"rresm-infer: error: stopped by {name}; every output written is whole, "
                                   "no partial pair or temporary is left"]
    names = os.listdir(out)
    assert not [x for x in names if x.startswith(".")], names  # no .part or .old temporaries
    stems = {x.split("_", 1)[0] for x in names}
    assert 3 <= len(stems) < n
    assert sorted(names) == sorted(f"{s}_{k}" for s in stems for k in OUTPUTS)


# --- bounded caches: rectifier maps per size, memory over many sizes


def _sizeless_calibration() -> StereoCalibration:
    K = np.array([[120.0, 0, 63.5], [0, 120.0, 47.5], [0, 0, 1]])
    return StereoCalibration(K1=K, D1=np.zeros(5), K2=K, D2=np.zeros(5), R=np.eye(3), T=np.array([-4.0, 0, 0]))


def _rss_mb() -> float:
    with open("/proc/self/status", encoding="ascii") as f:
        return next(int(line.split()[1]) for line in f if line.startswith("VmRSS:")) / 1024


def soak_sizes(model: Path, predicts: int, sizes: int, warmup: int) -> dict[str, float]:
    """Predicts cycling through ``sizes`` widths (height fixed, so the principal point never looks resized)."""
    est = DepthEstimator(model, _sizeless_calibration(), intra_op_threads=1, alignment_check=False)
    widths = [88 + 2 * i for i in range(sizes)]
    images = {w: (texture(w, 96, w), texture(w + 1, 96, w)) for w in widths}
    base = None
    for i in range(predicts):
        result = est.predict(*images[widths[i % sizes]])
        assert result.depth is not None
        del result
        if i + 1 == warmup:
            gc.collect()
            base = _rss_mb()
    gc.collect()
    return {"growth_mb": _rss_mb() - base, "cached": len(est._rectifiers)}


def test_rectifier_cache_is_bounded_over_many_sizes(red_model):
    stats = soak_sizes(red_model, predicts=150, sizes=50, warmup=100)
    print(f"soak: {stats}")
    assert stats["cached"] == MAX_CACHED_RECTIFIERS
    assert stats["growth_mb"] < 100, stats


@pytest.mark.slow
def test_soak_1000_predicts_over_50_sizes(red_model):
    stats = soak_sizes(red_model, predicts=1000, sizes=50, warmup=200)
    print(f"soak: {stats}")
    assert stats["cached"] == MAX_CACHED_RECTIFIERS
    assert stats["growth_mb"] < 100, stats
