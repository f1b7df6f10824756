"""The synthetic generator: exact geometry (checked by warping and by independent re-derivations), determinism,
and the folder layout its command writes."""
from __future__ import annotations

import dataclasses

import cv2
import numpy as np
import pytest

from export import synthetic
from export.synthetic import render_pair
from rresm_infer.formats import list_folder_pairs, read_uint16_png

SIZE = (96, 128)
# Seeds picked to cover the scene kinds: plain tissue, a front flap with a soft border, one and two instruments.
SEEDS = range(8)


def _pairs(clean: bool, focal: float = 517.5, look: synthetic.Look = synthetic.TEXTURED):
    return [render_pair(s, *SIZE, focal_px=focal, clean=clean, look=look) for s in SEEDS]


@pytest.fixture(scope="module", params=sorted(synthetic.LOOKS))
def clean_pairs(request):
    look = synthetic.LOOKS[request.param]
    return _pairs(clean=True, look=look) + [render_pair(s, *SIZE, focal_px=1035.0, clean=True, look=look)
                                            for s in (20, 21)]


def _sample_rows(image: np.ndarray, xs: np.ndarray) -> np.ndarray:
    """image sampled at column xs (HxW floats) of each row, bilinear."""
    h = xs.shape[0]
    ys = np.broadcast_to(np.arange(h, dtype=np.float32)[:, None], xs.shape)
    return cv2.remap(image.astype(np.float32), xs.astype(np.float32), np.ascontiguousarray(ys), cv2.INTER_LINEAR)


def _away_from_edges(disparity: np.ndarray, radius: int = 7) -> np.ndarray:
    """Pixels farther than ``radius`` from any disparity jump or kink (where surfaces meet or the depth clips):
    where bilinear interpolation of a disparity map is accurate."""
    rough = np.zeros(disparity.shape, bool)
    rough[:, 1:] |= np.abs(np.diff(disparity, axis=1)) > 0.5
    rough[1:, :] |= np.abs(np.diff(disparity, axis=0)) > 0.5
    rough[:, 1:-1] |= np.abs(np.diff(disparity, 2, axis=1)) > 0.08  # bilinear error <= 0.01 px elsewhere
    near = cv2.dilate(rough.astype(np.uint8), np.ones((2 * radius + 1, 2 * radius + 1), np.uint8)).astype(bool)
    return ~near


def _clear_in_both_views(p, radius: int = 7) -> np.ndarray:
    """Non-occluded left pixels away from disparity jumps in the left view and, at their match, in the right view:
    a soft flap border blends with whatever is behind it, which differs between the views."""
    w = p.disparity_left.shape[1]
    col = np.clip(np.rint(np.arange(w)[None, :] - p.disparity_left).astype(int), 0, w - 1)
    right_clear = _away_from_edges(p.disparity_right, radius)[np.arange(col.shape[0])[:, None], col]
    return _away_from_edges(p.disparity_left, radius) & right_clear


def test_scene_kinds_are_covered(clean_pairs):
    # Occlusion away from the left border needs a nearer surface in front of a farther one (instrument, flap).
    inner = [bool((p.occlusion_left & (np.arange(SIZE[1]) >= p.disparity_left)).any()) for p in clean_pairs]
    assert any(inner) and not all(inner)


def test_types_and_ranges(clean_pairs):
    for p in clean_pairs:
        h, w = SIZE
        assert p.left.shape == p.right.shape == (h, w, 3) and p.left.dtype == np.uint8
        for m in (p.disparity_left, p.disparity_right, p.depth_left):
            assert m.shape == (h, w) and m.dtype == np.float32 and np.isfinite(m).all()
        assert p.occlusion_left.dtype == bool
        fb = p.focal_px * p.baseline_mm
        np.testing.assert_allclose(p.depth_left * p.disparity_left, fb, rtol=1e-5)
        # Everything lies within the configured depth range: tissue clipped to it, instruments kept beyond it.
        assert p.depth_left.min() >= synthetic.DEPTH_RANGE_MM[0] * (1 - 1e-6)
        assert p.depth_left.max() <= synthetic.DEPTH_RANGE_MM[1] * (1 + 1e-6)


