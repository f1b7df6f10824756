"""File formats for disparity and depth maps, shared by the runtime writers, evaluation and the training loaders.

- uint16 PNG, value x 256, 0 = unknown: the SCARED / SERV-CT convention for depth (mm) and disparity (px).
- PFM: Middlebury's float disparity format (inf = unknown).
- The plain folder layout of a stereo set: ``left/``, ``right/``, ``disparity/`` with files paired by sorted stem.
"""
from __future__ import annotations

import os
import re
import stat
import sys
import tempfile
import threading
import zlib
from collections.abc import Callable, Iterator, Mapping
from contextlib import contextmanager
from pathlib import Path

import cv2
import numpy as np

from .errors import ImageError, RRESMError

PNG_SCALE = 256.0
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")
DISPARITY_SUFFIXES = (".png", ".pfm", ".npy", ".tiff", ".tif")


class OutputError(RRESMError, OSError):
    """An output file or folder cannot be written (not a folder, no permission, disk full, in the way)."""


_FILE_KINDS = (
    (stat.S_ISDIR, "a directory"),
    (stat.S_ISFIFO, "a FIFO (named pipe)"),
    (stat.S_ISCHR, "a character device (such as /dev/zero)"),
    (stat.S_ISBLK, "a block device"),
    (stat.S_ISSOCK, "a socket"),
    (stat.S_ISREG, "a regular file"),
)


def file_kind(mode: int) -> str:
    """What a non-regular ``st_mode`` is, in words for an error message."""
    return next((name for test, name in _FILE_KINDS if test(mode)), "an unknown kind of file")


def require_regular_file(path: str | Path, error: type[RRESMError], what: str) -> os.stat_result:
    """The stat of ``path`` (links followed), or ``error`` naming it when it is missing or not a regular file.

    Checked before anything opens the file: opening a FIFO blocks until a writer comes, and /dev/zero (or a link
    named ``left.png`` to it) reads until memory runs out.
    """
    try:
        st = os.stat(path)
    except FileNotFoundError:
        raise error(f"{what} file not found", path) from None
    except OSError as e:
        raise error(f"cannot read {what} ({e.strerror or e})", path) from None
    if not stat.S_ISREG(st.st_mode):
        raise error(f"{what} is {file_kind(st.st_mode)}, not a regular file", path)
    return st


