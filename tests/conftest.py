"""Fixtures: tiny ONNX graphs that follow the RRESM contract with known outputs, and the shared real data."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import onnx
import pytest
from onnx import TensorProto, helper

SHARED_DATA = Path(__file__).parents[1] / ".." / "shared" / "data"

DEFAULT_METADATA = {
    "model_name": "toy",
    "model_version": "0.0.1",
    "config": "{}",
    "max_disparity": "192",
    "pad_multiple": "8",
    "input_color_order": "RGB",
    "input_range": "0..1",
    "source_checkpoint_sha256": "0" * 64,
    "training_data": "none",
}


def make_model(
    path: Path,
    *,
    a: float = 0.0,
    b: float = 0.0,
    c: float = 0.0,
    nan: bool = False,
    metadata: dict[str, str | None] | None = None,
    input_names: tuple[str, str] = ("left", "right"),
    output_name: str = "disparity",
    input_type: int = TensorProto.FLOAT,
    output_rank: int = 4,
) -> Path:
    """disparity = a * left[:, 0] + b * right[:, 0] + c (channel 0 = red in the RGB contract), or NaN everywhere.

    The output passes through SpaceToDepth/DepthToSpace with block pad_multiple, an identity that onnxruntime
    refuses for H or W not a multiple of the block: the toy graph enforces the padding contract like a real one.
    """
    meta = dict(DEFAULT_METADATA)
    for k, v in (metadata or {}).items():
        if v is None:
            meta.pop(k, None)
        else:
            meta[k] = v
    try:
        block = int(meta.get("pad_multiple", "1"))
    except ValueError:
        block = 1
    ln, rn = input_names
    shape = ["N", 3, "H", "W"]
    inits = [
        helper.make_tensor("starts", TensorProto.INT64, [1], [0]),
        helper.make_tensor("ends", TensorProto.INT64, [1], [1]),
        helper.make_tensor("axes", TensorProto.INT64, [1], [1]),
        helper.make_tensor("a", TensorProto.FLOAT, [], [a]),
        helper.make_tensor("b", TensorProto.FLOAT, [], [b]),
        helper.make_tensor("c", TensorProto.FLOAT, [], [c]),
    ]
    nodes = []
    lf, rf = ln, rn
    if input_type != TensorProto.FLOAT:
        nodes += [
            helper.make_node("Cast", [ln], ["lf"], to=TensorProto.FLOAT),
            helper.make_node("Cast", [rn], ["rf"], to=TensorProto.FLOAT),
        ]
        lf, rf = "lf", "rf"
    nodes += [
        helper.make_node("Slice", [lf, "starts", "ends", "axes"], ["l0"]),
        helper.make_node("Slice", [rf, "starts", "ends", "axes"], ["r0"]),
        helper.make_node("Mul", ["l0", "a"], ["la"]),
        helper.make_node("Mul", ["r0", "b"], ["rb"]),
        helper.make_node("Add", ["la", "rb"], ["s"]),
        helper.make_node("Add", ["s", "c"], ["lin"]),
    ]
    last = "lin"
    if nan:
        nodes += [helper.make_node("Sub", ["l0", "l0"], ["z"]), helper.make_node("Div", ["z", "z"], ["nanv"])]
        last = "nanv"
    if block > 1:
        nodes += [
            helper.make_node("SpaceToDepth", [last], ["s2d"], blocksize=block),
            helper.make_node("DepthToSpace", ["s2d"], ["d2s"], blocksize=block),
        ]
        last = "d2s"
    out_shape: list = ["N", 1, "H", "W"]
    if output_rank == 3:
        nodes.append(helper.make_node("Squeeze", [last, "axes"], ["sq"]))
        last, out_shape = "sq", ["N", "H", "W"]
    nodes.append(helper.make_node("Identity", [last], [output_name]))
    graph = helper.make_graph(
        nodes,
        "toy_stereo",
        [helper.make_tensor_value_info(ln, input_type, shape), helper.make_tensor_value_info(rn, input_type, shape)],
        [helper.make_tensor_value_info(output_name, TensorProto.FLOAT, out_shape)],
        initializer=inits,
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    helper.set_model_props(model, meta)
    onnx.checker.check_model(model)
    onnx.save(model, str(path))
    return path


@pytest.fixture
def model_factory(tmp_path):
    counter = iter(range(10_000))

    def factory(**kwargs) -> Path:
        return make_model(tmp_path / f"toy_{next(counter)}.onnx", **kwargs)

    return factory


@pytest.fixture
def constant_model(tmp_path) -> Path:
    """Disparity 10 px everywhere."""
    return make_model(tmp_path / "constant10.onnx", c=10.0)


@pytest.fixture
def red_model(tmp_path) -> Path:
    """Disparity = 100 * red channel of the left image (0..100 px)."""
    return make_model(tmp_path / "red100.onnx", a=100.0)


@pytest.fixture
def shared_data() -> Path:
    if not SHARED_DATA.is_dir():
        pytest.skip(f"real test data not present at {SHARED_DATA.resolve()} (only CI and team machines have it)")
    return SHARED_DATA


@pytest.fixture
def toy_calibration():
    """A plausible 4 mm endoscope calibration for 64 x 48 images, with a little distortion and rotation."""
    import cv2

    from rresm_infer.calibration import StereoCalibration

    K = np.array([[60.0, 0, 31.5], [0, 60.0, 23.5], [0, 0, 1]])
    R, _ = cv2.Rodrigues(np.array([0.002, -0.003, 0.001]))
    return StereoCalibration(
        K1=K, D1=np.array([-0.01, 0.002, 0, 0, 0]), K2=K.copy(), D2=np.array([0.005, 0, 0, 0, 0]),
        R=R, T=np.array([-4.0, 0.02, 0.01]), image_size=(64, 48), source="toy",
    )
