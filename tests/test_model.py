"""Block shapes and parameter counts against the numbers read off the authors' release (shared/rresm-reference.md)."""
import pytest
import torch

from export.config import CONFIGS, get_config
from export.mca import MCA
from export.mobilenetv4 import MobileNetV4, make_divisible
from export.rresm import RRESM


def count(module: torch.nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


@pytest.fixture(scope="module")
def rresm():
    torch.manual_seed(0)
    return RRESM(get_config("rresm"))


def test_make_divisible_follows_timm():
    assert [make_divisible(v) for v in (32 * 4, 48 * 4, 80 * 6, 3.0, 20)] == [128, 192, 480, 8, 24]


def test_encoder_count_and_stage_shapes():
    enc = MobileNetV4()
    assert abs(count(enc) - 6.96e6) < 0.01e6
    feats = enc(torch.rand(1, 3, 64, 96))
    assert [tuple(f.shape[1:]) for f in feats] == [(48, 16, 24), (80, 8, 12), (160, 4, 6), (256, 2, 3)]


def test_encoder_keys_are_timms():
    keys = MobileNetV4().state_dict().keys()
    for k in ("conv_stem.weight", "bn1.running_var", "blocks.0.0.conv_exp.weight", "blocks.0.0.bn2.weight",
              "blocks.1.0.dw_start.conv.weight", "blocks.1.0.dw_mid.bn.bias", "blocks.2.6.pw_exp.conv.weight",
              "blocks.3.10.pw_proj.bn.running_mean"):
        assert k in keys, k
    assert "blocks.2.5.dw_mid.conv.weight" not in keys  # a k0 block has no mid depthwise conv
    assert not any(k.startswith("blocks.4") for k in keys)
    assert len([k for k in keys if k.startswith("blocks.3.")]) > 0 and max(
        int(k.split(".")[2]) for k in keys if k.startswith("blocks.3.")) == 10  # 11 blocks, r2 entries counted twice


def test_decoder_and_out_proj_count(rresm):
    decoder = count(rresm.feature) - count(rresm.feature.encoder)
    assert abs(decoder - 2.70e6) < 0.005e6
    assert rresm.feature.context_channels == 96


def test_mamba_mixer_counts(rresm):
    hg = rresm.aggregation.hourglass
    assert count(hg.mca1.mamba.fwd.mixer) == 35_864
    assert count(hg.mca2.mamba.fwd.mixer) == 119_576


def test_hfdo_and_total(rresm):
    assert count(rresm.hfdo) == 29_569  # + 1,024 fixed Haar taps = 30.6 k as the release counts them
    assert abs(count(rresm) - 11.2e6) < 0.05e6


def test_feature_shapes(rresm):
    feats, ctx = rresm.feature(torch.rand(2, 3, 64, 128))
    assert feats.shape == (2, 320, 16, 32) and ctx.shape == (2, 96, 16, 32)


def test_mca_shapes_and_reweighting():
    torch.manual_seed(0)
    m = MCA(8, d_state=16, expand=2).eval()
    x = torch.randn(2, 8, 6, 5, 7)
    y = m(x)
    assert y.shape == x.shape
    normed = torch.nn.functional.instance_norm(x)
    ratio = y / normed  # the product of three attention maps, each in (0, 1)
    assert ((ratio > 0) & (ratio < 1)).all()


def test_mca_axis_maxima_exact_and_one_axis_per_reduce(tmp_path):
    """The descriptors are exactly the two-axis maxima of Eq. 2, and the exported graph reduces one axis at a time
    (onnxruntime's multi-axis ReduceMax took up to 9x longer)."""
    import warnings

    import onnx

    from export.mca import axis_maxima

    x = torch.randn(2, 4, 6, 5, 7)
    m_d, m_h, m_w = axis_maxima(x)
    assert torch.equal(m_d, x.amax(dim=(3, 4))) and torch.equal(m_h, x.amax(dim=(2, 4)))
    assert torch.equal(m_w, x.amax(dim=(2, 3)))
    path = tmp_path / "mca.onnx"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the TorchScript exporter's deprecation notices
        torch.onnx.export(MCA(4, d_state=8, expand=2).eval(), (x,), str(path), opset_version=17, dynamo=False)
    reduces = [n for n in onnx.load(str(path)).graph.node if n.op_type == "ReduceMax"]
    axes = [list(next(a.ints for a in n.attribute if a.name == "axes")) for n in reduces]
    assert len(reduces) == 5 and all(len(a) == 1 for a in axes), axes


def test_mca_equals_the_literal_release_form_in_float64():
    """Eqs. 2-5 written out (instance-normalised volume, two-axis maxima, the product of three maps) against MCA's
    folded form (maxima taken before the scale, the scale joined to a_D, the squares summed inside one reduction)."""
    torch.manual_seed(0)
    m = MCA(8, d_state=16, expand=2).double().eval()
    x = torch.randn(2, 8, 6, 5, 7, dtype=torch.float64) * 3 + 1
    xn = torch.nn.functional.instance_norm(x, eps=1e-5)
    d, h, w = x.shape[2:]
    z = torch.cat([m.proj_d(xn.amax((3, 4)).transpose(1, 2)), m.proj_h(xn.amax((2, 4)).transpose(1, 2)),
                   m.proj_w(xn.amax((2, 3)).transpose(1, 2))], 1)
    a_d, a_h, a_w = (torch.sigmoid(t).transpose(1, 2) for t in torch.split(torch.sigmoid(m.mamba(z)), [d, h, w], 1))
    ref = xn * a_d[..., :, None, None] * a_h[..., None, :, None] * a_w[..., None, None, :]
    with torch.no_grad():
        torch.testing.assert_close(m(x), ref, rtol=1e-12, atol=1e-12)


def test_exported_mca_writes_the_volume_three_times(tmp_path):
    """Every full-size tensor the MCA graph writes is a pass over the volume (memory-bound: the MCA on the
    full-resolution volume was ~9 % of a pair): centred, and two products for Eq. 5."""
    import warnings

    import onnx

    x = torch.randn(1, 4, 6, 5, 7)
    path = tmp_path / "mca.onnx"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(MCA(4, d_state=8, expand=2).eval(), (x,), str(path), opset_version=17, dynamo=False)
    model = onnx.shape_inference.infer_shapes(onnx.load(str(path)))
    shapes = {v.name: [d.dim_value for d in v.type.tensor_type.shape.dim]
              for v in [*model.graph.value_info, *model.graph.output]}
    full = [n.op_type for n in model.graph.node if shapes.get(n.output[0]) == list(x.shape)]
    assert full == ["Sub", "Mul", "Mul"], full


@pytest.mark.parametrize("name", list(CONFIGS))
def test_forward_shapes_train_and_eval(name):
    torch.manual_seed(0)
    model = RRESM(get_config(name))
    left, right = torch.rand(1, 3, 64, 96), torch.rand(1, 3, 64, 96)
    model.train()
    preds = model(left, right)
    assert all(p.shape == (1, 1, 64, 96) for p in preds)
    model.eval()
    with torch.no_grad():
        out = model(left, right)
        disparity, confidence = model.forward_with_confidence(left, right)
    assert out.shape == (1, 1, 64, 96) and (out >= 0).all() and (out <= 192).all()
    assert torch.equal(disparity, out)  # the confidence leaves the disparity's computation as it was
    assert confidence.shape == (1, 1, 64, 96) and confidence.min() >= 0 and confidence.max() <= 1
    with pytest.raises(RuntimeError):
        model.train().forward_with_confidence(left, right)


def test_frozen_encoder_gets_no_gradient():
    model = RRESM(get_config("rresm_small").with_(freeze_encoder=True)).train()
    assert not any(p.requires_grad for p in model.feature.encoder.parameters())
    assert not model.feature.encoder.training
    assert len(model.parameter_groups(1e-3)) == 1
