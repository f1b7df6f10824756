"""Haar analysis/synthesis and the HFDO module."""
import torch

from export.hfdo import HFDO, HaarDWT, HaarIDWT, WaveletFilter


def test_haar_round_trip_is_exact():
    x = torch.randn(2, 5, 12, 18, dtype=torch.float64)
    dwt, idwt = HaarDWT(5).double(), HaarIDWT(5).double()
    assert torch.allclose(idwt(dwt(x)), x, atol=1e-12)


def test_haar_bands_match_hand_computed_values():
    x = torch.tensor([[[[1.0, 2.0], [3.0, 4.0]]]])
    bands = HaarDWT(1)(x)[0, :, 0, 0]
    # LL = (a+b+c+d)/2, LH = (a-b+c-d)/2, HL = (a+b-c-d)/2, HH = (a-b-c+d)/2
    assert torch.allclose(bands, torch.tensor([5.0, -1.0, -2.0, 0.0]))


def _identity_filter(channels: int, omega: float) -> WaveletFilter:
    f = WaveletFilter(channels, omega).double()
    with torch.no_grad():
        f.band_conv.weight.zero_()
        f.band_conv.weight[:, 0, 1, 1] = 1.0  # Dirac kernels
        f.band_scale.fill_(1.0)
    return f


def test_omega_one_makes_the_wavelet_branch_an_identity():
    x = torch.randn(1, 4, 16, 20, dtype=torch.float64)
    assert torch.allclose(_identity_filter(4, omega=1.0).wavelet_branch(x), x, atol=1e-12)


def test_omega_attenuates_only_the_low_band():
    f = _identity_filter(3, omega=0.3)
    flat = torch.full((1, 3, 8, 8), 2.0, dtype=torch.float64)  # only LL is non-zero
    # interior pixels: away from the 3x3 band convs' zero padding
    assert torch.allclose(f.wavelet_branch(flat)[..., 2:-2, 2:-2], 0.3 * flat[..., 2:-2, 2:-2])
    checker = (torch.arange(8)[:, None] + torch.arange(8)[None, :]) % 2 * 2.0 - 1.0  # only HH
    checker = checker.expand(1, 3, 8, 8).double()
    assert torch.allclose(f.wavelet_branch(checker)[..., 2:-2, 2:-2], checker[..., 2:-2, 2:-2])


def test_hfdo_output_is_relu_of_disparity_plus_residual():
    torch.manual_seed(0)
    m = HFDO(96, 32).eval()
    disp = torch.randn(1, 1, 64, 96) * 10
    out = m(disp, torch.randn(1, 96, 16, 24))
    assert out.shape == disp.shape and (out >= 0).all()
    with torch.no_grad():
        m.proj.weight.zero_()
    assert torch.equal(m(disp, torch.randn(1, 96, 16, 24)), torch.relu(disp))


def test_hfdo_parameter_count_matches_the_release():
    m = HFDO(96, 32)
    trainable = sum(p.numel() for p in m.parameters())
    fixed = m.filter.dwt.weight.numel() + m.filter.idwt.weight.numel()
    assert trainable == 29_569
    # the release keeps the Haar filters as (frozen) parameters: 30,593, "about 30.6 k"
    assert trainable + fixed == 30_593
    assert not any("dwt" in name for name, _ in m.named_parameters())
