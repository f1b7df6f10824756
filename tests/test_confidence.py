"""The confidence map: its definition in the model, the runtime's handling of it, and how rresm-eval scores it."""
import itertools
import json
import math

import cv2
import numpy as np
import onnx
import pytest
import torch
from click.testing import CliRunner
from onnx import TensorProto, helper

from conftest import make_model
from export.regression import window_mass
from rresm_infer.cli import main
from rresm_infer.estimator import DEFAULT_MIN_CONFIDENCE, DepthEstimator
from rresm_infer.evaluation.baseline import left_right_confidence
from rresm_infer.evaluation.evaluate import confidence_columns, evaluate_pairs, StereoSample
from rresm_infer.evaluation.metrics import SPARSIFICATION_FRACTIONS, remaining_epe, sparsification
from rresm_infer.session import StereoSession
from rresm_infer.writers import encode_outputs


# ---------------------------------------------------------------------------------------------------- the model


def test_window_mass_is_the_best_window_of_a_naive_loop():
    torch.manual_seed(0)
    prob = torch.softmax(3 * torch.randn(2, 12, 3, 4), 1)
    for radius in (1, 2):
        ref = np.zeros((2, 1, 3, 4))
        p = prob.numpy()
        for n, y, x in itertools.product(range(2), range(3), range(4)):
            ref[n, 0, y, x] = max(p[n, max(0, d - radius): d + radius + 1, y, x].sum() for d in range(12))
        np.testing.assert_allclose(window_mass(prob, radius).numpy(), ref, atol=1e-6)


def test_window_mass_tells_one_peak_from_two():
    one = torch.zeros(1, 10, 1, 1)
    one[0, 4:7, 0, 0] = torch.tensor([0.2, 0.6, 0.2])
    two = torch.zeros(1, 10, 1, 1)
    two[0, 1, 0, 0] = two[0, 8, 0, 0] = 0.5
    assert window_mass(one, 1).item() == pytest.approx(1.0)
    assert window_mass(two, 1).item() == pytest.approx(0.5)


# ---------------------------------------------------------------------------------------------------- the metric


def test_remaining_epe_without_ties_is_the_naive_sorted_mean():
    rng = np.random.default_rng(0)
    error, conf = rng.random(997), rng.random(997)
    got = remaining_epe(error, conf, SPARSIFICATION_FRACTIONS)
    order = np.argsort(conf)  # least confident first
    ref = [error[order][int(math.floor(f * 997)):].mean() for f in SPARSIFICATION_FRACTIONS]
    np.testing.assert_allclose(got, ref, rtol=1e-12)


def test_remaining_epe_with_ties_is_the_mean_over_every_tie_order():
    """Nine pixels in three tie groups: the expectation over all 6^3 orders of the ties, enumerated."""
    error = np.array([5.0, 1.0, 3.0, 2.0, 8.0, 0.5, 4.0, 7.0, 6.0])
    conf = np.array([0.1, 0.1, 0.1, 0.5, 0.5, 0.5, 0.9, 0.9, 0.9])
    fractions = (0.0, 0.1, 0.2, 0.4, 0.5, 0.6, 0.8)
    groups = [np.flatnonzero(conf == c) for c in (0.9, 0.5, 0.1)]  # most confident first
    results = []
    for orders in itertools.product(*(itertools.permutations(g) for g in groups)):
        ranked = error[np.concatenate(orders)]
        results.append([ranked[: 9 - int(math.floor(f * 9))].mean() for f in fractions])
    np.testing.assert_allclose(remaining_epe(error, conf, fractions), np.mean(results, 0), rtol=1e-12)


def test_ause_against_a_naive_loop():
    rng = np.random.default_rng(1)
    gt = rng.uniform(20, 50, (40, 50))  # far from 0: every prediction is valid
    pred = gt + rng.normal(0, 1, gt.shape) * rng.uniform(0, 3, gt.shape)
    conf = 1.0 / (1.0 + np.abs(pred - gt) + rng.uniform(0, 2, gt.shape))  # informative but imperfect
    sp = sparsification(pred, gt, conf)
    e, c = np.abs(pred - gt).ravel(), conf.ravel()
    n, area = e.size, 0.0
    curve, oracle = [], []
    for f in SPARSIFICATION_FRACTIONS:
        k = int(math.floor(f * n))
        curve.append(np.sort(e[np.argsort(c)][k:]).mean())
        oracle.append(np.sort(e)[: n - k].mean())
    for i in range(1, len(curve)):
        area += 0.05 * ((curve[i] - oracle[i]) + (curve[i - 1] - oracle[i - 1])) / 2
    assert sp.ause == pytest.approx(area, rel=1e-9)
    np.testing.assert_allclose(sp.curve, curve, rtol=1e-12)
    assert sp.epe_keep50_ratio == pytest.approx(curve[10] / curve[0], rel=1e-12)
    assert 0 < sp.epe_keep50_ratio < 1


