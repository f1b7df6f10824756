"""Warm start for video (rresm_infer/warm_start.py): refinement from the last network pass, K, the trigger, reporting."""
import json
import subprocess
import sys

import cv2
import numpy as np
import pytest

from rresm_infer import DepthEstimator
from rresm_infer.session import default_model_path
from rresm_infer.warm_start import WarmStart
from rresm_infer.writers import summary

W, H = 320, 256
MARGIN = 40  # columns of texture right of the left view's, which the right view sees


def shifted_pair(shift: float, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """A BGR pair of smoothed noise whose exact disparity is ``shift`` px everywhere: right(x - shift) = left(x),
    the sub-pixel part by linear interpolation of a texture smooth enough for it to be exact to ~0.01 px."""
    rng = np.random.default_rng(seed)
    tex = cv2.GaussianBlur(rng.random((H, W + MARGIN)).astype(np.float32), (0, 0), 2.0)
    tex = cv2.normalize(tex, None, 30, 225, cv2.NORM_MINMAX)
    xs = np.arange(W, dtype=np.float32)[None, :].repeat(H, 0)
    ys = np.arange(H, dtype=np.float32)[:, None].repeat(W, 1)
    left = cv2.remap(tex, xs, ys, cv2.INTER_LINEAR)
    right = cv2.remap(tex, xs + shift, ys, cv2.INTER_LINEAR)
    return tuple(np.ascontiguousarray(np.repeat(v.round().astype(np.uint8)[..., None], 3, 2)) for v in (left, right))


def interior(d: np.ndarray) -> np.ndarray:
    """Away from the borders, where windows and the x < d strip reach past the image."""
    return d[20:-20, MARGIN + 20:-20]


@pytest.fixture
def toy(constant_model):
    """The toy network says 10 px everywhere: only a refinement can find anything else."""
    return DepthEstimator(constant_model, min_network_side=0, align_rows=False, alignment_check=False)


def test_warm_frames_start_from_the_network_pass(toy, monkeypatch):
    # The toy network gives 10 px wherever the truth is. A frame at 13 px is within the refinement's +-4 px of it
    # and comes out warm at 13, and so does the next: each warm frame moves and refines the network pass's own
    # disparity, not the warm frame's before it (refined again and again, that one's sub-pixel noise wanders). A
    # frame 9 px away from the pass is beyond its reach: it stays near the pass (+4 px at most).
    from rresm_infer import warm_start

    starts = []
    follow = warm_start.follow_motion
    monkeypatch.setattr(warm_start, "follow_motion", lambda p, n, d: starts.append((p, d)) or follow(p, n, d))
    warm = WarmStart(toy, every=100, trigger=0.0)
    first = warm.predict(*shifted_pair(10.0))
    warm_frames = [warm.predict(*shifted_pair(13.0)) for _ in range(2)]
    assert [r.source for r in [first, *warm_frames]] == ["network", "warm", "warm"]
    for result in warm_frames:
        assert abs(float(np.median(interior(result.disparity))) - 13.0) < 0.05
        assert float(np.mean(np.abs(interior(result.disparity) - 13.0))) < 0.15
    assert len(starts) == 2 and all(p is first.rectified_left and d is first.disparity for p, d in starts)
    far = warm.predict(*shifted_pair(19.0))
    assert far.source == "warm" and float(np.median(interior(far.disparity))) < 14.5


def test_every_k_frames_runs_the_network(toy):
    warm = WarmStart(toy, every=3, trigger=0.0)
    pair = shifted_pair(11.0)
    sources = [warm.predict(*pair).source for _ in range(7)]
    assert sources == ["network", "warm", "warm", "network", "warm", "warm", "network"]
    assert (warm.network_passes, warm.warm_frames) == (3, 4)
    one = WarmStart(toy, every=1)
    assert {one.predict(*pair).source for _ in range(3)} == {"network"}


def test_a_new_size_or_reset_starts_with_the_network(toy):
    warm = WarmStart(toy, every=10, trigger=0.0)
    pair = shifted_pair(11.0)
    assert [warm.predict(*pair).source for _ in range(2)] == ["network", "warm"]
    small = tuple(np.ascontiguousarray(v[:128, :160]) for v in pair)
    assert warm.predict(*small).source == "network"
    assert warm.predict(*small).source == "warm"
    warm.reset()
    assert warm.predict(*small).source == "network"


def test_the_result_and_its_summary_say_which_ran(toy):
    warm = WarmStart(toy, every=2, trigger=0.0, start_scale=0.5)
    pair = shifted_pair(11.0)
    first, second = warm.predict(*pair), warm.predict(*pair)
    assert (summary(first)["source"], summary(second)["source"]) == ("network", "warm")
    assert second.levels == warm.levels(W, H) == ((W // 2, H // 2), (W, H))
    assert WarmStart(toy, every=2, start_scale=1.0).levels(W, H) == ((W, H),)
    assert "inference" in first.timings and "inference" not in second.timings


def test_bad_arguments_name_themselves(toy):
    for kwargs, name in (({"every": 0}, "every"), ({"every": 2.5}, "every"), ({"every": 2, "trigger": 1.5},
                                                                               "trigger"),
                         ({"every": 2, "start_scale": 0.0}, "start_scale")):
        with pytest.raises(ValueError, match=name):
            WarmStart(toy, **kwargs)
    with pytest.raises(ValueError, match="initial"):
        toy.predict(*shifted_pair(11.0), initial=(np.zeros((10, 10), np.float32), None, ((W, H),)))


@pytest.mark.skipif(not default_model_path().is_file(), reason="the shipped model is not installed")
def test_a_cut_to_another_scene_triggers_the_network():
    render_sequence = pytest.importorskip("export.synthetic_sequence").render_sequence
    before = list(render_sequence(3, 3, H, W, focal_px=W / 1280 * 1035.0))
    after = list(render_sequence(11, 2, H, W, focal_px=W / 1280 * 1035.0))
    estimator = DepthEstimator(preset="balanced", color_order="RGB", min_network_side=0, align_rows=False,
                               alignment_check=False)
    warm = WarmStart(estimator, every=100)
    sources = [warm.predict(p.left, p.right).source for p in before + after]
    # The frames of one scene stay warm; the first of the other scene runs the network, its next is warm again.
    assert sources == ["network", "warm", "warm", "network", "warm"]
    assert warm.triggered == 1


def test_the_command_reports_each_frame_and_refuses_warm_start_off_video(tmp_path, constant_model):
    video = tmp_path / "pair.avi"
    left, right = shifted_pair(11.0)
    vw = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 10, (W, 2 * H))
    for _ in range(5):
        vw.write(np.concatenate([left, right]))
    vw.release()
    base = [sys.executable, "-m", "rresm_infer", "--model", str(constant_model), "--min-network-side", "0",
            "-o", str(tmp_path / "out")]
    done = subprocess.run(base + [str(video), "--stacked", "vertical", "--warm-start", "2", "--json",
                                  "--focal-px", "500", "--baseline-mm", "4"], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    assert [p["source"] for p in json.loads(done.stdout)["pairs"]] == ["network", "warm"] * 2 + ["network"]
    png = tmp_path / "l.png"
    cv2.imwrite(str(png), left)
    done = subprocess.run(base + [str(png), str(png), "--warm-start", "2"], capture_output=True, text=True)
    assert done.returncode == 2
    assert len(done.stderr.strip().splitlines()) == 1 and "--warm-start" in done.stderr


def test_live_depth_takes_a_warm_start(toy):
    from rresm_infer.live import LiveDepth

    pair = shifted_pair(11.0)
    frames = ((i, *pair) for i in range(4))
    live = LiveDepth(toy, frames, warm_start=2)
    got = [r.result.source for r in live]
    assert len(got) >= 1 and got[0] == "network"
    assert all(a != b for a, b in zip(got, got[1:]))  # K = 2: network and warm alternate, however many are dropped


def test_follow_motion_moves_the_disparity_with_the_image():
    from rresm_infer.warm_start import follow_motion

    rng = np.random.default_rng(1)
    tex = cv2.GaussianBlur(rng.random((H, W + 8)).astype(np.float32), (0, 0), 2.0)
    tex = cv2.normalize(tex, None, 30, 225, cv2.NORM_MINMAX).astype(np.uint8)
    previous, now = np.ascontiguousarray(tex[:, 5:W + 5]), np.ascontiguousarray(tex[:, 0:W])  # 5 px to the right
    disparity = np.where(np.arange(W)[None, :] < 150, 20.0, 30.0).astype(np.float32).repeat(H, 0)
    moved = follow_motion(previous, now, disparity)
    # The step at previous column 150 is at 155 now (a naive shift of the map, away from the borders).
    expected = np.where(np.arange(W)[None, :] < 155, 20.0, 30.0).repeat(H, 0)
    inner = np.s_[20:-20, 20:-20]
    assert np.mean(np.abs(moved - expected)[inner] > 0.5) < 0.01


def test_with_a_calibration_the_flow_is_taken_between_rectified_views(constant_model, toy_calibration):
    estimator = DepthEstimator(constant_model, calibration=toy_calibration, min_network_side=0, align_rows=False,
                               alignment_check=False)
    left, right = (np.ascontiguousarray(v[:48, :64]) for v in shifted_pair(11.0))
    warm = WarmStart(estimator, every=3)
    first, second = warm.predict(left, right), warm.predict(left, right)
    assert (first.source, second.source) == ("network", "warm")
    # The same pair twice: no motion, so the warm frame is the network's disparity refined once more, on the
    # rectified grid both results share.
    assert second.disparity.shape == first.rectified_left.shape[:2]
    np.testing.assert_array_equal(second.rectified_left, first.rectified_left)


def test_a_warm_frame_rectifies_its_pair_once_and_flows_on_that_view(constant_model, toy_calibration, monkeypatch):
    from rresm_infer import warm_start
    from rresm_infer.rectification import StereoRectifier

    estimator = DepthEstimator(constant_model, calibration=toy_calibration, min_network_side=0, align_rows=False,
                               alignment_check=False)
    left, right = (np.ascontiguousarray(v[:48, :64]) for v in shifted_pair(11.0))
    warm = WarmStart(estimator, every=3)
    first = warm.predict(left, right)
    calls, flows = [], []
    rectify, follow = StereoRectifier.rectify, warm_start.follow_motion
    monkeypatch.setattr(StereoRectifier, "rectify", lambda self, a, b: calls.append(1) or rectify(self, a, b))
    monkeypatch.setattr(warm_start, "follow_motion", lambda p, n, d: flows.append(n) or follow(p, n, d))
    second = warm.predict(left, right)
    assert second.source == "warm" and len(calls) == 1 and "motion" in second.timings
    np.testing.assert_array_equal(flows[0], second.rectified_left)
