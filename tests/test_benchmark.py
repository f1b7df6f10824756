"""rresm-bench end to end at toy sizes: JSON structure, stage times adding up, FLOP counting on a known graph."""
import json
from pathlib import Path

import numpy as np
import onnx
import pytest
from click.testing import CliRunner
from onnx import TensorProto, helper, numpy_helper

from rresm_infer.tools.benchmark import STAGES, main
from rresm_infer.tools.flops import count_flops


@pytest.fixture(scope="module")
def report(tmp_path_factory):
    pytest.importorskip("torch")  # the torch-fp32 row runs the shipped checkpoint in PyTorch
    out = tmp_path_factory.mktemp("bench") / "bench.json"
    models = Path(__file__).resolve().parents[1] / "models"
    # --previous names the same graph: its row must then time and count like ort-fp32's.
    result = CliRunner().invoke(main, ["--model", str(models / "rresm_default.onnx"), "--previous",
                                       str(models / "rresm_default.onnx"), "--checkpoint",
                                       str(models / "rresm_default.pt"), "--sizes", "64x96,96x128", "--repeats", "3",
                                       "--json", str(out), "--no-accuracy"])
    assert result.exit_code == 0, result.output
    return json.loads(out.read_text()), result.output


def test_json_structure(report):
    data, _ = report
    assert {"machine", "settings", "matmul_gflops", "results"} <= data.keys()
    assert data["matmul_gflops"]["median"] > 0 and data["machine"]["physical_cores"] >= 1
    paths = {r["path"] for r in data["results"]}
    # The shipped graph carries the optimize rewrites already (the export applies them): no ort-fp32-opt row.
    from rresm_infer.tools.benchmark import openvino_preset_rows, openvino_rows

    assert paths == {"ort-fp32", "ort-fp32:previous", "balanced", "fast", "torch-fp32", "sgbm",
                     *(name for _, name in openvino_rows()), *(name for _, name, _ in openvino_preset_rows())}
    assert {tuple(r["size"]) for r in data["results"]} == {(64, 96), (96, 128)}
    for r in data["results"]:
        assert set(r["stages_ms"]) == set(STAGES)
        assert r["total_ms"]["n"] == 3 and r["total_ms"]["min"] <= r["total_ms"]["median"] <= r["total_ms"]["max"]
        assert r["peak_rss_mb"] is not None and r["peak_rss_mb"] > 10
        if r["path"] == "sgbm":
            assert r["flops"] is None
        else:
            assert r["flops"] > 1e8 and r["gflops_per_s"] > 0 and 0 < r["fraction_of_matmul"]
    # Same weights, same graph arithmetic: every network row of a size counts the same FLOPs (at these sizes the
    # presets' networks run at the input's own size too).
    for size in ((64, 96), (96, 128)):
        assert len({r["flops"] for r in data["results"] if tuple(r["size"]) == size and r["flops"]}) == 1


def test_every_stage_is_reported_and_none_is_negative(report):
    """What is deterministic about the timings: each row reports every stage, each stage's statistics are ordered
    and non-negative, and a network row's inference is timed. How the stages add up against the total is a
    measurement that load reorders: it lives in the benchmark's output, not in a test."""
    data, _ = report
    for r in data["results"]:
        assert set(r["stages_ms"]) == set(STAGES)
        for s in STAGES:
            stat = r["stages_ms"][s]
            assert 0.0 <= stat["min"] <= stat["median"] <= stat["max"]
        assert r["stages_ms"]["inference"]["median"] > 0
        assert r["total_ms"]["median"] < 60_000  # only a hang is this slow at these sizes


def test_table_printed(report):
    data, output = report
    assert "ort-fp32" in output and "GFLOP/s" in output and "sgemm" in output
    for r in data["results"]:
        if r["path"] == "ort-fp32:previous":
            ratio = r["speedup_vs_ort-fp32"]  # the model's time over the previous one's
            assert f"{r['size'][0]}x{r['size'][1]}: the model takes {ratio:.3f}x the previous model's time" in output


def test_previous_model_counts_its_own_graph(tmp_path):
    """The --previous row is another network: its FLOPs come from its own graph, padded to its own pad_multiple."""
    from rresm_infer.tools.benchmark import available_rows, graph_flops

    w = helper.make_tensor("w", TensorProto.FLOAT, [8, 3, 3, 3], np.ones(8 * 27, np.float32))
    graph = helper.make_graph([helper.make_node("Conv", ["x", "w"], ["y"], pads=[1, 1, 1, 1])], "g",
                              [helper.make_tensor_value_info("x", TensorProto.FLOAT, ["N", 3, "H", "W"])],
                              [helper.make_tensor_value_info("y", TensorProto.FLOAT, None)], [w])
    toy = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    helper.set_model_props(toy, {"pad_multiple": "8"})
    path = tmp_path / "previous.onnx"
    onnx.save(toy, str(path))
    assert graph_flops(str(path), 10, 13) == 2 * 8 * 16 * 16 * 27  # 10x13 padded to 16x16
    model = Path(__file__).resolve().parents[1] / "models" / "rresm_default.onnx"
    rows = available_rows(model, None, (), tmp_path, 1, previous=path)
    assert [(r.name, r.model, r.own_flops) for r in rows[:2]] == [("ort-fp32", str(model), False),
                                                                   ("ort-fp32:previous", str(path), True)]


