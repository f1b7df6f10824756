"""Coarse to fine (rresm_infer/cascade.py): the pyramid, the presets, the latency budget, and what the shipped model
gives on the sample pair through each path, against its exact disparity."""
import json
import logging
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from rresm_infer import DepthEstimator, cascade
from rresm_infer.cascade import PRESETS, Preset, budget_size, pyramid

SAMPLE = Path(__file__).parents[1] / "examples" / "sample"


def test_pyramid_climbs_by_at_most_twice_per_level_to_the_input():
    assert pyramid((320, 256), (1280, 1024)) == ((640, 512), (1280, 1024))
    assert pyramid((554, 443), (1280, 1024)) == ((842, 673), (1280, 1024))
    assert pyramid((500, 400), (640, 512)) == ((640, 512),)
    assert pyramid((640, 512), (640, 512)) == () and pyramid((900, 720), (640, 512)) == ()
    for network, target in [((160, 128), (1920, 1080)), ((100, 30), (1242, 375)), ((639, 511), (640, 512))]:
        levels = pyramid(network, target)
        assert levels[-1] == target
        widths = [network[0]] + [w for w, _ in levels]
        assert all(1.0 < b / a <= cascade.MAX_LEVEL_RATIO + 0.01 for a, b in zip(widths, widths[1:]))


def test_pyramid_stops_at_refine_pixels():
    assert pyramid((160, 128), (1280, 1024), 480 * 384) == ((277, 222), (480, 384))
    assert pyramid((160, 128), (400, 320), 480 * 384)[-1] == (400, 320)  # the input is under the cap
    assert pyramid((160, 128), (1280, 1024), 160 * 128) == ()  # nothing to refine above the network


def test_budget_size_keeps_the_aspect_and_the_pixel_count():
    assert budget_size((1280, 1024), 640 * 384) == (554, 443)
    assert budget_size((1280, 1024), None) == (1280, 1024)
    assert budget_size((300, 200), 10**6) == (300, 200)
    w, h = budget_size((1242, 375), 320 * 256)
    assert abs(w * h - 320 * 256) < 600 and abs(w / h - 1242 / 375) < 0.02


def test_speed_arguments_are_one_of_three(constant_model):
    assert DepthEstimator(constant_model).preset == cascade.DEFAULT_PRESET
    assert DepthEstimator(constant_model, scale=0.5).preset is None
    for bad in [dict(preset="fast", scale=0.5), dict(preset="full", latency_ms=100), dict(scale=0.5, latency_ms=9)]:
        with pytest.raises(ValueError, match="give one of"):
            DepthEstimator(constant_model, **bad)
    for bad in [dict(preset="quick"), dict(latency_ms=0), dict(latency_ms=float("nan")), dict(scale=1.5)]:
        with pytest.raises(ValueError):
            DepthEstimator(constant_model, **bad)


def sample_epe(result) -> float:
    gt = cv2.imread(str(SAMPLE / "disparity_gt.png"), cv2.IMREAD_UNCHANGED).astype(np.float64) / 256.0
    known = gt > 0
    return float(np.abs(result.disparity[known] - gt[known]).mean())


@pytest.fixture(scope="module")
def sample_results():
    """The sample pair (640x512, exact disparity) through the shipped model on each preset."""
    calibration = SAMPLE / "endoscope_calibration.yaml"
    out = {}
    for name in PRESETS:
        estimator = DepthEstimator(calibration=calibration, preset=name)
        out[name] = estimator.predict(str(SAMPLE / "left.png"), str(SAMPLE / "right.png"))
    return out


def test_each_preset_says_what_ran_and_times_every_level(sample_results):
    full, balanced, fast = sample_results["full"], sample_results["balanced"], sample_results["fast"]
    assert full.network_size == (640, 512) and full.levels == () and full.preset == "full"
    assert balanced.network_size == (554, 443) and balanced.levels == ((640, 512),)
    assert fast.network_size == (160, 128) and fast.levels == ((277, 222), (480, 384))
    assert {"refine_277x222", "refine_480x384", "upsample"} <= set(fast.timings)
    assert "refine_640x512" in balanced.timings and not any(k.startswith("refine") for k in full.timings)
    assert all(v >= 0 for r in sample_results.values() for v in r.timings.values())
    for r in sample_results.values():
        assert r.disparity.shape == (512, 640) and r.confidence.shape == (512, 640)
        assert 0.0 <= float(r.confidence.min()) and float(r.confidence.max()) <= 1.0
        assert not any("under the 256 px" in w for w in r.warnings)


