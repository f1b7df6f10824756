"""How much memory one network run needs, what the machine has, and the shapes the network accepts at all.

The network's memory has two terms. One grows with the padded input's pixels (features, the cost volume and its
hourglass). The other grows with the square of the Mamba scan's length: each MCA's selective scan is unrolled
into an L x L decay mask per head, over L = max_disparity / 4 + (H + W) / 4 tokens (depth, rows and columns of
the quarter-resolution volume). At one pixel count a long, thin input therefore needs much more than a square one.
The constants bound what onnxruntime's CPU session was measured to take above its loaded state (docs/robustness.md).
"""
from __future__ import annotations

from pathlib import Path

from .errors import ImageError, InferenceError

# Peak bytes above the loaded session: per padded pixel, and per token pair of the scan. The measured peaks fit
# about 1000 B/px + 90 B/pair; these bound every measured run (1.1-1.8x), the arena's growth in steps included.
BYTES_PER_PIXEL = 1300
BYTES_PER_TOKEN_PAIR = 125
# The longer side may be at most this many times the shorter: beyond, the scan's quadratic term dominates and no
# camera of the field is that shape (a video's two views stacked are split first). Crop or split such images.
MAX_ASPECT_RATIO = 8.0


def scan_tokens(height: int, width: int, max_disparity: int) -> float:
    """Tokens of the longest MCA scan for a padded network input of ``height`` x ``width``."""
    return max_disparity / 4 + (height + width) / 4


def network_bytes(height: int, width: int, max_disparity: int, batch: int = 1) -> int:
    """Bytes one run needs above the loaded session for a padded ``batch`` x 3 x ``height`` x ``width`` input."""
    tokens = scan_tokens(height, width, max_disparity)
    return int(batch * (BYTES_PER_PIXEL * height * width + BYTES_PER_TOKEN_PAIR * tokens * tokens))


def available_memory() -> int | None:
    """Bytes this process can still allocate: MemAvailable, capped by a cgroup v2 limit; None where unknown."""
    values = []
    try:
        with open("/proc/meminfo", encoding="ascii") as f:
            values += [int(line.split()[1]) * 1024 for line in f if line.startswith("MemAvailable:")]
    except (OSError, ValueError, IndexError):
        pass
    try:
        limit = Path("/sys/fs/cgroup/memory.max").read_text().strip()
        if limit != "max":
            values.append(int(limit) - int(Path("/sys/fs/cgroup/memory.current").read_text()))
    except (OSError, ValueError):
        pass
    return min(values) if values else None


def check_fits_in_memory(height: int, width: int, max_disparity: int, source: str | Path | None = None,
                         what: str = "the network input", batch: int = 1) -> None:
    """An InferenceError naming ``source`` when a run at this padded size needs more memory than is available."""
    need = network_bytes(height, width, max_disparity, batch)
    free = available_memory()
    if free is not None and need > free:
        raise InferenceError(
            f"{what} {width}x{height} needs about {need / 2**30:.1f} GiB and {max(free, 0) / 2**30:.1f} GiB is "
            "available; use a faster preset, a smaller --scale or smaller images", source)


def check_aspect(width: int, height: int, source: str | Path | None = None) -> None:
    """An ImageError naming ``source`` when the image is more elongated than MAX_ASPECT_RATIO."""
    ratio = max(width, height) / max(1, min(width, height))
    if ratio > MAX_ASPECT_RATIO:
        shown = f"{ratio:.1f}" if ratio < 100 else f"{ratio:.0f}"
        raise ImageError(
            f"image is {width}x{height}, {shown}:1; the network takes at most {MAX_ASPECT_RATIO:g}:1 (its "
            "memory grows with the square of the longer side): crop or split the pair", source)