def test_flops_of_a_known_graph(tmp_path):
    # Conv 3 -> 8, k3, on 1x3xHxW "same" padding: 2 * 8 * H * W * 3 * 9; then MatMul [H*W... ] kept simple.
    w = helper.make_tensor("w", TensorProto.FLOAT, [8, 3, 3, 3], np.ones(8 * 27, np.float32))
    m = helper.make_tensor("m", TensorProto.FLOAT, [16, 4], np.zeros(64, np.float32))
    nodes = [helper.make_node("Conv", ["x", "w"], ["y"], pads=[1, 1, 1, 1]), helper.make_node("MatMul", ["y", "m"], ["z"])]
    graph = helper.make_graph(nodes, "g", [helper.make_tensor_value_info("x", TensorProto.FLOAT, ["N", 3, "H", "W"])],
                              [helper.make_tensor_value_info("z", TensorProto.FLOAT, None)], [w, m])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    result = count_flops(model, 10, 16)
    assert result["by_op"]["Conv"] == 2 * 8 * 10 * 16 * 27
    assert result["by_op"]["MatMul"] == 2 * 8 * 10 * 4 * 16
    assert result["unresolved"] == []


def _conv_transpose_model():
    rng = np.random.default_rng(0)
    w = numpy_helper.from_array(rng.standard_normal((6, 4, 3, 3, 3)).astype(np.float32), "w")
    node = helper.make_node("ConvTranspose", ["x", "w"], ["y"], strides=[2, 2, 2], pads=[1] * 6,
                            output_padding=[1, 1, 1], kernel_shape=[3, 3, 3])
    graph = helper.make_graph([node], "g", [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, 6, 3, "H", "W"])],
                              [helper.make_tensor_value_info("y", TensorProto.FLOAT, [1, 4, 6, "H2", "W2"])], [w])
    return helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])


def test_opt_row_only_for_a_graph_with_something_to_rewrite(tmp_path):
    from rresm_infer.tools.benchmark import available_rows, openvino_preset_rows, openvino_rows

    plain = tmp_path / "plain.onnx"
    onnx.save(_conv_transpose_model(), str(plain))
    ov = [name for _, name in openvino_rows()] + [name for _, name, _ in openvino_preset_rows()]
    assert [r.name for r in available_rows(plain, None, (), tmp_path, 1)] == ["ort-fp32", "balanced", "fast",
                                                                            "ort-fp32-opt", *ov, "sgbm"]


def test_flops_count_a_subpixel_rewrite_as_its_conv_transpose():
    """The export's sub-pixel Conv zero-pads each parity's sub-kernel to a common window (2.4x the multiply-adds
    in 3-D); counted by nonzero weights it does the transposed convolution's work: 2 x input voxels x Cin x Cout x 27."""
    from rresm_infer.tools.optimize import rewrite_conv_transpose

    model = _conv_transpose_model()
    expected = 2 * (3 * 5 * 7) * 6 * 4 * 27
    assert count_flops(model, 5, 7)["total"] == expected
    rewritten, count = rewrite_conv_transpose(model)
    assert count == 1 and "ConvTranspose" not in {n.op_type for n in rewritten.graph.node}
    assert count_flops(rewritten, 5, 7)["total"] == expected


def test_each_int8_file_gets_its_own_row(tmp_path):
    from rresm_infer.tools.benchmark import available_rows, openvino_preset_rows, openvino_rows

    model = Path(__file__).resolve().parents[1] / "models" / "rresm_default.onnx"
    a, b = tmp_path / "int8.onnx", tmp_path / "int8-ff.onnx"
    one = [r.name for r in available_rows(model, None, (a,), tmp_path, 1)]
    two = {r.name: r for r in available_rows(model, None, (a, b), tmp_path, 1)}
    ov = [name for _, name in openvino_rows()]
    ov_int8 = ["ov-int8"] if ov else []  # OpenVINO runs the int8 file too, right after its fp32 row
    presets = [name for _, name, _ in openvino_preset_rows()]  # nothing to optimise: no ort-fp32-opt row
    assert one == ["ort-fp32", "balanced", "fast", "ort-int8", "balanced-int8", "fast-int8", *ov[:1], *ov_int8,
                   *ov[1:], *presets, "sgbm"]
    assert [n for n in two if n.startswith("ort-int8")] == ["ort-int8:int8", "ort-int8:int8-ff"]
    assert two["ort-int8:int8-ff"].model == str(b)
    assert (two["fast-int8:int8-ff"].model, two["fast-int8:int8-ff"].preset) == (str(b), "fast")
    if ov:
        assert two["ov-int8:int8-ff"].model == str(b) and two["ov-int8:int8-ff"].kind == "openvino"