def read_regular_file(path: str | Path, error: type[RRESMError], what: str, max_bytes: int) -> bytes:
    """The bytes of a regular file of at most ``max_bytes``, never blocking and never reading without bound.

    Opened with O_NONBLOCK and checked again on the open descriptor, so a FIFO swapped in after the stat cannot
    block either.
    """
    st = require_regular_file(path, error, what)
    if st.st_size > max_bytes:
        raise error(f"{what} file is {st.st_size} bytes, more than the {max_bytes} any accepted {what} needs", path)
    try:
        fd = os.open(path, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_CLOEXEC", 0))
    except OSError as e:
        raise error(f"cannot read {what} ({e.strerror or e})", path) from None
    try:
        if not stat.S_ISREG(os.fstat(fd).st_mode):
            raise error(f"{what} is {file_kind(os.fstat(fd).st_mode)}, not a regular file", path)
        with open(fd, "rb", closefd=False) as f:
            data = f.read(max_bytes + 1)
    except OSError as e:
        raise error(f"cannot read {what} ({e.strerror or e})", path) from None
    finally:
        os.close(fd)
    if len(data) > max_bytes:
        raise error(f"{what} file grew past {max_bytes} bytes while being read", path)
    return data


# C libraries (libpng, libjpeg, OpenCV's and OpenVINO's loggers) write to file descriptor 2 itself, below Python;
# one capture at a time redirects it.
_STDERR_LOCK = threading.Lock()
_CAPTURE_LIMIT = 8192


@contextmanager
def c_stderr_captured() -> Iterator[list[str]]:
    """File descriptor 2 sent to a temporary file for the block; the list gets what was written there.

    Every failure the SDK reports is one line; a C library's own ``libpng error: ...`` or coloured log line
    printed before it would make two. Callers fold the captured text into their error where it helps. Other
    threads' stderr writes during the block land here too, so blocks are kept to one library call.
    """
    said: list[str] = []
    with _STDERR_LOCK:
        try:
            saved = os.dup(2)
        except OSError:  # fd 2 closed, or no descriptors left: nothing to protect
            yield said
            return
        try:
            with tempfile.TemporaryFile() as sink:
                sys.stderr.flush()
                os.dup2(sink.fileno(), 2)
                try:
                    yield said
                finally:
                    os.dup2(saved, 2)
                    sink.seek(0)
                    said.append(sink.read(_CAPTURE_LIMIT).decode("utf-8", "replace"))
        finally:
            os.close(saved)


# FFmpeg starts its lines with the component and its address ("[mov,mp4,m4a,3gp,3g2,mj2 @ 0x55af3c1fe900] "),
# OpenCV's logger with its level and source location ("[ WARN:0@0.010] global cap.cpp:480 open "): neither
# tells a user anything.
_LIBRARY_PREFIX = re.compile(r"^(\[[^\]]* @ 0x[0-9a-fA-F]+\]|\[ ?[A-Z]+:[^\]]*\] global \S+ \w+)\s*")


def library_said(said: str) -> str:
    """A C library's error line (``libpng error: ...`` before warnings) out of what it printed, one line, or ""."""
    lines = [_LIBRARY_PREFIX.sub("", " ".join(line.split())) for line in said.splitlines() if line.strip()]
    errors = [line for line in lines if "error" in line.lower()]
    return (errors or lines or [""])[0][:200]


def _new_file_mode() -> int:
    """The mode open() would give a new file: 0o666 less the umask.

    Linux reports the umask in /proc; elsewhere it can only be read by setting it, which is briefly visible to
    other threads, so that is the fallback only.
    """
    try:
        with open("/proc/self/status", encoding="ascii") as f:
            umask = next(int(line.split()[1], 8) for line in f if line.startswith("Umask:"))
    except (OSError, StopIteration, ValueError, IndexError):
        umask = os.umask(0o022)
        os.umask(umask)
    return 0o666 & ~umask


def _write_error(e: OSError, path: Path) -> OutputError:
    """An OSError from writing ``path`` (or its hidden temporary) as one line naming ``path`` itself."""
    return OutputError(f"cannot write output ({e.strerror or e})", path)


def _write_temp(path: Path, data: bytes) -> Path:
    """``data`` in a new hidden temporary beside ``path`` (same folder, so the rename cannot cross devices).

    mkstemp creates the file 0600; it gets the usual umask-respecting mode before the rename, so outputs are as
    readable as any other file the user writes.
    """
    try:
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".part")
    except OSError as e:
        raise _write_error(e, path) from None
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            if hasattr(os, "fchmod"):
                os.fchmod(f.fileno(), _new_file_mode())
            else:
                os.chmod(tmp, _new_file_mode())
    except BaseException as e:
        Path(tmp).unlink(missing_ok=True)
        if isinstance(e, OSError) and not isinstance(e, OutputError):
            raise _write_error(e, path) from None
        raise
    return Path(tmp)


def _replace(tmp: Path, path: Path) -> None:
    try:
        os.replace(tmp, path)
    except OSError as e:
        raise _write_error(e, path) from None


def atomic_write(path: str | Path, data: bytes) -> None:
    """Write ``data`` to a temporary name beside ``path``, then rename: a reader never sees half a file.

    Failures are an OutputError (also an OSError) naming ``path``, never the hidden temporary.
    """
    path = Path(path)
    tmp = _write_temp(path, data)
    try:
        _replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


class _StopDeferral:
    """How many groups of writes are in progress, and the stop a signal handler queued meanwhile."""

    def __init__(self) -> None:
        self.depth = 0
        self.pending: Callable[[], None] | None = None
        self.lock = threading.Lock()  # for writers in several threads; the handler only reads depth


_DEFERRAL = _StopDeferral()


def run_when_writes_end(stop: Callable[[], None]) -> bool:
    """For a SIGINT/SIGTERM handler: while a group of files is being written, keep ``stop`` (which raises) for the
    moment the group is whole and return True; else return False and let the handler stop at once.

    Masking the signals would not do: Python runs handlers in the main thread whichever thread (onnxruntime's
    workers among them) the kernel delivered the signal to.
    """
    if _DEFERRAL.depth == 0:
        return False
    _DEFERRAL.pending = stop
    return True