def test_presets_stay_close_to_the_full_network_on_the_sample(sample_results):
    """EPE against the sample's exact disparity: each faster path within a stated factor of the full one (measured
    0.615 full, 0.697 balanced, 1.29 fast px), and still most pixels valid."""
    epe = {name: sample_epe(r) for name, r in sample_results.items()}
    assert epe["full"] < 0.7, epe
    assert epe["balanced"] < 1.2 * epe["full"], epe
    assert epe["fast"] < 2.5 * epe["full"], epe
    assert sample_results["balanced"].valid.mean() > 0.8 and sample_results["fast"].valid.mean() > 0.6


def test_a_latency_budget_is_measured_once_and_then_kept(constant_model, caplog):
    """320x256 arrays, no enlargement: a generous budget reaches the full network, a tiny one the smallest rung
    with a warning; the choice does not change between pairs."""
    rng = np.random.default_rng(0)
    left = rng.integers(0, 256, (256, 320, 3), dtype=np.uint8)
    generous = DepthEstimator(constant_model, latency_ms=1e6, min_network_side=0, align_rows=False)
    assert generous.network_size(320, 256) == (320, 256)
    tight = DepthEstimator(constant_model, latency_ms=1e-3, min_network_side=0, align_rows=False)
    with caplog.at_level(logging.WARNING, logger="rresm_infer"):
        first = tight.predict(left, left)
    assert first.network_size == budget_size((320, 256), cascade.LATENCY_LADDER[0].network_pixels)
    assert any("even the smallest network" in r.getMessage() for r in caplog.records)
    assert tight.predict(left, left).network_size == first.network_size
    assert len(tight._latency_budgets) == 1
    tight.remeasure_latency((256, 320))  # asked: measured again at the next pair
    assert not tight._latency_budgets
    tight.predict(left, left)
    assert len(tight._latency_budgets) == 1


def run_cli(*args):
    return subprocess.run([sys.executable, "-m", "rresm_infer", *args], capture_output=True, text=True, timeout=300)


def test_the_command_reports_its_preset_and_refuses_two_speed_options(constant_model, tmp_path):
    left = tmp_path / "l.png"
    cv2.imwrite(str(left), np.random.default_rng(1).integers(0, 256, (256, 320, 3), dtype=np.uint8))
    done = run_cli(str(left), str(left), "--model", str(constant_model), "--preset", "fast", "--json",
                   "-o", str(tmp_path / "out"), "--focal-px", "500", "--baseline-mm", "4")
    assert done.returncode == 0, done.stderr
    pair = json.loads(done.stdout)["pairs"][0]
    assert pair["preset"] == "fast" and pair["network_size"] == [160, 128]
    assert pair["refined_levels"] == [[320, 256]]
    both = run_cli(str(left), str(left), "--model", str(constant_model), "--preset", "fast", "--scale", "0.5")
    assert both.returncode == 2
    assert both.stderr.strip().count("\n") == 0 and "--preset and --scale" in both.stderr


def test_the_latency_ladder_climbs():
    """Each rung runs a network at least as large as the one before and refines at least as high, so the first rung
    over the budget ends the search: the rungs after it would be slower still."""
    ladder = cascade.LATENCY_LADDER
    big = 10 ** 12  # None: the input's own size
    for lower, higher in zip(ladder, ladder[1:]):
        assert (lower.network_pixels or big) <= (higher.network_pixels or big)
        assert (lower.refine_pixels or big) <= (higher.refine_pixels or big)
    assert ladder[0] == cascade.PRESETS["fast"] and cascade.PRESETS["balanced"] in ladder
    assert ladder[-1] == cascade.PRESETS["full"]