def test_openvino_rows_follow_what_is_installed(monkeypatch):
    import sys

    from rresm_infer.tools.benchmark import openvino_preset_rows, openvino_rows

    monkeypatch.setitem(sys.modules, "openvino", None)  # import openvino now raises ImportError
    assert openvino_rows() == [] and openvino_preset_rows() == []
    monkeypatch.undo()
    pytest.importorskip("openvino")
    assert openvino_rows()[0] == ("openvino", "ov-fp32")


def test_bench_pair_is_one_its_calibration_rectifies(shared_data):
    """The SCARED frames go with their own calibration, scaled: rectified, the rows agree and the views are in order
    (with a made-up calibration they came out 'swapped' and 12 % valid)."""
    from rresm_infer.alignment import check_alignment
    from rresm_infer.calibration import read_calibration
    from rresm_infer.rectification import StereoRectifier
    from rresm_infer.tools.benchmark import bench_calibration, bench_pair

    full = read_calibration(shared_data / "scared_d1k1_raw_rectified" / "endoscope_calibration_RECONSTRUCTED.yaml")
    for w, h in ((640, 512), (320, 256)):
        calibration = bench_calibration(w, h)
        s = w / 1280
        # A pixel centre at x in the full frame is at (x + 0.5) s - 0.5 in the resized one.
        assert calibration.K1[0, 0] == pytest.approx(full.K1[0, 0] * s)
        assert calibration.K2[0, 2] == pytest.approx((full.K2[0, 2] + 0.5) * s - 0.5)
        np.testing.assert_array_equal(calibration.T, full.T)
        left, right = bench_pair(w, h)
        rect = StereoRectifier(calibration, (w, h))
        left_r, right_r = rect.rectify(left, right)
        check = check_alignment(left_r, right_r, rect.valid_left(), rectifier=rect)
        assert check.warnings() == () and check.median_dx_px > 5 and check.median_abs_dy_px < 1.0


def test_preset_rows_time_their_refinement_and_count_their_own_network():
    """At 256x320 the fast preset runs the network at 160x128 and refines up: its refine stage is timed, its FLOPs
    are the smaller network's, and it is faster than the full network in the same rounds (a 4x FLOP gap)."""
    from rresm_infer.tools.benchmark import RowSpec, run_benchmark

    model = str(Path(__file__).resolve().parents[1] / "models" / "rresm_default.onnx")
    rows = [RowSpec("ort-fp32", "onnx", model, threads=2), RowSpec("fast", "onnx", model, threads=2, preset="fast")]
    by_path = {r["path"]: r for r in run_benchmark(rows, ((256, 320),), repeats=1, warmup=0, memory=False)["results"]}
    full, fast = by_path["ort-fp32"], by_path["fast"]
    assert full["stages_ms"]["refine"]["median"] == 0.0 < fast["stages_ms"]["refine"]["median"]
    assert fast["flops"] < 0.4 * full["flops"]


def test_accuracy_scores_each_speed_and_sgbm_against_the_gt(tmp_path):
    """The sample pair as a one-pair disparity set: each row's EPE is its own mean error against disparity_gt."""
    import shutil

    from rresm_infer.tools.benchmark import RowSpec, accuracy

    sample = Path(__file__).resolve().parents[1] / "examples" / "sample"
    for sub, name in (("left", "left.png"), ("right", "right.png"), ("disparity", "disparity_gt.png")):
        (tmp_path / "set" / sub).mkdir(parents=True)
        shutil.copy(sample / name, tmp_path / "set" / sub / "p.png")
    model = str(Path(__file__).resolve().parents[1] / "models" / "rresm_default.onnx")
    rows = [RowSpec("ort-fp32", "onnx", model), RowSpec("fast", "onnx", model, preset="fast"), RowSpec("sgbm", "sgbm")]
    table = accuracy(rows, (tmp_path / "set",))
    assert set(table) == {"ort-fp32", "fast", "sgbm"}
    epe = {name: table[name]["p"] for name in table}
    assert 0.3 < epe["ort-fp32"] < 0.7 and epe["ort-fp32"] < epe["fast"] < 2.0 and epe["sgbm"] > 0.5, epe