def test_perfect_and_useless_confidence():
    rng = np.random.default_rng(2)
    gt = rng.uniform(20, 50, (30, 30))
    pred = gt + rng.normal(0, 2, gt.shape)
    perfect = sparsification(pred, gt, -np.abs(pred - gt))
    assert perfect.ause == pytest.approx(0.0, abs=1e-12)
    flat = sparsification(pred, gt, np.ones_like(gt))  # one tie group: every fraction keeps the mean
    assert flat.epe_keep50_ratio == pytest.approx(1.0) and flat.ause > 0


def test_missing_gt_and_prediction_follow_the_epe_conventions():
    gt = np.array([[10.0, np.nan, 20.0, 0.0]])
    pred = np.array([[11.0, 5.0, np.nan, 3.0]])  # NaN prediction: disparity 0, error 20
    sp = sparsification(pred, gt, np.array([[0.9, 0.1, 0.2, 0.3]]))
    assert sp.curve[0] == pytest.approx(10.5)  # (1 + 20) / 2 over the two GT pixels
    assert sp.curve[10] == pytest.approx(1.0)  # half removed: the NaN prediction, least confident, goes first


def test_sgbm_left_right_confidence_by_hand():
    d = np.array([[np.nan, 2.0, 3.0, 1.0]], dtype=np.float32)
    d_right = np.array([[2.5, 1.0, np.nan, 0.0]], dtype=np.float32)
    # x=1: d 2 -> column -1, outside; x=2: d 3 -> column -1; x=3: d 1 -> column 2, NaN there.
    np.testing.assert_allclose(left_right_confidence(d, d_right), [[0, 0, 0, 0]])
    d = np.array([[np.nan, 1.0, 1.0, 2.0]], dtype=np.float32)
    # x=1 -> column 0 (2.5): 1/(1+1.5); x=2 -> column 1 (1.0): 1; x=3 -> column 1 (1.0): 1/(1+1).
    np.testing.assert_allclose(left_right_confidence(d, d_right), [[0, 1 / 2.5, 1.0, 0.5]], rtol=1e-6)


def test_evaluate_pairs_reports_confidence_columns():
    rng = np.random.default_rng(3)
    gt = rng.uniform(2, 30, (16, 24)).astype(np.float32)
    noise = rng.uniform(0, 4, gt.shape).astype(np.float32)
    sample = StereoSample("p", np.zeros((16, 24, 3), np.uint8), np.zeros((16, 24, 3), np.uint8), gt)
    rows = evaluate_pairs([sample], {"with": lambda l, r: (gt + noise, 1 - noise / 4), "without": lambda l, r: gt + noise})
    ref = sparsification(gt + noise, gt, 1 - noise / 4)
    assert rows[0]["ause"] == pytest.approx(ref.ause, abs=1e-12) and rows[0]["ause"] == pytest.approx(0, abs=1e-9)
    assert math.isnan(rows[1]["ause"]) and math.isnan(rows[1]["epe_keep50_ratio"])
    assert confidence_columns(gt, None, gt, 192.0)["ause"] != confidence_columns(gt, None, gt, 192.0)["ause"]


# ---------------------------------------------------------------------------------------------------- the runtime


def confidence_model(path, green_is_confidence=True, **kwargs):
    """The toy graph of conftest.make_model plus a ``confidence`` output: the left view's green channel."""
    make_model(path, **kwargs)
    model = onnx.load(str(path))
    g = model.graph
    g.initializer.extend([helper.make_tensor("g_start", TensorProto.INT64, [1], [1]),
                          helper.make_tensor("g_end", TensorProto.INT64, [1], [2])])
    g.node.extend([helper.make_node("Slice", ["left", "g_start", "g_end", "axes"], ["green"]),
                   helper.make_node("Identity", ["green"], ["confidence"])])
    g.output.append(helper.make_tensor_value_info("confidence", TensorProto.FLOAT, ["N", 1, "H", "W"]))
    onnx.checker.check_model(model)
    onnx.save(model, str(path))
    return path


def green_ramp_pair(h=64, w=96):
    """BGR pair whose left green channel rises 0..255 along the rows: the toy confidence is row / (h - 1)."""
    left = np.full((h, w, 3), 128, np.uint8)
    left[..., 1] = np.round(np.linspace(0, 255, h))[:, None].astype(np.uint8)
    return left, left.copy()


