"""The convex upsampler against bilinear interpolation and a per-pixel loop."""
import numpy as np
import torch
import torch.nn.functional as F

from export.upsample import FACTOR, ConvexUpsample, bilinear_taps


def test_untrained_upsampler_is_bilinear_interpolation():
    torch.manual_seed(0)
    up = ConvexUpsample(8, hidden=4, floor=1e-12).eval()
    disparity, context = torch.rand(2, 1, 5, 7) * 50, torch.randn(2, 8, 5, 7)
    want = F.interpolate(disparity, scale_factor=FACTOR, mode="bilinear", align_corners=False)
    torch.testing.assert_close(up(disparity, context), want, atol=1e-4, rtol=0)


def test_bilinear_taps_are_convex_and_centred():
    taps = bilinear_taps().double()
    assert torch.allclose(taps.sum(0), torch.ones(FACTOR * FACTOR, dtype=torch.float64))
    offsets = torch.tensor([(dy, dx) for dy in (-1, 0, 1) for dx in (-1, 0, 1)], dtype=torch.float64)
    t = (torch.arange(FACTOR, dtype=torch.float64) + 0.5) / FACTOR - 0.5
    centre = taps.T @ offsets  # where each sub-pixel's weights put it, in coarse pixels
    want = torch.stack(torch.meshgrid(t, t, indexing="ij"), -1).reshape(-1, 2)
    assert torch.allclose(centre, want)


def test_trained_weights_follow_a_per_pixel_loop():
    torch.manual_seed(1)
    up = ConvexUpsample(3, hidden=4).eval()
    with torch.no_grad():
        for p in up.parameters():
            p.normal_(0, 1)
    disparity, context = torch.rand(1, 1, 3, 4) * 10, torch.randn(1, 3, 3, 4)
    got = up(disparity, context)[0, 0].detach().numpy()
    logits = up.mask(context)[0].detach().numpy().reshape(9, FACTOR * FACTOR, 3, 4)
    d = np.pad(disparity[0, 0].numpy(), 1, mode="edge")
    want = np.zeros((3 * FACTOR, 4 * FACTOR))
    for y in range(3):
        for x in range(4):
            for i in range(FACTOR):
                for j in range(FACTOR):
                    z = logits[:, i * FACTOR + j, y, x]
                    w = np.exp(z - z.max()) / np.exp(z - z.max()).sum()
                    neighbours = [d[y + dy, x + dx] for dy in range(3) for dx in range(3)]
                    want[y * FACTOR + i, x * FACTOR + j] = float(np.dot(w, neighbours))
    np.testing.assert_allclose(got, want, atol=1e-4)
