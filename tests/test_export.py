"""The exported graph: contract, operators, metadata, size, and parity with PyTorch."""
import json

import numpy as np
import onnx
import pytest
import torch

from export.average_checkpoints import half_precision
from export.config import get_config
from export.export_onnx import (PARITY_CONFIDENCE_MAX, check_graph, checkpoint_metadata, deployed_parameter_count,
                                export_model, parity, real_pair)
from export.rresm import RRESM, confidence_definition
from export.train import file_sha256, load_checkpoint
from rresm_infer.tools.half_storage import CAST_PREFIX


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    """A random model shipped as the default is: a float16 checkpoint, exported with float16 storage; the PyTorch
    model holds that checkpoint's weights, so parity measures the graph, not the rounding of the checkpoint."""
    torch.manual_seed(0)
    model = RRESM(get_config("rresm_small")).eval()
    folder = tmp_path_factory.mktemp("export")
    ckpt_path = folder / "model.pt"
    ckpt = half_precision({"config": model.config.to_dict(), "state_dict": model.state_dict(), "step": 0,
                           "training_data": "none"})
    model.load_state_dict(ckpt["state_dict"])
    torch.save(ckpt, ckpt_path)
    onnx_path = folder / "model.onnx"
    graph = export_model(model, onnx_path, checkpoint_metadata(ckpt_path, ckpt, "0.0.test"))
    return model, onnx_path, graph, ckpt_path


def test_parity_at_two_sizes(exported):
    model, path, _, _ = exported
    rng = np.random.default_rng(0)
    pairs = [tuple(rng.random((1, 3, h, w), dtype=np.float32) for _ in range(2)) for h, w in ((96, 160), (128, 224))]
    assert all(d.ok() for d in parity(model, path, pairs))


def test_parity_on_a_real_pair(exported, shared_data):
    """Middlebury Motorcycle (741 x 497, padded to 768 x 512): real textures, not just noise."""
    model, path, _, _ = exported
    left, right = real_pair(shared_data / "middlebury2014_motorcycle_Q", model.config.pad_multiple)
    assert left.shape == (1, 3, 512, 768) and 0.0 <= left.min() and left.max() <= 1.0
    assert all(d.ok() for d in parity(model, path, [(left, right)]))


def test_batch_dimension_is_dynamic(exported):
    model, path, _, _ = exported
    rng = np.random.default_rng(1)
    assert parity(model, path, [tuple(rng.random((2, 3, 64, 192), dtype=np.float32) for _ in range(2))])[0].ok()


def test_operators_and_contract(exported):
    _, path, _, _ = exported
    graph = onnx.load(str(path))
    check_graph(graph)
    assert graph.opset_import[0].version == 17
    assert {n.op_type for n in graph.graph.node}.isdisjoint({"Loop", "Scan", "If"})
    # Softmax over a non-last axis is a transpose on onnxruntime's CPU provider (10x slower): written out instead.
    assert not [n.name for n in graph.graph.node if n.op_type == "Softmax"]
    inputs = {i.name: i.type.tensor_type for i in graph.graph.input}
    for name in ("left", "right"):
        dims = inputs[name].shape.dim
        assert inputs[name].elem_type == onnx.TensorProto.FLOAT
        assert dims[1].dim_value == 3 and all(dims[i].dim_param for i in (0, 2, 3))
    outputs = {o.name: o.type.tensor_type for o in graph.graph.output}
    assert list(outputs) == ["disparity", "confidence"]
    for name, tensor in outputs.items():
        dims = tensor.shape.dim
        assert tensor.elem_type == onnx.TensorProto.FLOAT
        assert len(dims) == 4 and dims[1].dim_value in (0, 1) and all(dims[i].dim_param for i in (0, 2, 3))


def test_checker_rejects_a_graph_without_the_confidence(exported):
    _, path, _, _ = exported
    graph = onnx.load(str(path))
    del graph.graph.output[1]
    with pytest.raises(ValueError, match="contract"):
        check_graph(graph)


def test_confidence_output_is_the_models(exported):
    """The graph's confidence equals PyTorch's (parity's bound) and lies in [0, 1]."""
    model, path, _, _ = exported
    import onnxruntime as ort

    rng = np.random.default_rng(2)
    left, right = (rng.random((1, 3, 96, 160), dtype=np.float32) for _ in range(2))
    _, confidence = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"]).run(
        None, {"left": left, "right": right})
    with torch.no_grad():
        ref = model.forward_with_confidence(torch.from_numpy(left), torch.from_numpy(right))[1].numpy()
    assert np.abs(confidence - ref).max() <= PARITY_CONFIDENCE_MAX
    assert confidence.min() >= 0 and confidence.max() <= 1


