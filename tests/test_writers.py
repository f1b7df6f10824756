import cv2
import numpy as np
import pytest

from rresm_infer import DepthEstimator
from rresm_infer.formats import read_uint16_png
from rresm_infer.writers import colorize_depth, depth_range, encode_ply, write_outputs


@pytest.fixture
def result(red_model):
    rng = np.random.default_rng(0)
    left = rng.integers(0, 256, (32, 48, 3), dtype=np.uint8)
    left[:, :, 2] = np.clip(left[:, :, 2], 60, 255)  # red >= 60 -> disparity 23.5..100 px
    right = rng.integers(0, 256, (32, 48, 3), dtype=np.uint8)
    return DepthEstimator(red_model, focal_px=800.0, baseline_mm=4.0).predict(left, right)


def test_files_and_their_content(result, tmp_path):
    written = write_outputs(result, tmp_path / "out", "pair", save_rectified=True, ply=True)
    names = sorted(p.name for p in written)
    assert names == sorted(["pair_depth.png", "pair_depth.tiff", "pair_disparity.png", "pair_depth_color.png",
                            "pair_rect_left.png", "pair_rect_right.png", "pair.ply"])
    out = tmp_path / "out"
    assert not [p for p in out.iterdir() if p.name.startswith(".")]  # no temp files left

    depth_png = read_uint16_png(out / "pair_depth.png")
    ok = result.valid & (result.depth * 256 <= 65535)
    np.testing.assert_allclose(depth_png[ok], result.depth[ok], atol=0.5 / 256)
    assert np.isnan(depth_png[~result.valid]).all()

    tiff = cv2.imread(str(out / "pair_depth.tiff"), cv2.IMREAD_UNCHANGED)
    assert tiff.dtype == np.float32
    np.testing.assert_array_equal(tiff[result.valid], result.depth[result.valid])
    assert np.isnan(tiff[~result.valid]).all()

    disp = read_uint16_png(out / "pair_disparity.png")
    np.testing.assert_allclose(disp[result.valid], result.disparity[result.valid], atol=0.5 / 256)

    rect = cv2.imread(str(out / "pair_rect_left.png"))
    np.testing.assert_array_equal(rect, result.rectified_left)

    color = cv2.imread(str(out / "pair_depth_color.png"))
    assert color.shape[0] == 32 and color.shape[1] > 48  # image + colour bar
    np.testing.assert_array_equal(color[:, :48][~result.valid], 0)


def parse_ply(data: bytes):
    head, body = data.split(b"end_header\n", 1)
    lines = head.decode().splitlines()
    n = int(next(l for l in lines if l.startswith("element vertex")).split()[-1])
    dtype = [("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("r", "u1"), ("g", "u1"), ("b", "u1")]
    rows = np.frombuffer(body, dtype=dtype)
    assert len(rows) == n and "format binary_little_endian 1.0" in lines
    return rows


def test_ply_holds_the_points(result, tmp_path):
    write_outputs(result, tmp_path, "p", ply=True)
    rows = parse_ply((tmp_path / "p.ply").read_bytes())
    pts = result.points()
    np.testing.assert_array_equal(np.stack([rows["x"], rows["y"], rows["z"]], 1), pts)
    ys, xs = np.nonzero(result.valid)
    np.testing.assert_array_equal(rows["r"], result.rectified_left[ys, xs, 2])  # BGR input -> red is channel 2
    # Z of each point is f*B/d of its pixel, computed in float64.
    np.testing.assert_allclose(rows["z"], 800.0 * 4.0 / result.disparity[ys, xs].astype(np.float64), rtol=1e-5)


def test_encode_ply_header_without_colors():
    data = encode_ply(np.zeros((3, 3), np.float32))
    assert b"element vertex 3" in data and b"red" not in data
    assert len(data.split(b"end_header\n", 1)[1]) == 3 * 12


def test_failed_write_leaves_nothing(result, tmp_path, monkeypatch):
    """The 3rd temporary fails (disk full): no output of the pair appears, no temporary stays."""
    from rresm_infer import formats

    calls = []
    real = formats._write_temp

    def flaky(path, data):
        if len(calls) == 2:
            raise formats.OutputError("cannot write output (No space left on device)", path)
        calls.append(path)
        return real(path, data)

    monkeypatch.setattr(formats, "_write_temp", flaky)
    with pytest.raises(OSError, match="No space left on device"):
        write_outputs(result, tmp_path / "out", "x")
    assert len(calls) == 2 and list((tmp_path / "out").iterdir()) == []


def test_colour_bar_range_and_labels():
    depth = np.tile(np.linspace(30, 80, 100, dtype=np.float32), (60, 1))
    lo, hi = depth_range(depth)
    assert lo == pytest.approx(np.percentile(depth, 2)) and hi == pytest.approx(np.percentile(depth, 98))
    pic = colorize_depth(depth)
    # Near is red (TURBO's top end), far is blue-ish.
    near, far = pic[30, 0].astype(int), pic[30, 99].astype(int)
    assert near[2] > near[0] and far[0] > far[2]
    bar_text = pic[:, 100 + 28 :]
    assert (bar_text < 128).any()  # tick labels were drawn


def test_atomic_write_mode_follows_the_umask(tmp_path):
    """mkstemp makes 0600 files; outputs must get the mode any new file gets (0666 less the umask)."""
    import os
    import stat

    from rresm_infer.formats import atomic_write

    old = os.umask(0o027)
    try:
        atomic_write(tmp_path / "a.bin", b"x")
        assert stat.S_IMODE((tmp_path / "a.bin").stat().st_mode) == 0o640
        os.umask(0o022)
        atomic_write(tmp_path / "b.bin", b"x")
        with open(tmp_path / "ref.bin", "wb"):
            pass
        assert stat.S_IMODE((tmp_path / "b.bin").stat().st_mode) == 0o644
        assert stat.S_IMODE((tmp_path / "b.bin").stat().st_mode) == stat.S_IMODE((tmp_path / "ref.bin").stat().st_mode)
    finally:
        os.umask(old)


def test_atomic_write_failing_midway_leaves_the_old_file_and_no_temp(tmp_path, monkeypatch):
    import os

    from rresm_infer import formats

    target = tmp_path / "depth.png"
    target.write_bytes(b"old complete file")

    def replace_fails(src, dst):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(formats.os, "replace", replace_fails)
    with pytest.raises(OSError):
        formats.atomic_write(target, b"new" * 1000)
    assert target.read_bytes() == b"old complete file"
    assert sorted(os.listdir(tmp_path)) == ["depth.png"]
