"""The network's memory estimate against measured peaks, and the refusals it and the aspect limit make, through the
real command (issue 31, item 5)."""
from __future__ import annotations

import subprocess
import sys
import textwrap
from pathlib import Path

import cv2
import numpy as np
import pytest

from rresm_infer import DepthEstimator, ImageError, InferenceError
from rresm_infer.memory import BYTES_PER_PIXEL, BYTES_PER_TOKEN_PAIR, MAX_ASPECT_RATIO, network_bytes

REPO = Path(__file__).resolve().parents[1]
SHIPPED = REPO / "models" / "rresm_default.onnx"

# One run of the shipped graph in a fresh process, 1 thread: the peak resident memory above the loaded session.
# VmHWM is reset once the session is built (its own build peaks above a small run, and would hide it).
_PEAK = textwrap.dedent("""
    import sys
    import numpy as np
    from rresm_infer.session import StereoSession

    def kb(key):
        return next(int(line.split()[1]) for line in open("/proc/self/status") if line.startswith(key + ":"))

    h, w = int(sys.argv[1]), int(sys.argv[2])
    session = StereoSession(sys.argv[3], "cpu", intra_op_threads=1)
    with open("/proc/self/clear_refs", "w") as f:
        f.write("5")
    loaded = kb("VmRSS")
    x = np.zeros((1, 3, h, w), np.float32)
    session.run(x, x)
    print((kb("VmHWM") - loaded) * 1024)
""")