def test_metadata(exported):
    _, path, graph, ckpt_path = exported
    meta = {p.key: p.value for p in onnx.load(str(path)).metadata_props}
    assert meta["config"] == "rresm_small" and meta["max_disparity"] == "192" and meta["pad_multiple"] == "32"
    assert meta["input_color_order"] == "RGB" and meta["input_range"] == "0..1"
    assert meta["source_checkpoint_sha256"] == file_sha256(ckpt_path)
    assert meta["training_data"] == "none" and meta["model_version"] == "0.0.test"
    assert json.loads(meta["config_json"])["groups"] == 8
    assert meta["confidence_definition"] == confidence_definition(get_config("rresm_small"))
    assert "softmax-weighted 15x15 zero-mean grey SAD" in meta["confidence_definition"]


def test_confidence_definition_follows_the_refinement():
    from export.regression import HEAD_CONFIDENCE_DEFINITION

    config = get_config("rresm_small")
    assert "softmax-weighted 11x11" in confidence_definition(config.with_(refine_window=11))
    assert confidence_definition(config.with_(refine_radius=0)) == HEAD_CONFIDENCE_DEFINITION  # no agreement then


def test_no_dead_weights(exported):
    model, path, _, _ = exported
    graph = onnx.load(str(path)).graph
    weights = deployed_parameter_count(model)
    # The initializers are the deployed parameters and a few fixed buffers (Haar filters, rows of ones); the rest of
    # the file is the graph itself, whose thousands of nodes (slice bounds, shapes) take about 2 %. The large
    # initializers are stored as float16: 2 bytes a weight.
    stored = sum(onnx.numpy_helper.to_array(t).size for t in graph.initializer)
    assert abs(stored / weights - 1) < 0.015
    assert path.stat().st_size / (2 * weights) - 1 < 0.06
    assert not any("head0" in i.name for i in graph.initializer)


def test_checker_rejects_control_flow():
    node = onnx.helper.make_node("If", ["c"], ["y"], then_branch=onnx.helper.make_graph([], "t", [], []),
                                 else_branch=onnx.helper.make_graph([], "e", [], []))
    graph = onnx.helper.make_graph([node], "g", [onnx.helper.make_tensor_value_info("c", onnx.TensorProto.BOOL, [])],
                                   [onnx.helper.make_tensor_value_info("y", onnx.TensorProto.FLOAT, None)])
    with pytest.raises((ValueError, onnx.checker.ValidationError)):
        check_graph(onnx.helper.make_model(graph, opset_imports=[onnx.helper.make_opsetid("", 17)]))


def test_plain_export_keeps_the_traced_graph(exported, tmp_path):
    """--plain (the OpenVINO graph): the ConvTranspose3d as traced, no rewrites recorded, the same disparities."""
    model, rewritten_path, rewritten, ckpt_path = exported
    ckpt = load_checkpoint(ckpt_path)
    plain = export_model(model, tmp_path / "plain.onnx", checkpoint_metadata(ckpt_path, ckpt, "0.0.test"), rewrites=False)
    def transposed(graph):  # the hourglass's two ConvTranspose3d, besides the 2-D ones that stay in both
        return sum(n.op_type == "ConvTranspose" for n in graph.graph.node)

    assert transposed(plain) == transposed(rewritten) + 2
    assert "graph_rewrites" not in {e.key for e in plain.metadata_props}
    rng = np.random.default_rng(1)
    pair = tuple(rng.random((1, 3, 96, 160), dtype=np.float32) for _ in range(2))
    assert parity(model, tmp_path / "plain.onnx", [pair])[0].ok()