@contextmanager
def signals_deferred() -> Iterator[None]:
    """A block whose files are never cut in half by a stop request of a handler that uses
    :func:`run_when_writes_end`: the queued stop runs when the outermost block ends."""
    with _DEFERRAL.lock:
        _DEFERRAL.depth += 1
    try:
        yield
    finally:
        with _DEFERRAL.lock:
            _DEFERRAL.depth -= 1
            stop = _DEFERRAL.pending if _DEFERRAL.depth == 0 else None
            if stop is not None:
                _DEFERRAL.pending = None
        if stop is not None:
            stop()


def _check_replaceable(path: Path) -> None:
    """A directory where an output goes fails the rename; found before anything is written or moved."""
    try:
        st = os.lstat(path)
    except FileNotFoundError:
        return
    except OSError as e:
        raise _write_error(e, path) from None
    if stat.S_ISDIR(st.st_mode):
        raise OutputError("is a directory in the way of an output file; move it away", path)


def _backup(path: Path) -> Path | None:
    """A hard link to the file now at ``path``, to put back if a later rename of the group fails."""
    if not os.path.lexists(path):
        return None
    backup = Path(tempfile.mktemp(dir=path.parent, prefix=f".{path.name}.", suffix=".old"))
    try:
        os.link(path, backup, follow_symlinks=False)
    except OSError:  # no hard links here (some network or FAT file systems): the group is then only best-effort
        return None
    return backup


def _replace_all(temps: Mapping[Path, Path]) -> None:
    """Rename every temporary onto its output; if one fails, the ones already moved are undone."""
    moved: list[tuple[Path, Path | None]] = []
    try:
        for path, tmp in temps.items():
            backup = _backup(path)
            try:
                _replace(tmp, path)
            except BaseException:
                if backup is not None:
                    backup.unlink(missing_ok=True)
                raise
            moved.append((path, backup))
    except BaseException:
        for path, backup in reversed(moved):
            if backup is not None:
                os.replace(backup, path)
            else:
                path.unlink(missing_ok=True)
        raise
    finally:
        for _, backup in moved:
            if backup is not None:
                backup.unlink(missing_ok=True)


def write_all_or_nothing(files: Mapping[str | Path, bytes]) -> list[Path]:
    """Write a group of files (one pair's outputs) so that afterwards either all are new or all are as before.

    Every file goes to a hidden temporary beside its output first; only when all are written are they renamed
    into place, and a failed rename undoes the earlier ones from hard-link backups. A stop request (SIGINT,
    SIGTERM through a handler that uses :func:`run_when_writes_end`, as rresm-infer's) waits meanwhile
    (:func:`signals_deferred`), so it never leaves a partial group or a temporary.
    Returns the paths, in the given order.
    """
    paths = [Path(p) for p in files]
    temps: dict[Path, Path] = {}
    with signals_deferred():
        try:
            for path in paths:
                _check_replaceable(path)
            for path, data in zip(paths, files.values()):
                temps[path] = _write_temp(path, data)
            _replace_all(temps)
        finally:
            for tmp in temps.values():
                tmp.unlink(missing_ok=True)
    return paths


def check_output_folder(folder: str | Path) -> Path:
    """``folder`` as a Path, once it is (or can be created as) a writable directory; else an OutputError naming it.

    Checked before any inference, so a bad ``-o`` costs no run. Permission bits do not tell everything (root may
    write anywhere by them, yet not in /proc; a read-only mount), so a file is made there and removed, with the
    folders made for it: nothing is left. An empty name is refused: Path("") is the current directory, which
    nobody means by it.
    """
    if not str(folder).strip():
        raise OutputError("the output folder name is empty; give a folder such as rresm_out")
    path = Path(folder)
    existing = path
    while not os.path.lexists(existing) and existing != existing.parent:
        existing = existing.parent
    try:
        st = os.stat(existing)
    except OSError as e:  # e.g. a dangling symlink on the way
        raise OutputError(f"cannot use output folder ({e.strerror or e})", path) from None
    if not stat.S_ISDIR(st.st_mode):
        if existing == path:
            raise OutputError(f"output folder is {file_kind(st.st_mode)}, not a folder", path)
        raise OutputError(f"output folder cannot be created ({existing} is {file_kind(st.st_mode)})", path)
    if not os.access(existing, os.W_OK | os.X_OK):
        what = "output folder is not writable" if existing == path else f"cannot create output folder in {existing}"
        raise OutputError(f"{what} (permission denied)", path)
    _probe_writable(path, existing)
    return path


