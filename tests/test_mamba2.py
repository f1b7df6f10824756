"""The closed-form (SSD) Mamba2 scan against the step-by-step recurrence, in float64."""
import pytest
import torch

from export.mamba2 import Mamba2, segsum, ssd_recurrence, ssd_scan


def random_scan_inputs(length: int, seed: int, n: int = 2, heads: int = 3, p: int = 4, s: int = 5):
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(n, length, heads, p, generator=g, dtype=torch.float64)
    dt = torch.nn.functional.softplus(torch.randn(n, length, heads, generator=g, dtype=torch.float64))
    A = -torch.exp(torch.randn(heads, generator=g, dtype=torch.float64))
    B = torch.randn(n, length, s, generator=g, dtype=torch.float64)
    C = torch.randn(n, length, s, generator=g, dtype=torch.float64)
    return x, dt, A, B, C


@pytest.mark.parametrize("length", [1, 2, 7, 64, 255, 257, 300])
def test_closed_form_equals_recurrence(length):
    x, dt, A, B, C = random_scan_inputs(length, seed=length)
    ref = ssd_recurrence(x, dt, A, B, C)
    got = ssd_scan(x, dt, A, B, C)
    assert torch.allclose(got, ref, rtol=1e-6, atol=1e-9 * ref.abs().max().item())
    # backward direction: scan the reversed sequence, as the Bi-Mamba2 does
    rev = [t.flip(1) for t in (x, dt)] + [A] + [t.flip(1) for t in (B, C)]
    assert torch.allclose(ssd_scan(*rev), ssd_recurrence(*rev), rtol=1e-6, atol=1e-9 * ref.abs().max().item())


def test_segsum_matches_naive_sums():
    a = torch.randn(2, 6, dtype=torch.float64)
    s = segsum(a)
    for t in range(6):
        for r in range(6):
            expected = a[:, r + 1 : t + 1].sum(-1) if t >= r else torch.full((2,), float("-inf"), dtype=torch.float64)
            assert torch.allclose(s[:, t, r], expected)


@pytest.mark.parametrize("length", [5, 130])
def test_mixer_closed_form_equals_recurrence_both_directions(length):
    torch.manual_seed(0)
    m = Mamba2(8, d_state=16, expand=4, headdim=8).double()
    u = torch.randn(2, length, 8, dtype=torch.float64)
    for seq in (u, u.flip(1)):
        ref = m(seq, scan=ssd_recurrence)
        assert torch.allclose(m(seq), ref, rtol=1e-6, atol=1e-10)


def test_gradients_flow_to_every_parameter():
    torch.manual_seed(0)
    m = Mamba2(8, d_state=16, expand=4, headdim=8)
    u = torch.randn(1, 20, 8, requires_grad=True)
    m(u).square().sum().backward()
    assert u.grad is not None and torch.isfinite(u.grad).all() and u.grad.abs().sum() > 0
    for name, p in m.named_parameters():
        assert p.grad is not None and torch.isfinite(p.grad).all() and p.grad.abs().sum() > 0, name


def test_parameter_names_follow_mamba_ssm():
    names = {k: tuple(v.shape) for k, v in Mamba2(32).state_dict().items()}
    assert names == {
        "dt_bias": (8,), "A_log": (8,), "D": (8,), "in_proj.weight": (776, 32), "conv1d.weight": (512, 1, 4),
        "conv1d.bias": (512,), "norm.weight": (256,), "out_proj.weight": (32, 256),
    }
