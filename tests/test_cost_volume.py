"""Group-wise correlation volume against a naive per-pixel loop."""
import torch

from export.cost_volume import build_gwc_volume


def naive_gwc(left, right, max_disp, groups):
    n, c, h, w = left.shape
    out = torch.zeros(n, groups, max_disp, h, w, dtype=left.dtype)
    cg = c // groups
    for g in range(groups):
        for d in range(max_disp):
            for y in range(h):
                for x in range(w):
                    if x < d:
                        continue  # no match inside the image: zero
                    lf = left[:, g * cg : (g + 1) * cg, y, x]
                    rf = right[:, g * cg : (g + 1) * cg, y, x - d]
                    out[:, g, d, y, x] = (lf * rf).sum(1) / cg
    return out


def test_matches_naive_reference_including_the_left_border():
    torch.manual_seed(0)
    left, right = torch.randn(2, 12, 3, 9, dtype=torch.float64), torch.randn(2, 12, 3, 9, dtype=torch.float64)
    vol = build_gwc_volume(left, right, max_disp=6, groups=4)
    ref = naive_gwc(left, right, 6, 4)
    assert vol.shape == (2, 4, 6, 3, 9)
    assert torch.allclose(vol, ref, atol=1e-12)
    assert (vol[:, :, 5, :, :5] == 0).all()  # x < d


def test_disparities_wider_than_the_image():
    torch.manual_seed(1)
    left, right = torch.randn(1, 4, 2, 3, dtype=torch.float64), torch.randn(1, 4, 2, 3, dtype=torch.float64)
    assert torch.allclose(build_gwc_volume(left, right, 5, 2), naive_gwc(left, right, 5, 2))
