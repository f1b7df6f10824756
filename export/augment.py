"""Training samples and the augmentations that keep their ground truth exact.

A :class:`StereoSample` is a rectified pair with the left view's disparity (``x_right = x_left - d``) and
occlusion, and optionally the right view's (``x_left = x_right + d_right``). Geometric operations here are the ones
that map a rectified pair with its ground truth onto another rectified pair with its ground truth:

- the same crop window in both views (disparity is a horizontal offset, unchanged by a common shift);
- a vertical flip of both views (rows stay rows);
- a horizontal flip with the views swapped (mirror images of a rectified pair are a rectified pair whose left view
  is the mirrored right one), which needs the right view's disparity.

A vertical shift of one view, a rotation or a scale of one view would break the epipolar geometry the ground truth
assumes, so they are not offered. Photometric changes are small and may differ between the views, as the gains of
two real sensors do. Everything is drawn from the numpy Generator passed in: same generator state, same output.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import cv2
import numpy as np


@dataclass
class StereoSample:
    """A stereo pair and its ground truth as numpy arrays.

    ``left``/``right``: HxWx3 float32 RGB in [0, 1]. ``disparity``: HxW float32 px of the left view, 0 = unknown.
    ``occlusion``: HxW bool, True where the left pixel is not seen by the right camera, False where unknown.
    ``disparity_right``/``occlusion_right``: the same for the right view, None when the source has none.
    """

    left: np.ndarray
    right: np.ndarray
    disparity: np.ndarray
    occlusion: np.ndarray
    disparity_right: np.ndarray | None = None
    occlusion_right: np.ndarray | None = None

    @property
    def shape(self) -> tuple[int, int]:
        return self.disparity.shape


@dataclass(frozen=True)
class PhotometricRange:
    """Ranges of the photometric augmentation: the ``*_range`` values are drawn once for both views, the
    ``*_asymmetry`` values are the extra per-view spread (so the views differ a little, as real sensors do)."""

    brightness_range: tuple[float, float] = (0.75, 1.3)
    brightness_asymmetry: float = 0.04
    contrast_range: tuple[float, float] = (0.8, 1.2)
    contrast_asymmetry: float = 0.04
    gamma_range: tuple[float, float] = (0.8, 1.25)
    gamma_asymmetry: float = 0.03
    hue_range_deg: float = 8.0
    hue_asymmetry_deg: float = 1.0
    saturation_range: tuple[float, float] = (0.8, 1.2)
    saturation_asymmetry: float = 0.04
    noise_sigma_max: float = 0.02


def _map_fields(sample: StereoSample, op) -> StereoSample:
    """Apply ``op`` to every array of the sample (None stays None)."""
    return StereoSample(**{f.name: (None if (v := getattr(sample, f.name)) is None else op(v))
                           for f in dataclasses.fields(sample)})


def crop(sample: StereoSample, top: int, left: int, height: int, width: int) -> StereoSample:
    """The window [top, top + height) x [left, left + width) of every array, padded with zeros (black, unknown
    disparity, not occluded) where it reaches outside."""
    h, w = sample.shape
    pad = (max(0, -top), max(0, top + height - h), max(0, -left), max(0, left + width - w))

    def cut(a: np.ndarray) -> np.ndarray:
        if any(pad):
            a = np.pad(a, ((pad[0], pad[1]), (pad[2], pad[3])) + ((0, 0),) * (a.ndim - 2))
        y, x = top + pad[0], left + pad[2]
        return np.ascontiguousarray(a[y:y + height, x:x + width])

    return _map_fields(sample, cut)


def random_crop(sample: StereoSample, size: tuple[int, int], rng: np.random.Generator) -> StereoSample:
    """A uniformly placed ``size`` = (height, width) window; a sample smaller than that is padded, centred."""
    h, w = sample.shape
    ch, cw = size
    top = int(rng.integers(0, h - ch + 1)) if h >= ch else -((ch - h) // 2)
    left = int(rng.integers(0, w - cw + 1)) if w >= cw else -((cw - w) // 2)
    return crop(sample, top, left, ch, cw)


def centre_crop(sample: StereoSample, size: tuple[int, int]) -> StereoSample:
    h, w = sample.shape
    return crop(sample, (h - size[0]) // 2, (w - size[1]) // 2, *size)


def flip_vertical(sample: StereoSample) -> StereoSample:
    """Both views upside down: every row keeps its pixels, so every disparity stays valid."""
    return _map_fields(sample, lambda a: np.ascontiguousarray(a[::-1]))


def swap_and_mirror(sample: StereoSample) -> StereoSample:
    """Mirror both views left-right and swap them. In the mirrored pair the old right view is on the left and a
    point's disparity is what it was in the old right view, so this needs ``disparity_right``."""
    if sample.disparity_right is None:
        raise ValueError("swap_and_mirror needs the right view's disparity")

    def mirror(a: np.ndarray | None) -> np.ndarray | None:
        return None if a is None else np.ascontiguousarray(a[:, ::-1])

    occlusion = mirror(sample.occlusion_right)
    return StereoSample(
        left=mirror(sample.right), right=mirror(sample.left),
        disparity=mirror(sample.disparity_right),
        occlusion=occlusion if occlusion is not None else np.zeros(sample.shape, bool),
        disparity_right=mirror(sample.disparity), occlusion_right=mirror(sample.occlusion),
    )


