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
    assert color.shape[0] > 32 and color.shape[1] > 48  # image + colour bar to the right, legend lines below
    np.testing.assert_array_equal(color[:32, :48][~result.valid], 0)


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


def _ink(label, shape) -> np.ndarray:
    """The pixels cv2.putText draws for one legend text, alone on a blank canvas."""
    mask = np.zeros(shape, np.uint8)
    cv2.putText(mask, label.text, label.org, cv2.FONT_HERSHEY_SIMPLEX, label.scale, 255, 1, cv2.LINE_AA)
    return mask > 0


def _disjoint(a, b) -> bool:
    ax0, ay0, ax1, ay1 = a
    bx0, by0, bx1, by1 = b
    return ax1 <= bx0 or bx1 <= ax0 or ay1 <= by0 or by1 <= ay0


@pytest.mark.parametrize("h, w, lo, hi", [
    (32, 48, 30.0, 80.0),  # smaller than the legend: the picture grows for it
    (60, 100, 30.0, 80.0),
    (497, 741, 2500.0, 12000.0),  # Middlebury depths: five-digit ticks
    (1024, 1280, 50.0, 50.4),  # a flat scene: ticks need decimals to differ
    (8, 8, 0.0, 1.0),
])
def test_legend_texts_do_not_overlap(h, w, lo, hi):
    """Every text of the colour map (unit, ticks, legend lines) in its own getTextSize box and its own ink, no two
    touching, none on the depth image or the bar, all inside the picture; and the picture draws them there."""
    from rresm_infer.writers import LEGEND_LINES, legend_layout

    depth = np.tile(np.linspace(lo, hi, w, dtype=np.float32), (h, 1))
    depth[0, 0] = np.nan
    layout = legend_layout(h, w, *depth_range(depth))
    pic = colorize_depth(depth)
    assert pic.shape[:2] == layout.size and pic.shape[0] >= h and pic.shape[1] > w
    texts = layout.texts()
    assert [t.text for t in layout.labels] == ["mm", *LEGEND_LINES]
    assert any("2-98 %" in t for t in LEGEND_LINES) and "black: no valid depth" in LEGEND_LINES
    tick_texts = [label.text for _, label in layout.ticks]
    assert len(tick_texts) >= 2 and len(set(tick_texts)) == len(tick_texts)  # ticks that read differently
    boxes = [t.box() for t in texts]
    inks = [_ink(t, pic.shape[:2]) for t in texts]
    for i, box in enumerate(boxes):
        x0, y0, x1, y1 = box
        assert 0 <= x0 and 0 <= y0 and x1 <= pic.shape[1] and y1 <= pic.shape[0], (texts[i].text, box)
        assert _disjoint(box, (0, 0, w, h)) and _disjoint(box, layout.bar), texts[i].text
        assert inks[i].any() and (pic[inks[i]].max(axis=1) < 200).mean() > 0.5  # drawn dark where it says
        for j in range(i):
            assert _disjoint(box, boxes[j]), (texts[i].text, texts[j].text)
            grown = cv2.dilate(inks[i].astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
            assert not (grown & inks[j]).any(), (texts[i].text, texts[j].text)
    # The top tick is the near end (2nd percentile) beside the bar's red top, the bottom one the far end.
    lo_p, hi_p = depth_range(depth)
    assert float(tick_texts[0]) == pytest.approx(lo_p, abs=0.5 * 10 ** -len(tick_texts[0].partition(".")[2]))
    assert float(tick_texts[-1]) == pytest.approx(hi_p, abs=0.5 * 10 ** -len(tick_texts[-1].partition(".")[2]))
    x0, y0, x1, y1 = layout.bar
    top, bottom = pic[y0, (x0 + x1) // 2].astype(int), pic[y1 - 1, (x0 + x1) // 2].astype(int)
    assert top[2] > top[0] and bottom[0] > bottom[2]


def _lab(bgr: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(bgr.reshape(-1, 1, 3).astype(np.float32) / 255.0, cv2.COLOR_BGR2Lab).reshape(-1, 3)


def test_invalid_black_is_far_from_every_colour_of_the_map():
    """TURBO's own ends are dark (L* 12 and 24): the map keeps to the part of it that black cannot be mistaken
    for. Every colour the pictures use, the bar included, is far from the invalid black in RGB and in L*."""
    from rresm_infer.writers import colorize_disparity, legend_layout, map_colors

    colours = map_colors(np.linspace(0.0, 1.0, 1001)[:, None]).reshape(-1, 3)
    assert np.linalg.norm(colours.astype(float), axis=1).min() > 150  # RGB distance from (0, 0, 0)
    assert _lab(colours)[:, 0].min() > 40  # L* of black is 0
    turbo = cv2.applyColorMap(np.arange(256, dtype=np.uint8)[:, None], cv2.COLORMAP_TURBO).reshape(-1, 3)
    assert _lab(turbo)[:, 0].min() < 15  # what the whole of TURBO would have given
    depth = np.tile(np.linspace(30, 80, 100, dtype=np.float32), (60, 1))
    depth[:, :10] = np.nan
    for picture, values in ((colorize_depth(depth), depth), (colorize_disparity(2000.0 / depth), depth)):
        image = picture[:60, :100]
        assert (image[:, :10] == 0).all()
        used = image[:, 10:].reshape(-1, 3)
        assert np.linalg.norm(used.astype(float), axis=1).min() > 150 and _lab(used)[:, 0].min() > 40
        x0, y0, x1, y1 = legend_layout(60, 100, 0.0, 1.0).bar
        bar = picture[y0:y1, x0:x1].reshape(-1, 3)
        assert _lab(bar)[:, 0].min() > 40


def test_without_depth_the_disparity_gets_a_colour_picture(red_model, tmp_path):
    """No geometry: the disparity and confidence PNGs and a colour picture of the disparity (near red, in px)."""
    from rresm_infer.writers import colorize_disparity

    rng = np.random.default_rng(0)
    left = rng.integers(0, 256, (32, 48, 3), dtype=np.uint8)
    left[:, :24, 2] = 20  # disparity 7.8 px on the left half (far), 23.5 px on the right (near)
    left[:, 24:, 2] = 60
    right = rng.integers(0, 256, (32, 48, 3), dtype=np.uint8)
    result = DepthEstimator(red_model, preset="full").predict(left, right)
    assert result.depth is None and result.valid[:, 8:].all()
    names = sorted(p.name for p in write_outputs(result, tmp_path, "p"))
    assert names == ["p_disparity.png", "p_disparity_color.png"]
    picture = cv2.imread(str(tmp_path / "p_disparity_color.png"))
    expected = colorize_disparity(np.where(result.valid, result.disparity, np.nan))
    np.testing.assert_array_equal(picture, expected)
    assert picture.shape[0] > 32 and picture.shape[1] > 48
    np.testing.assert_array_equal(picture[:32, :48][~result.valid], 0)
    far, near = picture[:32, 8:24].reshape(-1, 3).astype(int), picture[:32, 24:48].reshape(-1, 3).astype(int)
    assert (near[:, 2] > near[:, 0]).all() and (far[:, 0] > far[:, 2]).all()  # BGR: near red, far blue