def _probe_writable(path: Path, existing: Path) -> None:
    """Create ``path`` (below ``existing``, which is there) and a file in it, then remove both."""
    missing = [p for p in [path, *path.parents] if p not in (existing, *existing.parents)][::-1]
    made: list[Path] = []
    try:
        for folder in missing:
            try:
                os.mkdir(folder)
            except FileExistsError:  # another run made it meanwhile: it is not ours to remove
                continue
            made.append(folder)
        fd, probe = tempfile.mkstemp(dir=path, prefix=".rresm-probe.")
        os.close(fd)
        os.unlink(probe)
    except OSError as e:
        what = "output folder is not writable" if not missing else "cannot create output folder"
        raise OutputError(f"{what} ({e.strerror or e})", path) from None
    finally:
        for folder in reversed(made):
            try:
                os.rmdir(folder)
            except OSError:
                pass  # no longer empty: another run writes there now


# The tEXt keyword under which our uint16 PNGs record their scale, so a reader needs no outside knowledge of it.
PNG_SCALE_KEY = "scale"


def encode_uint16_png(values: np.ndarray, scale: float = PNG_SCALE) -> bytes:
    """Float map -> uint16 PNG bytes of round(value * scale), the scale in a tEXt chunk (:data:`PNG_SCALE_KEY`);
    NaN, inf, <= 0 and overflow become 0 (unknown)."""
    if not (isinstance(scale, (int, float, np.number)) and 0 < scale < float("inf")):
        raise ValueError(f"scale must be a positive, finite number, got {scale!r}")
    v = np.asarray(values, dtype=np.float64) * scale
    ok = np.isfinite(v) & (v > 0) & (v <= 65535)
    out = np.where(ok, np.rint(np.where(ok, v, 0)), 0).astype(np.uint16)
    success, buf = cv2.imencode(".png", out)
    if not success:
        raise ImageError("could not encode a uint16 PNG")
    return with_png_text(buf.tobytes(), {PNG_SCALE_KEY: f"{float(scale):g}"})


def with_png_text(png: bytes, text: Mapping[str, str]) -> bytes:
    """``png`` with a tEXt chunk per (keyword, Latin-1 text) inserted after its IHDR chunk."""
    ihdr_end = 8 + 4 + 4 + 13 + 4  # signature, IHDR's length, type, 13 data bytes and CRC
    chunks = b""
    for key, value in text.items():
        body = b"tEXt" + key.encode("latin-1") + b"\0" + value.encode("latin-1")
        chunks += len(body[4:]).to_bytes(4, "big") + body + zlib.crc32(body).to_bytes(4, "big")
    return png[:ihdr_end] + chunks + png[ihdr_end:]


def png_text(data: bytes) -> dict[str, str]:
    """The tEXt chunks of PNG ``data`` before its image data, keyword -> text; {} for anything else."""
    found: dict[str, str] = {}
    pos = 8
    while data[:8] == b"\x89PNG\r\n\x1a\n" and pos + 8 <= len(data):
        length, kind = int.from_bytes(data[pos:pos + 4], "big"), data[pos + 4:pos + 8]
        if kind == b"IDAT":
            break
        if kind == b"tEXt":
            key, _, value = data[pos + 8:pos + 8 + length].partition(b"\0")
            found[key.decode("latin-1")] = value.decode("latin-1")
        pos += 12 + length
    return found


def write_uint16_png(path: str | Path, values: np.ndarray, scale: float = PNG_SCALE) -> None:
    atomic_write(path, encode_uint16_png(values, scale))


def read_uint16_png(path: str | Path, scale: float | None = None) -> np.ndarray:
    """uint16 PNG -> float32 map of value / scale, NaN where the file holds 0. ``scale`` None: the one the file
    records (:func:`encode_uint16_png`), else :data:`PNG_SCALE`."""
    data = read_regular_file(path, ImageError, "image", 1 << 31)
    raw = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if raw is None:
        raise ImageError("not a readable image", path)
    if raw.ndim != 2 or raw.dtype != np.uint16:
        raise ImageError(f"expected a single-channel uint16 PNG, got {raw.dtype} with shape {raw.shape}", path)
    if scale is None:
        recorded = png_text(data).get(PNG_SCALE_KEY)
        try:
            scale = PNG_SCALE if recorded is None else float(recorded)
        except ValueError:
            raise ImageError(f"the PNG's {PNG_SCALE_KEY} text is {recorded[:20]!r}, not a number", path) from None
        if not 0 < scale < float("inf"):
            raise ImageError(f"the PNG's {PNG_SCALE_KEY} text is {recorded!r}, not a positive scale", path)
    out = raw.astype(np.float32) / np.float32(scale)
    out[raw == 0] = np.nan
    return out