def test_model_card_is_what_the_runtime_verifies(exported, tmp_path):
    """The card the training side writes is the one the runtime checks the default model against."""
    import hashlib

    from export.model_card import build_card
    from rresm_infer.errors import ModelError
    from rresm_infer.session import verify_against_card

    model, onnx_path, _, ckpt_path = exported
    summary = tmp_path / "summary.json"
    summary.write_text(json.dumps({"model": {"epe": 1.5}, "sgbm_filled": {"epe": 2.0}}))
    second = tmp_path / "model_openvino.onnx"  # a graph per runtime: each gets its own entry
    second.write_bytes(onnx_path.read_bytes()[:-1] + b"\x00")
    stats = tmp_path / "stats.json"
    stats.write_text(json.dumps({"rows": [{"name": "real", "colour_w1": 0.0}]}))
    card = build_card(ckpt_path, [onnx_path, second], None, {"synthetic": summary}, "test",
                      {"synthetic": "rresm-eval ..."}, 12.0, image_statistics=stats)
    assert card["synthetic_vs_real"]["rows"][0]["name"] == "real"
    assert card["files"][onnx_path.name]["sha256"] == hashlib.sha256(onnx_path.read_bytes()).hexdigest()
    assert card["files"][second.name]["sha256"] == hashlib.sha256(second.read_bytes()).hexdigest()
    assert card["parameters"]["deployed"] == deployed_parameter_count(model)
    assert card["parameters"]["total"] == sum(p.numel() for p in model.parameters())
    assert card["metrics"]["synthetic"]["sgbm_filled"]["epe"] == 2.0 and card["training"]["wall_seconds"] == 12.0
    card_path = tmp_path / "card.json"
    card_path.write_text(json.dumps(card))
    verify_against_card(onnx_path, card_path)  # accepted as written
    card["files"][onnx_path.name]["sha256"] = "0" * 64
    card_path.write_text(json.dumps(card))
    with pytest.raises(ModelError, match="does not match"):
        verify_against_card(onnx_path, card_path)


def test_validation_curve_adds_up_step_time(tmp_path):
    """The config comparison puts each validation point at its cumulative step time (a hand-made log)."""
    from export.model_card import validation_curve

    log = tmp_path / "log.csv"
    rows = ["step,loss,loss_pred0,loss_pred1,loss_refined,lr,sec_per_step,val_epe"]
    rows += [f"{s},1,1,1,1,0.001,{0.5 * s},{'' if s % 2 else 10.0 / s}" for s in range(1, 6)]
    log.write_text("\n".join(rows) + "\n")
    curve = validation_curve(log)
    assert curve["steps_logged"] == 5 and curve["median_sec_per_step"] == 1.5
    assert curve["validation"] == [{"step": 2, "compute_seconds": 1.5, "val_epe_px": 5.0},
                                   {"step": 4, "compute_seconds": 5.0, "val_epe_px": 2.5}]


def test_profile_names_every_part_of_the_exported_graph(exported):
    """The per-node profile's parts, on the graph the exporter writes: every stage found, and every node of the
    graph given a part (counted on the graph's nodes, not on their times, which load reorders)."""
    import onnx

    from rresm_infer.tools.profile import part_of, profile, unscoped_parts

    _, path, _, _ = exported
    p = profile(path, 64, 96, runs=1, threads=1)
    parts = set(p["by_part"])
    assert {"feature net", "cost volume", "3-D hourglass", "mca/mamba2", "regression", "convex upsampling", "hfdo",
            "photometric refinement", "edge snap"} <= parts
    assert sum(v["ms"] for v in p["by_part"].values()) == pytest.approx(p["kernel_ms"])
    # Identity and Constant nodes, and the Casts of the float16-stored weights, never run: onnxruntime removes or
    # folds them.
    nodes = [n for n in onnx.load(str(path)).graph.node
             if n.op_type not in ("Identity", "Constant") and not n.name.startswith(CAST_PREFIX)]
    unscoped = unscoped_parts([n.name for n in nodes])
    assert [n.name for n in nodes if part_of(n.name, n.op_type, unscoped) == "other"] == []


def test_unscoped_ops_are_told_apart_by_their_place_in_the_graph():
    from rresm_infer.tools.profile import part_of, unscoped_parts

    names = ["/feature/conv/Conv", "/Slice", "/Mul", "/aggregation/conv/Conv", "/head/head.0/Conv", "/Exp",
             "/upsample/Conv", "/hfdo/Conv", "/Sub", "/box/AveragePool", "/snap/Mul"]
    unscoped = unscoped_parts(names)
    assert unscoped == {"/Slice": "cost volume", "/Mul": "cost volume", "/Exp": "regression",
                        "/Sub": "photometric refinement"}
    got = [part_of(n, "Conv", unscoped) for n in names]
    assert got == ["feature net", "cost volume", "cost volume", "3-D hourglass", "regression", "regression",
                   "convex upsampling", "hfdo", "photometric refinement", "photometric refinement", "edge snap"]
    assert part_of("/Sub_1", "ReorderOutput", unscoped) == "layout"
    # Graphs traced through RRESM.forward name their nodes under /model.
    assert unscoped_parts(["/model/aggregation/a", "/model/Slice"]) == {"/model/Slice": "regression"}
