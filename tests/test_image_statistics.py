"""Image statistics of rendered vs real frames: each statistic against an image whose value is known."""
from __future__ import annotations

import math

import numpy as np
import pytest

from export import image_statistics as st


def _power_law_noise(shape: tuple[int, int], exponent: float, seed: int = 0) -> np.ndarray:
    """Real noise whose power spectrum is |f|^-exponent exactly (random phases, unit-modulus amplitudes)."""
    h, w = shape
    rng = np.random.default_rng(seed)
    f = np.sqrt(np.fft.fftfreq(h)[:, None] ** 2 + np.fft.fftfreq(w)[None, :] ** 2)
    f[0, 0] = 1.0
    spectrum = f ** (-exponent / 2.0) * np.exp(2j * math.pi * rng.random(shape))
    return np.real(np.fft.ifft2(spectrum))


@pytest.mark.parametrize("exponent", [1.0, 2.0, 3.0])
def test_spectral_slope_recovers_a_known_power_law(exponent):
    grey = _power_law_noise((256, 256), exponent)
    # Taking the real part halves the power evenly, and the Hann window only blurs the spectrum locally.
    assert st.spectral_slope(grey) == pytest.approx(-exponent, abs=0.15)


def test_gradient_of_a_ramp_is_its_slope_and_a_flat_image_is_flat():
    ramp = np.repeat(np.repeat((np.arange(64) * 3.0).astype(np.uint8)[None, :, None], 48, axis=0), 3, axis=2)
    g = st.grey_gradient(ramp)
    np.testing.assert_allclose(g[2:-2, 2:-2], 3.0, atol=1e-4)  # 3 grey levels per px, away from the border
    flat = np.full((48, 64, 3), 120, np.uint8)
    s = st.image_statistics(flat)
    assert s.gradient_median == 0.0 and s.flat_fraction == 1.0 and s.mean_rgb == (120.0, 120.0, 120.0)
    assert s.black_fraction == 0.0 and s.blown_fraction == 0.0 and s.centre_to_rim == pytest.approx(1.0)


def test_centre_to_rim_of_a_lit_disc():
    h, w = 101, 101
    yy, xx = np.ogrid[0:h, 0:w]
    r = np.hypot(xx - 50, yy - 50) / np.hypot(50, 50)
    grey = np.where(r < 0.5, 200.0, 50.0)
    assert st.centre_to_rim(grey) == pytest.approx(4.0)


def test_wasserstein1_of_a_shift_is_the_shift_and_of_a_sample_with_itself_zero():
    a = np.random.default_rng(1).normal(size=5000)
    assert st.wasserstein1(a, a + 2.5) == pytest.approx(2.5, abs=1e-9)
    assert st.wasserstein1(a, a) == 0.0


def test_a_rendered_set_equal_to_the_real_one_is_at_distance_zero():
    rng = np.random.default_rng(3)
    real = [rng.integers(0, 256, (40, 50, 3), dtype=np.uint8) for _ in range(2)]
    brighter = [np.clip(im.astype(np.int16) + 20, 0, 255).astype(np.uint8) for im in real]
    rows = st.compare_sets(real, {"same": real, "brighter": brighter})
    assert [r.name for r in rows] == ["real", "same", "brighter"]
    # The pools are random pixel samples of the same images: close to 0, not exactly.
    assert rows[1].colour_w1 < 2.0 and rows[1].gradient_w1 < 0.5
    assert rows[2].colour_w1 > 15.0
    assert "| brighter | 2 |" in st.markdown_table(rows)


def test_an_unreadable_real_frame_is_one_line_and_exit_2(tmp_path):
    import subprocess
    import sys

    bad = tmp_path / "frame.png"
    bad.write_bytes(b"not a png")
    run = subprocess.run([sys.executable, "-m", "export.image_statistics", "--real", str(bad), "--count", "1"],
                         capture_output=True, text=True)
    assert run.returncode == 2
    assert run.stderr.strip() == f"{bad}: not a readable image"


def test_shared_texture_is_the_share_of_the_faint_detail_both_views_see():
    """A white texture of std 10 seen by both views, each adding its own white noise of std 10: the high-passed
    views correlate by 10^2 / (10^2 + 10^2) = 0.5; without the noise exactly 1; with noise alone 0."""
    rng = np.random.default_rng(0)
    h, w, d = 120, 160, 5
    scene = rng.normal(0.0, 10.0, (h, w + d))

    def rgb(grey: np.ndarray) -> np.ndarray:
        return np.repeat(np.clip(np.rint(128.0 + grey), 0, 255).astype(np.uint8)[..., None], 3, axis=2)

    left, right = scene[:, :w], scene[:, d:d + w]  # right[y, x - d] = left[y, x]: disparity d everywhere
    disparity, mask = np.full((h, w), float(d), np.float32), np.ones((h, w), bool)
    everything = ((0.0, 1e9),)
    (alike,) = st.shared_texture([(rgb(left), rgb(right), disparity, mask)], everything)
    assert alike == pytest.approx(1.0, abs=1e-6)
    noisy = [(rgb(left + rng.normal(0, 10, (h, w))), rgb(right + rng.normal(0, 10, (h, w))), disparity, mask)]
    assert st.shared_texture(noisy, everything)[0] == pytest.approx(0.5, abs=0.03)
    apart = [(rgb(rng.normal(0, 10, (h, w))), rgb(rng.normal(0, 10, (h, w))), disparity, mask)]
    assert abs(st.shared_texture(apart, everything)[0]) < 0.03
    # Every pixel left out by the mask: NaN rather than a number from nothing.
    assert math.isnan(st.shared_texture([(rgb(left), rgb(right), disparity, ~mask)], everything)[0])