def read_pfm(path: str | Path) -> np.ndarray:
    """Read a PFM file (Middlebury) into a float32 array, top row first, inf kept as inf."""
    path = Path(path)
    try:
        with open(path, "rb") as f:
            header = f.readline().strip()
            if header not in (b"Pf", b"PF"):
                raise ImageError("not a PFM file (bad header)", path)
            dims = f.readline().split()
            while dims and dims[0].startswith(b"#"):
                dims = f.readline().split()
            width, height = int(dims[0]), int(dims[1])
            scale = float(f.readline().strip())
            channels = 3 if header == b"PF" else 1
            data = np.frombuffer(f.read(), dtype="<f4" if scale < 0 else ">f4")
    except (OSError, ValueError, IndexError) as e:
        raise ImageError(f"unreadable PFM file ({e})", path) from None
    if data.size != width * height * channels:
        raise ImageError("truncated PFM file", path)
    data = data.reshape(height, width, channels) if channels == 3 else data.reshape(height, width)
    return np.ascontiguousarray(np.flipud(data)).astype(np.float32)


def write_pfm(path: str | Path, values: np.ndarray) -> None:
    values = np.asarray(values, dtype="<f4")
    if values.ndim != 2:
        raise ValueError("write_pfm takes a single-channel map")
    h, w = values.shape
    header = f"Pf\n{w} {h}\n-1.0\n".encode()
    atomic_write(path, header + np.flipud(values).tobytes())


def read_disparity(path: str | Path) -> np.ndarray:
    """Read a disparity map in any of the supported formats; unknown pixels come back as NaN."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix == ".png":
        return read_uint16_png(path)
    if suffix == ".pfm":
        d = read_pfm(path)
    elif suffix == ".npy":
        try:
            d = np.load(path, allow_pickle=False).astype(np.float32)
        except (OSError, ValueError, TypeError) as e:  # incl. object arrays, which only a pickle could load
            raise ImageError(f"not a readable numeric .npy file ({e})", path) from None
    elif suffix in (".tif", ".tiff"):
        d = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if d is None:
            raise ImageError("not a readable TIFF", path)
        d = d.astype(np.float32)
    else:
        raise ImageError(f"unsupported disparity format {suffix!r}", path)
    d = d.copy()
    d[~np.isfinite(d) | (d <= 0)] = np.nan
    return d


def list_folder_pairs(root: str | Path) -> list[tuple[Path, Path, Path | None]]:
    """Pairs of the plain folder layout: (left, right, disparity or None), matched by file stem.

    ``root/left/<stem>.<img>``, ``root/right/<stem>.<img>``, optional ``root/disparity/<stem>.<png|pfm|npy|tiff>``.
    """
    root = Path(root)
    left_dir, right_dir, disp_dir = root / "left", root / "right", root / "disparity"
    if not left_dir.is_dir() or not right_dir.is_dir():
        raise ImageError("expected sub-folders left/ and right/", root)

    def by_stem(folder: Path, suffixes: tuple[str, ...]) -> dict[str, Path]:
        if not folder.is_dir():
            return {}
        return {p.stem: p for p in sorted(folder.iterdir()) if p.suffix.lower() in suffixes}

    lefts, rights = by_stem(left_dir, IMAGE_SUFFIXES), by_stem(right_dir, IMAGE_SUFFIXES)
    disps = by_stem(disp_dir, DISPARITY_SUFFIXES)
    missing = sorted(set(lefts) ^ set(rights))
    if missing:
        raise ImageError(f"left/ and right/ do not pair up; unmatched stems: {', '.join(missing[:5])}", root)
    if not lefts:
        raise ImageError("no images in left/", root)
    return [(lefts[s], rights[s], disps.get(s)) for s in sorted(lefts)]