def test_right_view_warped_by_left_disparity_matches_left(clean_pairs):
    pooled = []
    for p in clean_pairs:
        xs = np.arange(SIZE[1])[None, :] - p.disparity_left
        warped = _sample_rows(p.right, xs)
        ok = ~p.occlusion_left & _clear_in_both_views(p)
        err = np.abs(warped - p.left.astype(np.float32)).max(axis=-1)[ok]
        if err.size:
            # Left and right are two samplings of the same texture: only interpolation separates them.
            assert err.mean() < 1.5 and np.percentile(err, 99) < 8.0
        pooled.append(err)
    pooled = np.concatenate(pooled)
    assert pooled.size > 20_000 and pooled.mean() < 0.8


def test_disparities_are_left_right_consistent(clean_pairs):
    checked = 0
    for p in clean_pairs:
        xs = np.arange(SIZE[1])[None, :] - p.disparity_left
        back = _sample_rows(p.disparity_right, xs)
        ok = ~p.occlusion_left & _clear_in_both_views(p, radius=2)
        if ok.any():
            assert np.abs(back - p.disparity_left)[ok].max() < 0.05
        checked += int(ok.sum())
    assert checked > 20_000


def test_occlusion_matches_a_forward_warp_z_buffer(clean_pairs):
    """Reference: splat every left pixel into the right image with a z-buffer, seeded with the right view's own
    disparity (surfaces the left camera does not see at all can hide left pixels too); a left pixel is visible where
    its splat wins the right pixel it lands on. Agreement is required away from the disparity jumps."""
    agree = []
    for p in clean_pairs:
        h, w = SIZE
        d = p.disparity_left.astype(np.float64)
        xr = np.arange(w)[None, :] - d
        col = np.rint(xr).astype(int)
        inside = (col >= 0) & (col < w)
        rows = np.broadcast_to(np.arange(h)[:, None], (h, w))
        best = p.disparity_right.astype(np.float64)
        np.maximum.at(best, (rows[inside], col[inside]), d[inside])  # nearest surface = largest disparity
        visible = np.zeros((h, w), bool)
        # Tolerance: a receding surface packs neighbours with up to MAX_DISPARITY_STEP px apart onto one pixel.
        visible[inside] = d[inside] >= best[rows[inside], col[inside]] - 1.0
        ok = _clear_in_both_views(p, radius=3) & (xr > 1.0) & (xr < w - 2.0)
        agree.append(visible[ok] == ~p.occlusion_left[ok])
        assert p.occlusion_left[xr < 0].all()
    agree = np.concatenate(agree)
    assert agree.size > 10_000 and agree.mean() > 0.995


def test_shaft_hits_lie_on_the_surface_and_rays_before_them_miss():
    shaft = synthetic._Shaft(tip=np.array([1.0, -2.0, 40.0]), axis=np.array([0.6, 0.0, -0.8]), radius=4.0,
                             metal_length=10.0, metal=np.ones(3), plastic=np.ones(3), shininess=10.0,
                             far_depth=50.0)
    u, v = np.meshgrid(np.linspace(-0.3, 0.5, 81), np.linspace(-0.3, 0.2, 51))

    def distance_to_shaft(points: np.ndarray) -> np.ndarray:
        rel = points - shaft.tip
        t = np.maximum(rel @ shaft.axis, 0.0)
        return np.linalg.norm(rel - t[..., None] * shaft.axis, axis=-1)

    for cam_x in (0.0, 4.1):
        s, _, normal = synthetic._shaft_hit(shaft, cam_x, u, v)
        hit = np.isfinite(s)
        assert 0.1 < hit.mean() < 0.9
        rays = np.stack([u, v, np.ones_like(u)], axis=-1)
        origin = np.array([cam_x, 0.0, 0.0])
        points = origin + s[hit][:, None] * rays[hit]
        np.testing.assert_allclose(distance_to_shaft(points), shaft.radius, atol=1e-9)
        before = origin + (s[hit] - 1e-3)[:, None] * rays[hit]
        assert (distance_to_shaft(before) > shaft.radius).all()
        np.testing.assert_allclose(np.linalg.norm(normal[hit], axis=-1), 1.0, atol=1e-9)
        # A miss: every sampled point of the ray stays outside.
        steps = np.linspace(0.1, 120.0, 600)
        miss_points = origin + steps[:, None, None] * rays[~hit][None]
        assert (distance_to_shaft(miss_points) > shaft.radius - 1e-9).all()