def test_session_reads_both_outputs_and_old_graphs(tmp_path, constant_model):
    new = StereoSession(confidence_model(tmp_path / "c.onnx", c=10.0), providers="cpu")
    old = StereoSession(constant_model, providers="cpu")
    x = np.random.default_rng(0).random((1, 3, 32, 64), dtype=np.float32)
    out = new.run_outputs(x, x)
    np.testing.assert_array_equal(out.confidence, x[:, 1:2])
    assert new.has_confidence and not old.has_confidence and old.run_outputs(x, x).confidence is None
    np.testing.assert_array_equal(new.run(x, x), out.disparity)
    bound = StereoSession(tmp_path / "c.onnx", providers="cpu", io_binding=True).run_outputs(x, x)  # the GPU path
    np.testing.assert_array_equal(bound.confidence, out.confidence)
    np.testing.assert_array_equal(bound.disparity, out.disparity)


def test_openvino_session_reads_both_outputs_and_old_graphs(tmp_path, constant_model):
    pytest.importorskip("openvino", reason="OpenVINO is not installed (the dev extra installs it)")
    from rresm_infer.openvino_session import OpenVINOSession

    new = OpenVINOSession(confidence_model(tmp_path / "c.onnx", c=10.0))
    x = np.random.default_rng(0).random((1, 3, 32, 64), dtype=np.float32)
    out = new.run_outputs(x, x)
    np.testing.assert_allclose(out.confidence, x[:, 1:2], rtol=1e-6)
    np.testing.assert_allclose(out.disparity, 10.0)
    assert OpenVINOSession(constant_model).run_outputs(x, x).confidence is None


def test_estimator_confidence_and_valid(tmp_path, constant_model):
    left, right = green_ramp_pair()
    path = confidence_model(tmp_path / "c.onnx", c=10.0)
    result = DepthEstimator(path, providers="cpu", alignment_check=False).predict(left, right)
    conf = result.confidence
    assert conf.shape == (64, 96) and conf.dtype == np.float32 and not conf.flags.writeable
    np.testing.assert_allclose(conf[:, 50], left[:, 50, 1] / 255.0, atol=1e-6)
    reference = DepthEstimator(constant_model, providers="cpu", alignment_check=False).predict(left, right)
    assert reference.confidence is None
    np.testing.assert_array_equal(result.valid, reference.valid & (conf >= DEFAULT_MIN_CONFIDENCE))
    assert result.valid.any() and not result.valid.all()
    none_dropped = DepthEstimator(path, providers="cpu", alignment_check=False, min_confidence=0.0)
    np.testing.assert_array_equal(none_dropped.predict(left, right).valid, reference.valid)
    half = DepthEstimator(path, providers="cpu", alignment_check=False, scale=0.5).predict(left, right)
    assert half.confidence.shape == (64, 96)  # back on the input grid, bilinearly
    np.testing.assert_allclose(half.confidence[:, 50], left[:, 50, 1] / 255.0, atol=0.03)
    for bad in (-0.1, 1.5, float("nan")):
        with pytest.raises(ValueError, match="min_confidence"):
            DepthEstimator(path, providers="cpu", min_confidence=bad)


def test_cli_writes_the_confidence_png_and_reports_its_mean(tmp_path):
    left, right = green_ramp_pair()
    folder = tmp_path / "in"
    folder.mkdir()
    cv2.imwrite(str(folder / "a_l.png"), left)
    cv2.imwrite(str(folder / "a_r.png"), right)
    path = confidence_model(tmp_path / "c.onnx", c=10.0)
    out = tmp_path / "out"
    args = [folder / "a_l.png", folder / "a_r.png", "--model", path, "-o", out, "--json", "--focal-px", 500,
            "--baseline-mm", 4, "--min-confidence", 0.25]
    res = CliRunner().invoke(main, [str(a) for a in args])
    assert res.exit_code == 0, res.output
    (pair,) = json.loads(res.stdout)["pairs"]
    png = cv2.imread(str(out / "a_l_confidence.png"), cv2.IMREAD_UNCHANGED)
    assert png.dtype == np.uint8 and png.shape == (64, 96)
    np.testing.assert_array_equal(png[:, 50], left[:, 50, 1])  # round(255 x g / 255) = g
    assert pair["mean_confidence"] == pytest.approx(left[..., 1].mean() / 255.0, abs=1e-4)
    assert str(out / "a_l_confidence.png") in pair["files"]
    depth = cv2.imread(str(out / "a_l_depth.tiff"), cv2.IMREAD_UNCHANGED)
    assert np.isnan(depth[left[:, 0, 1] < 0.25 * 255]).all()  # below --min-confidence: not valid
    assert str(DEFAULT_MIN_CONFIDENCE) in CliRunner().invoke(main, ["--help"]).output


def test_no_confidence_file_from_an_old_graph(tmp_path, constant_model):
    left, right = green_ramp_pair()
    result = DepthEstimator(constant_model, providers="cpu", alignment_check=False).predict(left, right)
    assert not any(name.endswith("_confidence.png") for name in encode_outputs(result, "x"))
