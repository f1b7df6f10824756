"""File formats for disparity and depth maps, shared by the runtime writers, evaluation and the training loaders.

- uint16 PNG, value x 256, 0 = unknown: the SCARED / SERV-CT convention for depth (mm) and disparity (px).
- PFM: Middlebury's float disparity format (inf = unknown).
- The plain folder layout of a stereo set: ``left/``, ``right/``, ``disparity/`` with files paired by sorted stem.
"""
from __future__ import annotations

import os
import tempfile
from pathlib import Path

import cv2
import numpy as np

from .errors import ImageError

PNG_SCALE = 256.0
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")
DISPARITY_SUFFIXES = (".png", ".pfm", ".npy", ".tiff", ".tif")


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


def atomic_write(path: str | Path, data: bytes) -> None:
    """Write ``data`` to a temporary name beside ``path``, then rename: a reader never sees half a file.

    mkstemp creates the file 0600; it gets the usual umask-respecting mode before the rename, so outputs are as
    readable as any other file the user writes.
    """
    path = Path(path)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".part")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            if hasattr(os, "fchmod"):
                os.fchmod(f.fileno(), _new_file_mode())
            else:
                os.chmod(tmp, _new_file_mode())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def encode_uint16_png(values: np.ndarray, scale: float = PNG_SCALE) -> bytes:
    """Float map -> uint16 PNG bytes of round(value * scale); NaN, inf, <= 0 and overflow become 0 (unknown)."""
    v = np.asarray(values, dtype=np.float64) * scale
    ok = np.isfinite(v) & (v > 0) & (v <= 65535)
    out = np.where(ok, np.rint(np.where(ok, v, 0)), 0).astype(np.uint16)
    success, buf = cv2.imencode(".png", out)
    if not success:
        raise ImageError("could not encode a uint16 PNG")
    return buf.tobytes()


def write_uint16_png(path: str | Path, values: np.ndarray, scale: float = PNG_SCALE) -> None:
    atomic_write(path, encode_uint16_png(values, scale))


def read_uint16_png(path: str | Path, scale: float = PNG_SCALE) -> np.ndarray:
    """uint16 PNG -> float32 map of value / scale, NaN where the file holds 0."""
    raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if raw is None:
        raise ImageError("not a readable image", path)
    if raw.ndim != 2 or raw.dtype != np.uint16:
        raise ImageError(f"expected a single-channel uint16 PNG, got {raw.dtype} with shape {raw.shape}", path)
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