def test_sutures_are_thin_threads_in_front_of_the_endoscopic_scene():
    """A sutured scene is the endoscopic scene of the same seed with threads added: nothing recedes, and what came
    nearer is thin. With one thread a scene (several may lie side by side), its half-width is at most its radius
    (0.6 mm) seen at its depth, f r / Z px; the distance transform of the changed pixels measures it."""
    focal, changed_any = 517.5, 0
    one_thread = dataclasses.replace(synthetic.SUTURED, sutures=(1, 1))
    for seed in SEEDS:
        endo = render_pair(seed, *SIZE, focal_px=focal, clean=True, look=synthetic.ENDOSCOPIC)
        sutured = render_pair(seed, *SIZE, focal_px=focal, clean=True, look=one_thread)
        assert (sutured.depth_left <= endo.depth_left * (1 + 1e-9)).all()
        nearer = sutured.depth_left < endo.depth_left * (1 - 1e-6)
        changed_any += bool(nearer.any())
        if nearer.any():
            half_width = cv2.distanceTransform(np.pad(nearer, 1).astype(np.uint8), cv2.DIST_L2, 5)[1:-1, 1:-1]
            assert half_width.max() <= focal * 0.6 / sutured.depth_left[nearer].min() + 1.0
    assert changed_any >= len(SEEDS) // 2


def test_crowded_scenes_draw_two_to_five_instruments_and_up_to_three_threads():
    """Instruments are 2.5-5 mm in radius, threads 0.15-0.6 mm: the radius tells which is which."""
    cam = synthetic._Camera(*SIZE, 517.5, 4.1)
    counts = set()
    for seed in range(40):
        scene = synthetic._make_scene(np.random.default_rng(seed), cam, synthetic.DEPTH_RANGE_MM, 2, synthetic.CROWDED)
        instruments = sum(s.radius >= 2.5 for s in scene.shafts)
        counts.add((instruments, len(scene.shafts) - instruments))
    assert {i for i, _ in counts} == {2, 3, 4, 5} and {t for _, t in counts} == {0, 1, 2, 3}


@pytest.mark.parametrize("look, mean, pixels, colour", [
    ("endoscopic", 90.282532, (86.07465, 94.60234, 62.10842), (106, 105, 109)),
    ("textured", 64.947754, (67.44099, 58.26625, 62.10842), (178, 87, 81)),
])
def test_looks_without_sutures_render_the_scenes_they_did_before_sutures(look, mean, pixels, colour):
    # Read off seed 3 before the field existed: the shipped models' data and eval/synth_val, eval/endo_val. A shift
    # of the random stream would move these by pixels, not by rounding. The colour is that of the lower noise draw.
    p = render_pair(3, *SIZE, focal_px=517.5, look=synthetic.LOOKS[look])
    d = p.disparity_left
    np.testing.assert_allclose(d.mean(), mean, rtol=1e-5)
    np.testing.assert_allclose([d[10, 10], d[50, 64], d[90, 120]], pixels, rtol=1e-5)
    assert np.abs(p.left[50, 64].astype(int) - colour).max() <= 2


def test_row_lookup_matches_per_row_numpy():
    rng = np.random.default_rng(3)
    knots = np.cumsum(rng.uniform(0.1, 2.0, (5, 40)), axis=1)
    values = rng.normal(size=(5, 40))
    queries = rng.uniform(knots[:, :1], knots[:, -1:], (5, 30))
    expected = np.stack([np.interp(q, k, v) for q, k, v in zip(queries, knots, values)])
    np.testing.assert_allclose(synthetic._RowLookup(knots)(values, queries), expected, atol=1e-9)