def _adjust_view(image: np.ndarray, brightness: float, contrast: float, gamma: float, hue_deg: float,
                 saturation: float, noise_sigma: float, rng: np.random.Generator) -> np.ndarray:
    """One view: contrast about the mean, brightness, gamma, hue rotation and saturation (in HSV), Gaussian noise."""
    img = image.astype(np.float32, copy=True)
    mean = img.mean(axis=(0, 1), keepdims=True)
    img = (img - mean) * np.float32(contrast) + mean
    img = np.clip(img * np.float32(brightness), 0.0, 1.0) ** np.float32(gamma)
    hsv = cv2.cvtColor(img, cv2.COLOR_RGB2HSV)  # float input: H in degrees [0, 360), S and V in [0, 1]
    hsv[..., 0] = np.mod(hsv[..., 0] + np.float32(hue_deg), 360.0)
    hsv[..., 1] = np.clip(hsv[..., 1] * np.float32(saturation), 0.0, 1.0)
    img = cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)
    if noise_sigma > 0:
        img += rng.standard_normal(img.shape, dtype=np.float32) * np.float32(noise_sigma)
    return np.clip(img, 0.0, 1.0)


def photometric(sample: StereoSample, rng: np.random.Generator,
                ranges: PhotometricRange = PhotometricRange()) -> StereoSample:
    """Brightness, contrast, gamma, hue, saturation and noise, nearly the same for both views. Ground truth is
    untouched."""
    r = ranges
    shared = {
        "brightness": rng.uniform(*r.brightness_range), "contrast": rng.uniform(*r.contrast_range),
        "gamma": rng.uniform(*r.gamma_range), "hue_deg": rng.uniform(-r.hue_range_deg, r.hue_range_deg),
        "saturation": rng.uniform(*r.saturation_range),
    }
    noise = rng.uniform(0.0, r.noise_sigma_max)
    views = []
    for image in (sample.left, sample.right):
        views.append(_adjust_view(
            image,
            brightness=shared["brightness"] * (1.0 + rng.uniform(-r.brightness_asymmetry, r.brightness_asymmetry)),
            contrast=shared["contrast"] * (1.0 + rng.uniform(-r.contrast_asymmetry, r.contrast_asymmetry)),
            gamma=shared["gamma"] * (1.0 + rng.uniform(-r.gamma_asymmetry, r.gamma_asymmetry)),
            hue_deg=shared["hue_deg"] + rng.uniform(-r.hue_asymmetry_deg, r.hue_asymmetry_deg),
            saturation=shared["saturation"] * (1.0 + rng.uniform(-r.saturation_asymmetry, r.saturation_asymmetry)),
            noise_sigma=noise, rng=rng,
        ))
    return dataclasses.replace(sample, left=views[0], right=views[1])


@dataclass(frozen=True)
class Augmentation:
    """The training augmentation: random crop to ``crop`` (None: keep the size), vertical flip with probability
    ``p_flip_vertical``, swap-and-mirror with ``p_swap`` where the right disparity is known, photometric changes
    with ``p_photometric``."""

    crop: tuple[int, int] | None = None
    p_flip_vertical: float = 0.5
    p_swap: float = 0.5
    p_photometric: float = 0.9
    photometric: PhotometricRange = PhotometricRange()

    def __call__(self, sample: StereoSample, rng: np.random.Generator) -> StereoSample:
        # Decided up front, so whether a step applies does not shift the random stream of the others.
        u_flip, u_swap, u_photo = rng.random(3)
        if self.crop is not None:
            sample = random_crop(sample, self.crop, rng)
        if u_flip < self.p_flip_vertical:
            sample = flip_vertical(sample)
        if u_swap < self.p_swap and sample.disparity_right is not None:
            sample = swap_and_mirror(sample)
        if u_photo < self.p_photometric:
            sample = photometric(sample, rng, self.photometric)
        return sample