def measured_peak(height: int, width: int) -> int:
    done = subprocess.run([sys.executable, "-c", _PEAK, str(height), str(width), str(SHIPPED)], capture_output=True,
                          text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    return int(done.stdout.split()[-1])


@pytest.mark.skipif(not SHIPPED.is_file(), reason=f"the shipped model is not at {SHIPPED}")
@pytest.mark.parametrize("height, width", [(64, 640), (256, 256), (32, 2048)])
def test_the_estimate_covers_the_measured_peak(height, width):
    """Square, wide and thin: the estimate is above what the run took, and not wildly (measured: 1.1-1.8x on
    15 shapes from 64x640 to 32x8192 and 768x1024)."""
    peak = measured_peak(height, width)
    estimate = network_bytes(height, width, max_disparity=192)
    assert peak < estimate < 2.5 * peak, (peak, estimate)


def test_the_estimate_grows_with_the_square_of_the_long_side():
    """At the same 262144 pixels, a 32 x 8192 input needs the scan's L x L masks over 2104 tokens, a 512 x 512 one
    over 304: the pixel term alone would give both the same."""
    square, thin = network_bytes(512, 512, 192), network_bytes(32, 8192, 192)
    tokens = (48 + (512 + 512) / 4, 48 + (32 + 8192) / 4)
    assert thin - square == pytest.approx(BYTES_PER_TOKEN_PAIR * (tokens[1] ** 2 - tokens[0] ** 2), rel=1e-9)
    assert square == pytest.approx(BYTES_PER_PIXEL * 512 * 512 + BYTES_PER_TOKEN_PAIR * tokens[0] ** 2, rel=1e-9)
    assert thin > 2 * square


def command(*args, available: int | None = None) -> subprocess.CompletedProcess:
    """rresm-infer in a subprocess; ``available``: the bytes the memory check is told the machine has."""
    if available is None:
        argv = [sys.executable, "-m", "rresm_infer"]
    else:
        argv = [sys.executable, "-c", f"import rresm_infer.memory as m; m.available_memory = lambda: {available}; "
                "from rresm_infer.cli import main; main(prog_name='rresm-infer')"]
    return subprocess.run([*argv, *map(str, args)], capture_output=True, text=True, timeout=300)


def refused(done: subprocess.CompletedProcess, path: Path, fragment: str) -> str:
    lines = done.stderr.strip().splitlines()
    assert done.returncode == 2 and len(lines) == 1, done.stderr
    assert lines[0].startswith(f"rresm-infer: error: {path}: ") and fragment in lines[0], lines[0]
    return lines[0]


def _pair(folder: Path, height: int, width: int) -> tuple[Path, Path]:
    rng = np.random.default_rng(0)
    paths = folder / "l.png", folder / "r.png"
    for path in paths:
        cv2.imwrite(str(path), rng.integers(0, 256, (height, width, 3), dtype=np.uint8))
    return paths


@pytest.mark.parametrize("height, width, extra", [
    (2, 4000, ()),  # once an internal error in the row fit (issue 31, item 6)
    (40, 16000, ()),  # min_network_side would have run it at 160 x 64000
    (2, 25000, ("--no-align-rows",)),  # killed by the kernel at 22.8 GB
    (4000, 2, ()),
])
def test_an_image_beyond_the_aspect_limit_is_one_line(tmp_path, constant_model, height, width, extra):
    left, right = _pair(tmp_path, height, width)
    done = command(left, right, "--model", constant_model, "--focal-px", 500, "--baseline-mm", 4, *extra,
                   "-o", tmp_path / "out")
    ratio = max(width, height) / min(width, height)
    line = refused(done, left, f"image is {width}x{height}, {ratio:.0f}:1;")
    assert f"at most {MAX_ASPECT_RATIO:g}:1" in line and "crop or split" in line
    assert not (tmp_path / "out").exists() or not any((tmp_path / "out").iterdir())


def test_the_aspect_limit_is_an_image_error_in_the_api(constant_model):
    est = DepthEstimator(constant_model, focal_px=500.0, baseline_mm=4.0)
    wide = np.zeros((10, 81, 3), np.uint8)
    with pytest.raises(ImageError, match=r"image is 81x10, 8\.1:1; the network takes at most 8:1"):
        est.predict(wide, wide)
    fits = np.random.default_rng(0).integers(0, 256, (10, 80, 3), dtype=np.uint8)
    assert est.predict(fits, fits).disparity.shape == (10, 80)  # 8:1 itself runs


def test_memory_is_checked_after_min_network_side_enlarges(tmp_path, constant_model):
    """A 320 x 40 pair, enlarged 4x to 1280 x 160 for the network (min_network_side 512): with memory for the
    pair as given but not for the enlarged one, the command refuses in one line naming the input and both sizes;
    with min_network_side off it runs."""
    left, right = _pair(tmp_path, 40, 320)
    as_given, enlarged = network_bytes(64, 320, 192), network_bytes(160, 1280, 192)
    available = (as_given + enlarged) // 2
    args = (left, right, "--model", constant_model, "--focal-px", 500, "--baseline-mm", 4, "--preset", "full",
            "-o", tmp_path / "out")
    line = refused(command(*args, "--min-network-side", 512, available=available), left,
                   "for a 320x40 pair, the network input 1280x160 needs about")
    assert f"and {available / 2**30:.1f} GiB is available" in line
    done = command(*args, "--min-network-side", 0, available=available)
    assert done.returncode == 0, done.stderr


def test_memory_refusal_in_the_api_names_the_input(tmp_path, constant_model, monkeypatch):
    import rresm_infer.memory as memory

    left, right = _pair(tmp_path, 64, 96)
    est = DepthEstimator(constant_model, focal_px=500.0, baseline_mm=4.0, preset="full", min_network_side=0)
    monkeypatch.setattr(memory, "available_memory", lambda: network_bytes(64, 96, 192) - 1)
    with pytest.raises(InferenceError, match=f"^{left}: for a 96x64 pair, the network input 96x64 needs about"):
        est.predict(left, right)
    monkeypatch.setattr(memory, "available_memory", lambda: network_bytes(64, 96, 192))
    assert est.predict(left, right).disparity.shape == (64, 96)


def test_cpu_sessions_run_without_memory_patterns(constant_model):
    """Per-shape memory patterns kept the arena at 1193 MB after 30 sizes of the shipped graph, against 663 MB
    without, for a time per pair within the noise (docs/robustness.md); the CPU arena itself stays on."""
    from rresm_infer.session import StereoSession

    options = StereoSession(constant_model, "cpu")._session.get_session_options()
    assert options.enable_mem_pattern is False and options.enable_cpu_mem_arena is True