def test_same_seed_same_arrays_other_seed_other_arrays():
    a, b, c = render_pair(5, 64, 80), render_pair(5, 64, 80), render_pair(6, 64, 80)
    for field in ("left", "right", "disparity_left", "disparity_right", "occlusion_left", "depth_left"):
        np.testing.assert_array_equal(getattr(a, field), getattr(b, field))
    assert not np.array_equal(a.left, c.left)


def test_noisy_render_is_the_clean_scene_plus_photometric_effects():
    noisy, clean = render_pair(2, *SIZE), render_pair(2, *SIZE, clean=True)
    np.testing.assert_array_equal(noisy.disparity_left, clean.disparity_left)
    np.testing.assert_array_equal(noisy.occlusion_left, clean.occlusion_left)
    assert not np.array_equal(noisy.left, clean.left)


def test_command_writes_the_plain_layout(tmp_path):
    out = tmp_path / "set"
    preview = tmp_path / "preview.png"
    synthetic.main(["--out", str(out), "--count", "2", "--seed", "7", "--height", "48", "--width", "64",
                    "--focal", "400", "--preview", str(preview)])
    pairs = list_folder_pairs(out)
    assert [p[0].stem for p in pairs] == ["000007", "000008"]
    ref = render_pair(8, 48, 64, focal_px=400.0)
    left_path, right_path, disp_path = pairs[1]
    np.testing.assert_array_equal(cv2.cvtColor(cv2.imread(str(left_path)), cv2.COLOR_BGR2RGB), ref.left)
    np.testing.assert_array_equal(cv2.cvtColor(cv2.imread(str(right_path)), cv2.COLOR_BGR2RGB), ref.right)
    np.testing.assert_allclose(read_uint16_png(disp_path), ref.disparity_left, atol=0.5 / 256)
    np.testing.assert_allclose(read_uint16_png(out / "disparity_right" / "000008.png"), ref.disparity_right,
                               atol=0.5 / 256)
    occ = cv2.imread(str(out / "occlusion" / "000008.png"), cv2.IMREAD_UNCHANGED)
    np.testing.assert_array_equal(occ == 255, ref.occlusion_left)
    assert set(np.unique(occ)) <= {0, 255}
    strip = cv2.imread(str(preview))
    assert strip.shape == (48, 3 * 64, 3)


# Every optional effect of the endoscopic look switched on.
_ALL_EFFECTS = dataclasses.replace(synthetic.ENDOSCOPIC, rim=1.0, haze=1.0, blood=1.0, interlace=1.0)


def test_line_doubling_copies_even_rows_into_odd_rows_of_views_and_ground_truth():
    for seed in range(3):
        p = render_pair(seed, 97, 128, focal_px=517.5, look=_ALL_EFFECTS)  # odd height: the last row stays
        for field in ("left", "right", "disparity_left", "disparity_right", "occlusion_left", "depth_left"):
            a = getattr(p, field)
            np.testing.assert_array_equal(a[1::2], a[0:96:2])
        # Still the same scene: the ground truth of the even rows is the clean render's.
        clean = render_pair(seed, 97, 128, focal_px=517.5, look=_ALL_EFFECTS, clean=True)
        np.testing.assert_array_equal(p.disparity_left[0::2], clean.disparity_left[0::2])


def test_field_stop_is_one_inside_its_circle_and_zero_outside():
    cam = synthetic._Camera(96, 128, 517.5, 4.1)
    yy, xx = np.ogrid[0:96, 0:128]
    r = np.hypot(xx - cam.cx, yy - cam.cy) / np.hypot(cam.cx, cam.cy)
    for seed in range(5):
        replay = np.random.default_rng(seed)
        radius, edge = replay.uniform(0.75, 1.0), replay.uniform(1.0, 6.0) / np.hypot(cam.cx, cam.cy)
        stop = synthetic._field_stop(np.random.default_rng(seed), cam, (r * r).astype(np.float32))
        assert np.all(stop[r < radius - edge / 2] > 0.999) and np.all(stop[r > radius + edge / 2] < 1e-3)
        assert stop.min() >= 0.0 and stop.max() <= 1.0
