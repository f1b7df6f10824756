"""Synthetic endoscopic stereo pairs with exact ground truth, for training RRESM.

The camera pair is a rectified pinhole pair: focal ``f`` px, principal point at the image centre, the right camera
``baseline`` mm to the right of the left one. A point at depth ``Z`` mm has disparity ``d = f * baseline / Z`` px and
``x_right = x_left - d`` on the same row.

Why the ground truth is exact: every surface is defined so that the ray of any pixel of either view can be
intersected with it in closed form.

- A tissue layer is a smooth inverse-depth map ``w = 1 / Z`` sampled at the integer columns of a left-view grid that
  is wider than the image (so that it covers everything the right camera sees) and *defined* as linear in ``x``
  between those samples. Along a row the right-view column ``x_r = x_l - f b w(x_l)`` is then piecewise linear too,
  and increasing (the generator bounds the slope), so it is inverted exactly by linear interpolation. Its texture
  and presence (alpha) are functions on the same grid, so both views see the same painted surface.
- An instrument is a cylinder with a hemispherical tip, intersected analytically with the rays of each camera.
- Each view keeps, per pixel, the nearest surface (z-buffer); a left pixel is occluded when the right camera's ray
  through the same 3-D point hits another surface in front of it, or leaves the right image.

Only what the light does may differ between the views: specular highlights (the viewer moves), vignetting, blur and
sensor noise. ``clean=True`` turns those off, leaving two views that agree up to texture interpolation.
"""
from __future__ import annotations

import argparse
import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path
from statistics import NormalDist
from typing import NamedTuple

import cv2
import numpy as np

from rresm_infer.formats import atomic_write, write_uint16_png

DEPTH_RANGE_MM = (20.0, 200.0)
# Largest left-to-right column step of a tissue surface, in px per px: below 1 the right view never folds onto
# itself, so a row of the right image is the exact, monotone re-parameterisation of a row of the left grid.
MAX_DISPARITY_STEP = 0.85


# Sensor noise from one random byte a pixel through a table of Gaussian quantiles: several times faster than numpy's
# normal sampler and indistinguishable from Gaussian at 8-bit output.
_GAUSS_LUT = np.array([NormalDist().inv_cdf((k + 0.5) / 256) for k in range(256)], dtype=np.float32)


@dataclass(frozen=True)
class SyntheticPair:
    """One rendered stereo pair and its exact ground truth.

    ``left``/``right``: HxWx3 uint8 RGB. ``disparity_left``/``disparity_right``: float32 px, positive, defined at every
    pixel (``x_right = x_left - disparity_left``, ``x_left = x_right + disparity_right``). ``occlusion_left``: bool,
    True where the left pixel's surface point is not seen by the right camera (hidden or outside its image).
    ``depth_left``: float32 mm along the optical axis.
    """

    left: np.ndarray
    right: np.ndarray
    disparity_left: np.ndarray
    disparity_right: np.ndarray
    occlusion_left: np.ndarray
    depth_left: np.ndarray
    focal_px: float
    baseline_mm: float


@dataclass(frozen=True)
class _Camera:
    height: int
    width: int
    focal: float
    baseline: float

    @property
    def cx(self) -> float:
        return (self.width - 1) / 2.0

    @property
    def cy(self) -> float:
        return (self.height - 1) / 2.0

    @property
    def fb(self) -> float:
        return self.focal * self.baseline


class _RowLookup:
    """Row-wise piecewise-linear interpolation with fixed knots: ``lookup(values, queries)[r]`` interpolates
    ``values[r]`` at ``queries[r]`` on the knots of row r.

    The knots must increase along each row and span that row's queries. All rows go through one ``np.interp``:
    offsetting row r by r * stride makes the concatenated knots globally increasing.
    """

    def __init__(self, knots: np.ndarray) -> None:
        stride = float(knots.max() - knots.min()) + 16.0
        self._offset = (np.arange(knots.shape[0], dtype=np.float64) * stride)[:, None]
        self._knots = (knots + self._offset).ravel()

    def __call__(self, values: np.ndarray, queries: np.ndarray) -> np.ndarray:
        flat = np.interp((queries + self._offset).ravel(), self._knots, values.ravel())
        return flat.reshape(queries.shape)


@dataclass(frozen=True)
class _Grid:
    """The left-view sampling grid of the tissue layers: column ``j`` is left-image column ``x0 + j``; wider than the
    image so that it covers everything the right camera sees."""

    x0: int
    height: int
    width: int

    @property
    def shape(self) -> tuple[int, int]:
        return self.height, self.width

    def columns(self) -> np.ndarray:
        return np.arange(self.x0, self.x0 + self.width, dtype=np.float64)

    def coarse_coords(self, cam: _Camera, step: int) -> tuple[np.ndarray, np.ndarray]:
        """Left-image (x - cx, y - cy) of every ``step``-th grid sample: a row vector and a column vector."""
        return ((self.columns()[::step] - cam.cx)[None, :], (np.arange(self.height)[::step] - cam.cy)[:, None])


@dataclass
class _Tissue:
    inv_depth: np.ndarray  # (H, grid.width) float64, 1/mm
    alpha: np.ndarray | None  # (H, grid.width) float32; the layer is present where alpha >= 0.5; None: everywhere
    colour: np.ndarray  # (H, grid.width, 3) float32 linear RGB, albedo times diffuse light
    specular_left: np.ndarray  # (H, grid.width) float32 highlight seen from the left camera
    specular_right: np.ndarray  # the same seen from the right camera
    to_grid: _RowLookup  # right-image column -> grid column of the point of this surface it sees


@dataclass(frozen=True)
class _Shaft:
    tip: np.ndarray  # centre of the hemispherical tip, mm, left camera frame
    axis: np.ndarray  # unit vector from the tip along the shaft
    radius: float
    metal_length: float  # mm of bright metal behind the tip; the rest of the shaft is dark plastic
    metal: np.ndarray  # linear RGB
    plastic: np.ndarray
    shininess: float
    far_depth: float  # largest depth of the visible part of the axis, mm (sets the coarse culling margin)


@dataclass
class _Hits:
    """What the rays through some pixels hit on one surface: ``depth`` (mm, inf: missed), and where shaded its
    linear colour and highlight. For a layer with a soft border, ``alpha`` too (hit where alpha >= 0.5)."""

    depth: np.ndarray
    colour: np.ndarray | None = None
    specular: np.ndarray | None = None
    alpha: np.ndarray | None = None


@dataclass
class _Scene:
    cam: _Camera
    grid: _Grid
    light: np.ndarray  # position of the light, mm, left camera frame
    tissues: list[_Tissue]  # [background, optional front flap with a soft border]
    shafts: list[_Shaft]
    grid_columns: np.ndarray  # (H, grid.width) float64 grid column of every sample
    column_lookup: _RowLookup  # interpolation of grid maps at real-valued grid columns


def _srgb_to_linear(rgb: tuple[float, float, float] | np.ndarray) -> np.ndarray:
    return np.asarray(rgb, dtype=np.float32) ** 2.2


# Tissue colours (sRGB): pink mucosa, pale pink, dark red, fat yellow, liver brown-red; vessels are darker red.
_TISSUE_PALETTE = _srgb_to_linear([(0.82, 0.40, 0.36), (0.92, 0.60, 0.55), (0.62, 0.18, 0.16), (0.93, 0.80, 0.48),
                                   (0.55, 0.20, 0.14)])
_VESSEL_COLOUR = _srgb_to_linear((0.40, 0.04, 0.06))
# Endoscopic palette, read off SCARED and Hamlyn frames: pale pink-white serosa and membranes, pink mucosa,
# purple-red organ, deep red muscle, pale yellow fat; vessels from dark red to violet; clotted blood.
_ENDO_PALETTE = _srgb_to_linear([(0.88, 0.68, 0.72), (0.84, 0.45, 0.50), (0.52, 0.16, 0.30), (0.66, 0.14, 0.16),
                                 (0.95, 0.88, 0.72)])
_ENDO_VESSEL_COLOURS = _srgb_to_linear([(0.45, 0.05, 0.08), (0.35, 0.08, 0.25)])
_BLOOD_COLOUR = _srgb_to_linear((0.42, 0.02, 0.03))
# Dyed and undyed suture materials: violet and undyed braided (Vicryl), blue monofilament (Prolene), black silk.
_SUTURE_COLOURS = _srgb_to_linear([(0.36, 0.20, 0.52), (0.78, 0.72, 0.60), (0.14, 0.24, 0.55), (0.07, 0.07, 0.08)])


@dataclass(frozen=True)
class Look:
    """How a scene is painted and lit; the geometry and its ground truth do not depend on it.

    Args:
        palette: linear-RGB tissue colours, and ``palette_weights`` the chance of each as one of a layer's two.
        mix_cell: size range of the colour-mixture features, as a fraction of the focal length.
        contrast: floor and span of the grain contrast (the grey detail factor's log-amplitude), which fades
            from floor + span to the floor in low-texture regions.
        fat, fat_chance: the fat patches' colour and the chance that a layer has them.
        vessels: the vessels' colours (one drawn per layer).
        vessel_trees, vessel_thickness: number of vessel trees and their trunk width (px at f = 1035).
        vessel_steps, vessel_wiggle: segments per trunk and the heading's random turn per segment (rad).
        micro_relief: normal perturbation that breaks highlights into glints (0: highlights follow the geometry).
        shininess, spec_strength: ranges of the specular lobe's exponent and of its strength's square root.
        detail_cell: size range of the grain's finest features, as a fraction of the focal length.
        vignette: range of the radial light falloff at the corners.
        exposure: range of the grey level (linear, 0..1) the auto-exposure gives the 90th percentile.
        blur_scale: factor on the optical blur's width.
        rim, haze, blood, interlace: probabilities of a black circular field stop, a smoke veil, blood pools and
            line-doubled (de-interlaced) frames.
        sutures: range of the number of suture threads in front of the tissue: thin structures with background
            on both sides, which the tissue and the instruments alone hardly ever show. (0, 0) draws nothing, so
            the looks without sutures render what they rendered before the field existed.
        instruments: range of the number of instruments a scene draws, overriding ``render_pair``'s 0 to
            ``max_instruments``; None keeps that (and the looks that leave it render what they did before).
    """

    palette: np.ndarray
    palette_weights: tuple[float, ...]
    mix_cell: tuple[float, float]
    contrast: tuple[float, float]
    fat: np.ndarray
    fat_chance: float
    vessels: np.ndarray
    vessel_trees: tuple[int, int]
    vessel_thickness: tuple[float, float]
    vessel_steps: tuple[int, int]
    vessel_wiggle: float
    micro_relief: tuple[float, float]
    shininess: tuple[float, float]
    spec_strength: tuple[float, float]
    detail_cell: tuple[float, float]
    vignette: tuple[float, float]
    exposure: tuple[float, float]
    blur_scale: float
    rim: float = 0.0
    haze: float = 0.0
    blood: float = 0.0
    interlace: float = 0.0
    sutures: tuple[int, int] = (0, 0)
    instruments: tuple[int, int] | None = None


# The look the shipped models were trained on: grain and blotches everywhere, scattered glints.
TEXTURED = Look(_TISSUE_PALETTE, (0.4, 0.25, 0.15, 0.05, 0.15), (0.1, 0.3), (0.03, 0.25), _TISSUE_PALETTE[3], 0.4,
                _VESSEL_COLOUR[None], (2, 7), (2.0, 7.0), (20, 60), 0.25, (0.2, 0.2), (40.0, 120.0), (0.0, 1.5), (0.01, 0.03), (0.15, 0.5), (0.75, 0.75), 1.0)
# Closer to real endoscopy: smooth wet tissue with large low-texture areas, dense fine vessels, highlights where the
# geometry puts them, light falloff to a dark or black rim, smoke, blood.
ENDOSCOPIC = Look(_ENDO_PALETTE, (0.35, 0.3, 0.25, 0.1, 0.0), (0.2, 0.6), (0.05, 0.2), _ENDO_PALETTE[4], 0.2,
                  _ENDO_VESSEL_COLOURS, (8, 20), (2.0, 6.0), (40, 120), 0.08, (0.0, 0.06), (8.0, 60.0), (0.7, 1.6), (0.004, 0.015),
                  (0.2, 0.7), (0.35, 0.65), 0.5, rim=0.2, haze=0.25, blood=0.2, interlace=0.1)
# The endoscopic look with suture threads crossing the view.
SUTURED = dataclasses.replace(ENDOSCOPIC, sutures=(1, 6))
# The endoscopic look with two to five instruments and up to three threads: many silhouettes and half-occlusions at
# once, where one or two instruments leave most of a view one continuous surface.
CROWDED = dataclasses.replace(ENDOSCOPIC, instruments=(2, 5), sutures=(0, 3))
LOOKS = {"textured": TEXTURED, "endoscopic": ENDOSCOPIC, "sutured": SUTURED, "crowded": CROWDED}


def _resize(image: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """Bicubic resize to (height, width); a no-op at that size already."""
    if image.shape[:2] == shape:
        return image
    return cv2.resize(image, (shape[1], shape[0]), interpolation=cv2.INTER_CUBIC)


def _smooth_noise(rng: np.random.Generator, shape: tuple[int, int], cell: float) -> np.ndarray:
    """Zero-mean, roughly unit-variance noise with features about ``cell`` px wide: a random lattice with spacing
    ``cell``, bicubic-interpolated straight onto the output (the cost follows the output size)."""
    h, w = shape
    cell = max(cell, 1.0)
    lattice = rng.standard_normal((int(h / cell) + 5, int(w / cell) + 5)).astype(np.float32)
    ox, oy = rng.uniform(1.0, 2.0, 2)  # random phase; >= 1 keeps the bicubic support inside the lattice
    to_lattice = np.array([[1.0 / cell, 0.0, ox], [0.0, 1.0 / cell, oy]])
    out = cv2.warpAffine(lattice, to_lattice, (w, h), flags=cv2.INTER_CUBIC | cv2.WARP_INVERSE_MAP,
                         borderMode=cv2.BORDER_REFLECT)
    return out * np.float32(1.6)  # bicubic smoothing shrinks the variance to about 0.4


def _fractal_noise(rng: np.random.Generator, shape: tuple[int, int], cell: float, octaves: int,
                   persistence: float = 0.5) -> np.ndarray:
    """Sum of ``octaves`` smooth noises, each half the feature size and ``persistence`` times the amplitude of the
    previous, normalised to unit variance. Coarse octaves are drawn on coarse grids (about 6 samples per feature)
    and upsampled as the finer ones are added, so the cost is about that of the finest octave."""
    acc = np.zeros((2, 2), np.float32)
    amp, norm = 1.0, 0.0
    for k in range(octaves):
        c = cell / 2 ** k
        if c < 1.5 and k > 0:  # finer than the pixels: would only alias
            break
        factor = max(1, int(c // 6))
        sub = (max(2, -(-shape[0] // factor)), max(2, -(-shape[1] // factor)))
        acc = _resize(acc, sub) + np.float32(amp) * _smooth_noise(rng, sub, c / factor)
        norm += amp * amp
        amp *= persistence
    return _resize(acc, shape) / np.float32(math.sqrt(norm))


def _smoothstep(x: np.ndarray) -> np.ndarray:
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)


def _draw(rng: np.random.Generator, bounds: tuple[float, float]) -> float:
    """Uniform in ``bounds``; a fixed value (lo == hi) takes no draw, so a look that fixes it keeps the random
    stream, and the scenes, of a look that never drew it."""
    return bounds[0] if bounds[0] == bounds[1] else float(rng.uniform(*bounds))


def _draw_index(rng: np.random.Generator, n: int) -> int:
    return 0 if n == 1 else int(rng.integers(0, n))


def _happens(rng: np.random.Generator, probability: float) -> bool:
    return probability > 0 and rng.random() < probability


def _soft_clamp(x: np.ndarray, lo: float, hi: float) -> np.ndarray:
    """x squeezed smoothly into (lo, hi): the identity well inside, softplus shoulders at both ends. Its slope is in
    (0, 1], so it never steepens a surface (the disparity step limit survives) and leaves no crease to shade."""
    width = 0.03 * (hi - lo)
    y = lo + width * np.logaddexp(0.0, (x - lo) / width)
    return hi - width * np.logaddexp(0.0, (hi - y) / width)


def _slope_limited(w_plane: np.ndarray, w_full: np.ndarray, plane_step: float, fb: float) -> np.ndarray:
    """Blend ``w_plane + s (w_full - w_plane)`` with the largest s <= 1 whose disparity never rises by more than
    MAX_DISPARITY_STEP px from one column to the next. The plane's own step ``plane_step`` (px per column) is the
    same everywhere and below the limit, so the binding column is the one where ``w_full`` rises most."""
    worst = float(np.max(np.diff(w_full, axis=1))) * fb
    if worst <= MAX_DISPARITY_STEP:
        return w_full
    s = (MAX_DISPARITY_STEP - plane_step) / (worst - plane_step)
    return w_plane + s * (w_full - w_plane)


def _wavy_distance(rng: np.random.Generator, cam: _Camera, xs: np.ndarray, ys: np.ndarray,
                   amplitude: float) -> np.ndarray:
    """Signed distance in px to a random wavy line through the view (sum of three sines of growing frequency)."""
    theta = rng.uniform(0.0, 2.0 * math.pi)
    along = -math.sin(theta) * xs + math.cos(theta) * ys
    across = math.cos(theta) * xs + math.sin(theta) * ys + rng.uniform(-0.35, 0.35) * min(cam.width, cam.height)
    for period in (0.3, 0.1, 0.03):
        across = across + amplitude * period * np.sin(along / (period * cam.focal) + rng.uniform(0, 2 * math.pi))
    return across


def _tissue_inverse_depth(rng: np.random.Generator, cam: _Camera, grid: _Grid, centre_depth: float,
                          depth_range: tuple[float, float]) -> np.ndarray:
    """Inverse depth of a smooth tissue surface on the grid: a tilted plane times a multi-scale relief with folds."""
    u = (grid.columns() - cam.cx) / cam.focal
    v = (np.arange(grid.height, dtype=np.float64) - cam.cy) / cam.focal
    # A plane n.P = k has 1/Z = (n_x u + n_y v + n_z) / k: linear in the image coordinates.
    # Tilt up to 40 degrees: steeper planes leave the depth range within a 1280 x 1024 view at f = 1035.
    tilt, azimuth = rng.uniform(0.0, 1.0) ** 1.5 * math.radians(40.0), rng.uniform(0.0, 2.0 * math.pi)
    nx, ny, nz = math.sin(tilt) * math.cos(azimuth), math.sin(tilt) * math.sin(azimuth), math.cos(tilt)
    gx = float(np.clip(nx / nz / centre_depth, -0.5 / cam.baseline, 0.5 / cam.baseline))
    w_plane = (1.0 + ny / nz * v)[:, None] / centre_depth + gx * u[None, :]

    # The relief is smooth: drawn on a 4x coarser grid. Feature sizes are angles (px = angle * focal), so a small
    # image at the same focal sees the statistics of a crop of a large one.
    step = 4
    xs, ys = grid.coarse_coords(cam, step)
    coarse = (ys.shape[0], xs.shape[1])
    cell = rng.uniform(0.25, 0.5) * cam.focal / step
    relief = 0.15 * rng.uniform(0.2, 1.0) * _fractal_noise(rng, coarse, cell, 3, 0.45)
    # Interpolated lattices have slopes that vary with the lattice phase; shading shows that as a faint grid.
    # A blur finer than the features removes it.
    relief = cv2.GaussianBlur(relief, (0, 0), max(1.0, cell / 12.0))
    for _ in range(rng.integers(0, 4)):  # folds: a crease or a ridge along a wavy line
        across = _wavy_distance(rng, cam, xs, ys, 0.1 * cam.focal)
        width = rng.uniform(0.02, 0.08) * cam.focal
        relief = relief + rng.uniform(-0.15, 0.12) * np.exp(-(across / width) ** 2).astype(np.float32)
    # OpenCV's bicubic kernel leaves a ripple in the slope with the period of the coarse grid (4 px): it would show
    # in the shading and the disparity gradient. A 2 px blur takes it out (to < 1 %).
    relief_full = cv2.GaussianBlur(_resize(relief.astype(np.float32), grid.shape), (0, 0), 2.0).astype(np.float64)
    w = _slope_limited(w_plane, w_plane * np.exp(relief_full), cam.baseline * gx, cam.fb)
    return _soft_clamp(w, 1.0 / depth_range[1], 1.0 / depth_range[0])


def _vessel_map(rng: np.random.Generator, shape: tuple[int, int], scale: float, look: Look) -> np.ndarray:
    """Branching dark curves (vessel trees) as a float32 coverage map in [0, 1]; ``scale`` is px per unit size."""
    h, w = shape
    canvas = np.zeros(shape, np.float32)
    step = max(2.0, 4.0 * scale)
    for _ in range(rng.integers(*look.vessel_trees)):
        # A stack of branches (x, y, heading, thickness, steps): the loop runs over branch segments, not pixels.
        stack = [(rng.uniform(-0.1, 1.1) * w, rng.uniform(-0.1, 1.1) * h, rng.uniform(0, 2 * math.pi),
                  rng.uniform(*look.vessel_thickness) * scale, int(rng.integers(*look.vessel_steps)))]
        strength = rng.uniform(0.35, 1.0)
        while stack:
            x, y, heading, thick, steps = stack.pop()
            pts = [(x, y)]
            for _ in range(steps):
                heading += rng.normal(0.0, look.vessel_wiggle)
                x, y = x + step * math.cos(heading), y + step * math.sin(heading)
                pts.append((x, y))
                if thick > 1.2 * scale and rng.random() < 0.06 and len(stack) < 40:
                    stack.append((x, y, heading + rng.choice((-1, 1)) * rng.uniform(0.4, 1.1), thick * 0.65,
                                  int(steps * 0.6)))
            line = np.round(np.asarray(pts) * 4).astype(np.int32)  # 2 fractional bits: sub-pixel placement
            cv2.polylines(canvas, [line], False, float(strength * min(1.0, thick)), max(1, int(round(thick))),
                          cv2.LINE_AA, shift=2)
    # Vessels lie under a scattering surface: soft edges (and band-limited, like any optical image).
    return cv2.GaussianBlur(canvas, (0, 0), max(1.0, 0.8 * scale))


def _tissue_albedo(rng: np.random.Generator, cam: _Camera, shape: tuple[int, int],
                   look: Look) -> tuple[np.ndarray, np.ndarray]:
    """Linear-RGB albedo as a colour (palette mixtures, fat patches and blood drawn 4x coarser, vessels) times a grey
    detail factor whose contrast fades to almost nothing in places."""
    f = cam.focal
    step = 4
    coarse = (-(-shape[0] // step), -(-shape[1] // step))
    idx = rng.choice(len(look.palette), size=2, replace=False, p=look.palette_weights)
    tint = rng.uniform(0.9, 1.1, 3).astype(np.float32)
    a, b = look.palette[idx[0]] * tint, look.palette[idx[1]] * tint
    mix = _smoothstep(0.5 + 0.6 * _fractal_noise(rng, coarse, rng.uniform(*look.mix_cell) * f / step, 3))
    base = a + mix[..., None] * (b - a)
    if rng.random() < look.fat_chance:  # fat: yellow patches with soft borders
        fat = _fractal_noise(rng, coarse, rng.uniform(0.08, 0.2) * f / step, 3)
        fat = _smoothstep(2.0 * (fat - rng.uniform(0.7, 1.6)))
        base += fat[..., None] * (look.fat * tint - base)
    if _happens(rng, look.blood):  # pools of blood: dark, saturated, with fairly sharp borders
        pool = _fractal_noise(rng, coarse, rng.uniform(0.1, 0.3) * f / step, 3)
        pool = _smoothstep(2.0 * (pool - rng.uniform(1.0, 2.0)))
        base += pool[..., None] * (_BLOOD_COLOUR - base)
    # Low-texture regions are where stereo fails.
    floor, span = look.contrast
    contrast = floor + span * _smoothstep(0.5 + 0.7 * _fractal_noise(rng, coarse, 0.2 * f / step, 2))
    base_contrast = _resize(np.dstack([base, contrast]).astype(np.float32), shape)
    albedo = base_contrast[..., :3]
    vessels = _vessel_map(rng, shape, f / 1035.0, look) * np.float32(rng.uniform(0.5, 0.95))
    vessel_colour = look.vessels[_draw_index(rng, len(look.vessels))]
    albedo += vessels[..., None] * (vessel_colour * tint - albedo)
    detail = _fractal_noise(rng, shape, rng.uniform(*look.detail_cell) * f, 4, 0.6)
    return albedo, np.exp(base_contrast[..., 3] * detail)


def _shading(rng: np.random.Generator, cam: _Camera, grid: _Grid, inv_depth: np.ndarray,
             light: np.ndarray, look: Look) -> np.ndarray:
    """(H, grid.width, 3): diffuse light (inverse-square falloff from the light at the endoscope tip) and the
    specular highlight seen from the left and from the right camera. Drawn 2x coarser: lighting is smooth."""
    step = 2
    z = 1.0 / inv_depth[::step, ::step]
    xs, ys = grid.coarse_coords(cam, step)
    p = np.stack(np.broadcast_arrays(xs / cam.focal * z, ys / cam.focal * z, z), axis=-1)
    n = np.cross(np.gradient(p, axis=0), np.gradient(p, axis=1))
    n /= np.linalg.norm(n, axis=-1, keepdims=True) + 1e-12
    n *= np.where(n[..., 2:3] > 0, -1.0, 1.0)  # face the camera
    to_light = light - p
    dist = np.linalg.norm(to_light, axis=-1, keepdims=True)
    to_light /= dist
    diffuse = (0.15 + 0.85 * np.clip(np.sum(n * to_light, axis=-1), 0.0, 1.0)) / (dist[..., 0] ** 2)

    # Wet tissue: micro-relief perturbs the normals, so a smooth surface still glints in small scattered spots.
    micro = _draw(rng, look.micro_relief)
    nb = n.copy()
    nb[..., 0] += micro * _fractal_noise(rng, z.shape, 5.0, 2)
    nb[..., 1] += micro * _fractal_noise(rng, z.shape, 5.0, 2)
    nb /= np.linalg.norm(nb, axis=-1, keepdims=True)
    shininess, strength = rng.uniform(*look.shininess), rng.uniform(*look.spec_strength) ** 2
    maps = [cv2.GaussianBlur(diffuse.astype(np.float32), (0, 0), 1.5)]  # the same lattice-phase ripple
    for cam_x in (0.0, cam.baseline):
        to_eye = np.array([cam_x, 0.0, 0.0]) - p
        half = to_light + to_eye / np.linalg.norm(to_eye, axis=-1, keepdims=True)
        half /= np.linalg.norm(half, axis=-1, keepdims=True)
        spec = strength * np.clip(np.sum(nb * half, axis=-1), 0.0, 1.0) ** shininess / (dist[..., 0] ** 2)
        # Softened a little and upsampled linearly: bicubic would ring around the small, steep glints.
        maps.append(cv2.GaussianBlur(spec.astype(np.float32), (0, 0), 0.7))
    size = (grid.width, grid.height)
    return np.dstack([_resize(maps[0], grid.shape)] + [cv2.resize(m, size, interpolation=cv2.INTER_LINEAR)
                                                      for m in maps[1:]])


def _flap_alpha(rng: np.random.Generator, cam: _Camera, grid: _Grid) -> np.ndarray:
    """Presence of a front tissue layer: one side of a wavy line through the view, with a soft (fuzzy) border.
    The distance to the line is smooth, so it is drawn 4x coarser; the sharp step is applied at full resolution."""
    xs, ys = grid.coarse_coords(cam, 4)
    distance = _resize(_wavy_distance(rng, cam, xs, ys, 0.12 * cam.focal).astype(np.float32), grid.shape)
    fuzz = rng.uniform(1.0, 6.0) * cam.focal / 1035.0
    return _smoothstep(0.5 + distance / np.float32(2.0 * fuzz))


def _make_tissue(rng: np.random.Generator, cam: _Camera, grid: _Grid, centre_depth: float,
                 depth_range: tuple[float, float], light: np.ndarray, look: Look,
                 over: _Tissue | None = None) -> _Tissue:
    """A tissue layer; ``over``: the layer it lies on, which makes this one a flap with a soft border that stays
    at least 3 % nearer than ``over`` everywhere (layers that cut through each other would show seams)."""
    inv_depth = _tissue_inverse_depth(rng, cam, grid, centre_depth, depth_range)
    if over is not None:
        # Both layers rise by at most MAX_DISPARITY_STEP per column and so does their maximum; the cap only lowers.
        inv_depth = np.minimum(np.maximum(inv_depth, 1.03 * over.inv_depth), 1.0 / depth_range[0])
    albedo, detail = _tissue_albedo(rng, cam, grid.shape, look)
    light_maps = _shading(rng, cam, grid, inv_depth, light, look)
    alpha = _flap_alpha(rng, cam, grid) if over is not None else None
    # Right-image column of every grid sample: x_r = x_l - f b w. Increasing along rows (slope-limited surface).
    to_grid = _RowLookup(grid.columns()[None, :] - cam.fb * inv_depth)
    colour = albedo * (detail * light_maps[..., 0])[..., None]
    return _Tissue(inv_depth, alpha, colour, np.ascontiguousarray(light_maps[..., 1]),
                   np.ascontiguousarray(light_maps[..., 2]), to_grid)


def _shaft_hit(shaft: _Shaft, cam_x: float, u: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, ...]:
    """Nearest intersection of the rays (cam_x, 0, 0) + s (u, v, 1) with the shaft: a cylinder of the given radius
    around the axis behind the tip, capped by a sphere at the tip. Returns the depth s (inf: miss), the axial
    coordinate of the hit (mm behind the tip centre) and the unit normal (..., 3)."""
    o = np.array([cam_x, 0.0, 0.0]) - shaft.tip  # ray origin relative to the tip centre
    a = shaft.axis
    oa, oo, r2 = float(o @ a), float(o @ o), shaft.radius ** 2
    dd = u * u + v * v + 1.0
    do = u * o[0] + v * o[1] + o[2]
    da = u * a[0] + v * a[1] + a[2]
    with np.errstate(invalid="ignore", divide="ignore"):
        # Cylinder: |o_perp + s d_perp|^2 = r^2, with d_perp.d_perp = dd - da^2 and d_perp.o_perp = do - da oa.
        qa = dd - da * da
        qb = do - da * oa  # half of the linear coefficient
        s_cyl = (-qb - np.sqrt(qb * qb - qa * (oo - oa * oa - r2))) / qa
        s_cyl = np.where((s_cyl > 0) & (oa + s_cyl * da >= 0), s_cyl, np.inf)  # NaN (no root) compares False
        s_sph = (-do - np.sqrt(do * do - dd * (oo - r2))) / dd
        s_sph = np.where(s_sph > 0, s_sph, np.inf)
    s = np.minimum(s_cyl, s_sph)
    s_f = np.where(np.isfinite(s), s, 0.0)
    rel = np.stack([o[0] + s_f * u, o[1] + s_f * v, o[2] + s_f], axis=-1)  # hit point relative to the tip centre
    t = oa + s_f * da
    # The normal is the offset from the nearest point of the axis (or the tip centre), whose length is the radius.
    normal = (rel - np.where(s_cyl <= s_sph, np.maximum(t, 0.0), 0.0)[..., None] * a) / shaft.radius
    return s, t, normal


def _unit_axis(phi: float, dz: float) -> np.ndarray:
    axis = np.array([math.cos(phi), math.sin(phi), dz])
    return axis / np.linalg.norm(axis)


def _visible_axis_depths(cam: _Camera, tip: np.ndarray, axis: np.ndarray, radius: float) -> np.ndarray:
    """Depths (mm) of the points of a shaft's axis from the tip up to where it first leaves the view, counting the
    shaft's thickness (the axis may be outside while its surface shows)."""
    half_u, half_v = cam.cx / cam.focal, cam.cy / cam.focal
    pts = tip + np.linspace(0.0, 6.0 * tip[2], 400)[:, None] * axis
    z = pts[:, 2]
    inside = ((z > 1.0) & (np.abs(pts[:, 0]) < 1.05 * half_u * z + 2.0 * radius)
              & (np.abs(pts[:, 1]) < 1.05 * half_v * z + 2.0 * radius))
    first_out = int(np.argmin(inside)) if not inside.all() else len(z)
    return z[:max(first_out, 1)]


def _point_in_view(rng: np.random.Generator, cam: _Camera, grid: _Grid, tissue: _Tissue,
                   spread: float) -> tuple[float, float, float]:
    """A random direction (u, v) within ``spread`` of the half field of view, and the tissue's depth there (mm)."""
    half_u, half_v = cam.cx / cam.focal, cam.cy / cam.focal
    ut, vt = rng.uniform(-spread, spread) * half_u, rng.uniform(-spread, spread) * half_v
    col = int(np.clip(round(ut * cam.focal + cam.cx) - grid.x0, 0, grid.width - 1))
    row = int(np.clip(round(vt * cam.focal + cam.cy), 0, cam.height - 1))
    return ut, vt, 1.0 / tissue.inv_depth[row, col]


def _make_shafts(rng: np.random.Generator, cam: _Camera, grid: _Grid, tissue: _Tissue,
                 depth_range: tuple[float, float], count: int) -> list[_Shaft]:
    """Rigid instruments entering from outside the view, tips in front of the tissue, nothing nearer than the
    near end of the depth range."""
    shafts = []
    for _ in range(count):
        ut, vt, tissue_z = _point_in_view(rng, cam, grid, tissue, 0.7)
        radius = rng.uniform(2.5, 5.0)
        zt = max(depth_range[0] + radius + 2.0, tissue_z * rng.uniform(0.35, 0.85))
        tip = np.array([ut * zt, vt * zt, zt])
        phi = rng.uniform(0.0, 2.0 * math.pi)
        dz = rng.uniform(-0.4, 0.15)
        # Lower the slope towards the camera until the visible part of the axis stays beyond the near limit.
        for attempt in range(8):
            if attempt == 7:
                dz = abs(dz)  # receding from the tip: nothing of the shaft is nearer than the tip itself
            axis = _unit_axis(phi, dz)
            visible_z = _visible_axis_depths(cam, tip, axis, radius)
            if visible_z.min() - radius >= depth_range[0]:
                break
            dz = dz / 2.0 + 0.05
        metal = _srgb_to_linear(rng.uniform(0.3, 0.5) * np.array([1.0, 1.0, rng.uniform(1.0, 1.08)]))
        plastic = _srgb_to_linear(np.full(3, rng.uniform(0.06, 0.2)))
        shafts.append(_Shaft(tip, axis, radius, rng.uniform(6.0, 25.0), metal, plastic, rng.uniform(60.0, 300.0),
                             float(visible_z.max())))
    return shafts


def _make_sutures(rng: np.random.Generator, cam: _Camera, grid: _Grid, tissue: _Tissue,
                  depth_range: tuple[float, float], count: int) -> list[_Shaft]:
    """Suture threads: dyed cylinders of 0.3-1.2 mm, straight, ending in the view and running out of it just in
    front of the tissue, receding from their end (so nothing of them is nearer than it); where the tissue comes
    nearer than a thread, the thread enters it. All of a thread is the plastic colour: its metal part lies behind
    the end (negative length), out of reach."""
    sutures = []
    for _ in range(count):
        ut, vt, tissue_z = _point_in_view(rng, cam, grid, tissue, 0.9)
        radius = rng.uniform(0.15, 0.6)
        zt = max(depth_range[0] + radius, rng.uniform(0.6, 0.97) * tissue_z)
        tip = np.array([ut * zt, vt * zt, zt])
        axis = _unit_axis(rng.uniform(0.0, 2.0 * math.pi), rng.uniform(0.0, 0.15))
        colour = _SUTURE_COLOURS[_draw_index(rng, len(_SUTURE_COLOURS))] * rng.uniform(0.8, 1.2)
        sutures.append(_Shaft(tip, axis, radius, -10.0, colour, colour, rng.uniform(20.0, 80.0),
                              float(_visible_axis_depths(cam, tip, axis, radius).max())))
    return sutures


def _shaft_candidates(shaft: _Shaft, cam: _Camera, cam_x: float) -> np.ndarray:
    """Pixels of a view that may see the shaft: rays every 4 px against the shaft inflated by >= 5 px, each pixel
    taking its nearest coarse ray. Lets the exact intersection run on a fraction of the image."""
    step = 4
    u = ((np.arange(0, cam.width + step, step) - cam.cx) / cam.focal)[None, :]
    v = ((np.arange(0, cam.height + step, step) - cam.cy) / cam.focal)[:, None]
    u, v = np.broadcast_arrays(u, v)
    margin = 5.0 * shaft.far_depth / cam.focal
    wide = _Shaft(shaft.tip, shaft.axis, shaft.radius + margin, 0.0, shaft.metal, shaft.plastic, 1.0,
                  shaft.far_depth)
    coarse = np.isfinite(_shaft_hit(wide, cam_x, u, v)[0])
    idx_x = np.clip(np.round(np.arange(cam.width) / step).astype(int), 0, coarse.shape[1] - 1)
    idx_y = np.clip(np.round(np.arange(cam.height) / step).astype(int), 0, coarse.shape[0] - 1)
    return coarse[idx_y[:, None], idx_x[None, :]]


def _shaft_colour(shaft: _Shaft, scene: _Scene, cam_x: float, u: np.ndarray, v: np.ndarray, s: np.ndarray,
                  t: np.ndarray, normal: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Linear colour (N, 3) and highlight (N,) of shaft hits at depth ``s`` along rays (u, v) of the camera at
    ``cam_x``, with axial coordinates ``t`` and normals ``normal``."""
    cam = scene.cam
    p = np.stack([cam_x + s * u, s * v, s], axis=-1)
    to_light = scene.light - p
    dist = np.sqrt(np.sum(to_light * to_light, axis=-1))
    to_light /= dist[:, None]
    lambert = np.clip(np.sum(normal * to_light, axis=-1), 0.0, 1.0)
    # Metal near the tip with two dark rings, plastic behind: functions of the axial coordinate, so the same in
    # both views. Their edges are softened over 2.5 times a pixel's footprint on the surface (seen from between the
    # cameras, so the same for both views): an aliased edge would be sampled differently by the two cameras.
    from_mid = p - np.array([cam.baseline / 2.0, 0.0, 0.0])
    mid_dist = np.sqrt(np.sum(from_mid * from_mid, axis=-1))
    facing = np.abs(np.sum(normal * from_mid, axis=-1)) / mid_dist
    soft = 2.5 * mid_dist / (cam.focal * np.maximum(facing, 0.15))
    metal = _smoothstep((shaft.metal_length - t) / soft + 0.5)
    ring = np.maximum(_smoothstep((0.6 - np.abs(t - 0.6 * shaft.metal_length)) / soft + 0.5),
                      _smoothstep((0.4 - np.abs(t - 0.8 * shaft.metal_length)) / soft + 0.5))
    albedo = shaft.plastic + metal[:, None] * (shaft.metal - shaft.plastic)
    colour = albedo * ((1.0 - 0.7 * ring) * (0.1 + 0.9 * lambert) / (dist * dist))[:, None]
    to_eye = np.array([cam_x, 0.0, 0.0]) - p
    half = to_light + to_eye / np.sqrt(np.sum(to_eye * to_eye, axis=-1))[:, None]
    cos_half = np.sum(normal * half, axis=-1) / np.sqrt(np.sum(half * half, axis=-1))
    spec = (0.25 + 0.75 * metal) * np.clip(cos_half, 0.0, 1.0) ** shaft.shininess / (dist * dist)
    return colour.astype(np.float32), spec.astype(np.float32)


def _tissue_view(layer: _Tissue, scene: _Scene, cam_x: float, xs: np.ndarray | None, shade: bool) -> _Hits:
    """A tissue layer seen by the left camera at its own pixels (``xs`` None), or by a camera ``cam_x`` mm to its
    right (the right camera at the baseline; a moving rig's cameras elsewhere) through columns ``xs`` (HxW, real
    values in [0, width - 1]).

    The ray of the camera at c through x_c hits the surface at the grid column x_l with x_c = x_l - f c w(x_l).
    Inverting that piecewise-linear map by linear interpolation is exact where it increases (the generator bounds
    the rise for c up to the baseline; elsewhere it is checked), and the disparity is f b w at x_l.
    Presence (alpha >= 0.5) is left to the caller, which blends the soft border.
    """
    cam, grid = scene.cam, scene.grid
    if xs is None:
        inner = slice(-grid.x0, -grid.x0 + cam.width)
        alpha = None if layer.alpha is None else layer.alpha[:, inner]
        if not shade:
            return _Hits(1.0 / layer.inv_depth[:, inner], alpha=alpha)
        return _Hits(1.0 / layer.inv_depth[:, inner], layer.colour[:, inner], layer.specular_left[:, inner], alpha)
    if cam_x == cam.baseline:
        xl = layer.to_grid(scene.grid_columns, xs)
        depth = cam.fb / (xl - xs)
    else:
        knots = grid.columns()[None, :] - cam.focal * cam_x * layer.inv_depth
        if not np.all(np.diff(knots, axis=1) > 0):
            raise ValueError(f"a camera {cam_x:g} mm from the left one sees this surface fold over itself: its "
                             "view has no closed form (another seed, or less travel)")
        xl = _RowLookup(knots)(scene.grid_columns, xs)
        depth = 1.0 / scene.column_lookup(layer.inv_depth, xl - grid.x0)
    alpha = None
    if layer.alpha is not None:
        alpha = scene.column_lookup(layer.alpha, xl - grid.x0).astype(np.float32)
    if not shade:
        return _Hits(depth, alpha=alpha)
    map_x = (xl - grid.x0).astype(np.float32)
    map_y = np.ascontiguousarray(np.broadcast_to(np.arange(cam.height, dtype=np.float32)[:, None], map_x.shape))
    # Bicubic: bilinear resampling would leave the right view systematically blurrier than the left one.
    colour = cv2.remap(layer.colour, map_x, map_y, cv2.INTER_CUBIC, borderMode=cv2.BORDER_REPLICATE)
    # Highlights move with the viewer: a camera between the two takes the nearer one's.
    highlight = layer.specular_right if cam_x > cam.baseline / 2.0 else layer.specular_left
    spec = cv2.remap(highlight, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    return _Hits(depth, colour, spec, alpha)


def _make_scene(rng: np.random.Generator, cam: _Camera, depth_range: tuple[float, float],
                max_instruments: int, look: Look, margin_px: int = 0) -> _Scene:
    """``margin_px``: grid columns added left of the image, for cameras left of the left one (a moving rig)."""
    grid = _Grid(-3 - margin_px, cam.height, cam.width + margin_px + int(math.ceil(cam.fb / depth_range[0])) + 8)
    light = np.array([cam.baseline / 2.0, -1.0, 0.0])  # the light guide sits between the lenses, slightly above
    lo, hi = math.log(max(depth_range[0] * 1.5, 30.0)), math.log(min(depth_range[1] * 0.75, 150.0))
    centre = math.exp(rng.uniform(lo, hi))
    tissues = [_make_tissue(rng, cam, grid, centre, depth_range, light, look)]
    if rng.random() < 0.45:
        tissues.append(_make_tissue(rng, cam, grid, centre * rng.uniform(0.55, 0.85), depth_range, light, look,
                                    over=tissues[0]))
    lo, hi = look.instruments if look.instruments is not None else (0, max_instruments)
    count = int(rng.integers(lo, hi + 1)) if hi > 0 else 0
    shafts = _make_shafts(rng, cam, grid, tissues[0], depth_range, count)
    if look.sutures[1] > 0:
        count = int(rng.integers(*look.sutures, endpoint=True))
        shafts += _make_sutures(rng, cam, grid, tissues[0], depth_range, count)
    columns = np.ascontiguousarray(np.broadcast_to(grid.columns()[None, :], grid.shape))
    index = np.ascontiguousarray(np.broadcast_to(np.arange(grid.width, dtype=np.float64)[None, :], grid.shape))
    return _Scene(cam, grid, light, tissues, shafts, columns, _RowLookup(index))


def _trace(scene: _Scene, cam_x: float, xs: np.ndarray, candidates: list[np.ndarray],
           shade: bool) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
    """Nearest-surface depth seen by the camera ``cam_x`` mm right of the left one through columns ``xs`` (HxW; the
    left camera itself, ``cam_x`` 0, only at its own pixels); with ``shade`` also the linear colour (the front
    flap's soft border blended over what lies behind it) and the specular highlight. ``candidates``: per shaft, the pixels whose ray may hit it."""
    queries = None if cam_x == 0.0 else xs
    back = _tissue_view(scene.tissues[0], scene, cam_x, queries, shade)
    depth = back.depth.copy()
    colour = back.colour.copy() if shade else None
    spec = back.specular.copy() if shade else None
    cam = scene.cam
    for shaft, cand in zip(scene.shafts, candidates):
        rows, cols = np.nonzero(cand)
        u, v = (xs[rows, cols] - cam.cx) / cam.focal, (rows - cam.cy) / cam.focal
        s, t, normal = _shaft_hit(shaft, cam_x, u, v)
        nearer = s < depth[rows, cols]
        r, c = rows[nearer], cols[nearer]
        depth[r, c] = s[nearer]
        if shade:  # only where the shaft is seen
            colour[r, c], spec[r, c] = _shaft_colour(shaft, scene, cam_x, u[nearer], v[nearer], s[nearer],
                                                     t[nearer], normal[nearer])
    if len(scene.tissues) > 1:
        flap = _tissue_view(scene.tissues[1], scene, cam_x, queries, shade)
        in_front = flap.depth < depth  # the flap's surface, present or not, lies in front of the solid hit
        if shade:
            # Soft border: alpha blends the flap over what it covers, while the ground truth switches at 0.5.
            a = np.where(in_front, flap.alpha, np.float32(0.0))
            colour += a[..., None] * (flap.colour - colour)
            spec += a * (flap.specular - spec)
        depth = np.where(in_front & (flap.alpha >= 0.5), flap.depth, depth)
    return depth, colour, spec


# Tone curve with a soft shoulder (near instruments and highlights saturate gradually, as on a real sensor), then
# sRGB-like gamma, as a table indexed by sqrt(radiance / 4): fine steps in the dark, where the gamma is steep.
_TONE_SIZE = 4096
_TONE_LUT = np.round(255.0 * (1.0 - np.exp(-1.4 * 4.0 * (np.arange(_TONE_SIZE) / (_TONE_SIZE - 1.0)) ** 2))
                     ** (1.0 / 2.2)).astype(np.int16)


def _finish(rng: np.random.Generator, linear: np.ndarray, spec: np.ndarray, gain: np.ndarray, finish: dict,
            clean: bool, veil: np.ndarray | None = None) -> np.ndarray:
    """Linear radiance -> 8-bit RGB: exposure and vignetting (``gain``, per pixel), highlights, a smoke ``veil``
    (already exposed), blur, tone curve and gamma, sensor noise."""
    img = linear * gain[..., None]
    if not clean:
        img += (spec * (gain * np.float32(finish["spec_gain"])))[..., None]
        if veil is not None:
            img += veil
        if finish["blur"] > 0.3:
            img = cv2.GaussianBlur(img, (0, 0), finish["blur"])
    img *= np.float32((_TONE_SIZE - 1) ** 2 / 4.0)
    np.sqrt(np.maximum(img, 0.0, out=img), out=img)  # bicubic resampling may undershoot zero
    out = np.take(_TONE_LUT, img.astype(np.int32), mode="clip")
    if clean:
        return out.astype(np.uint8)
    # Shot noise is about constant after a square-root-like gamma: one noise level in 8-bit units.
    noise = np.round(_GAUSS_LUT * np.float32(finish["noise"] * 255.0)).astype(np.int16)
    out += noise[rng.integers(0, 256, out.shape, dtype=np.uint8)]
    return np.clip(out, 0, 255, out=out).astype(np.uint8)


def render_pair(seed: int, height: int, width: int, focal_px: float = 1035.0, baseline_mm: float = 4.1, *,
                depth_range_mm: tuple[float, float] = DEPTH_RANGE_MM, max_instruments: int = 2,
                clean: bool = False, look: Look = TEXTURED) -> SyntheticPair:
    """Render the stereo pair of scene ``seed`` at ``height`` x ``width`` px with its exact ground truth.

    Same arguments, same arrays. ``clean=True`` renders the same scene without the effects that legitimately differ
    between the views (highlights, vignetting, field stop, smoke, blur, noise, interlacing): then ``right`` warped by
    ``disparity_left`` matches ``left`` on non-occluded pixels, up to texture interpolation. ``look``: how the
    scene is painted and lit (:data:`TEXTURED`, :data:`ENDOSCOPIC`); the geometry of a seed depends on it only
    through the random stream.
    """
    if height < 8 or width < 8:
        raise ValueError("render_pair needs at least 8 x 8 pixels")
    rng = np.random.default_rng(seed)
    cam = _Camera(height, width, float(focal_px), float(baseline_mm))
    scene = _make_scene(rng, cam, depth_range_mm, max_instruments, look)
    views = _render_views(scene, 0.0)
    finish, gain, veil = _camera_response(rng, cam, views.colour_left, look, clean)
    left = _finish(rng, views.colour_left, views.spec_left, gain, finish, clean, veil)
    right = _finish(rng, views.colour_right, views.spec_right, gain, finish, clean, veil)
    pair = SyntheticPair(left, right, (cam.fb / views.depth_left).astype(np.float32),
                         (cam.fb / views.depth_right).astype(np.float32), views.occluded,
                         views.depth_left.astype(np.float32), cam.focal, cam.baseline)
    return _line_doubled(pair) if not clean and _happens(rng, look.interlace) else pair


class _Views(NamedTuple):
    """What the left camera (``*_left``) and the right one see, before the camera's response: depth (mm), linear
    colour, highlight; and which left pixels the right camera does not see."""

    depth_left: np.ndarray
    colour_left: np.ndarray
    spec_left: np.ndarray
    depth_right: np.ndarray
    colour_right: np.ndarray
    spec_right: np.ndarray
    occluded: np.ndarray


def _render_views(scene: _Scene, cam_x: float) -> _Views:
    """Both views of ``scene`` with the left camera ``cam_x`` mm right of where the scene was built (0: there)
    and the right camera a baseline right of it."""
    cam = scene.cam
    height, width = cam.height, cam.width
    right_x = cam_x + cam.baseline
    xs = np.ascontiguousarray(np.broadcast_to(np.arange(width, dtype=np.float64)[None, :], (height, width)))
    cand_r = [_shaft_candidates(s, cam, right_x) for s in scene.shafts]
    depth_l, colour_l, spec_l = _trace(scene, cam_x, xs, [_shaft_candidates(s, cam, cam_x) for s in scene.shafts],
                                       True)
    depth_r, colour_r, spec_r = _trace(scene, right_x, xs, cand_r, True)

    # Occlusion: follow each left pixel's point to its right column and ask what the right camera's ray there hits.
    xr = xs - cam.fb / depth_l
    outside = (xr < 0.0) | (xr > width - 1)
    xr = np.clip(xr, 0.0, width - 1.0)
    near_col = np.rint(xr).astype(np.intp)
    rows = np.arange(height)[:, None]
    depth_seen, _, _ = _trace(scene, right_x, xr, [c[rows, near_col] for c in cand_r], False)
    occluded = outside | (depth_seen < depth_l * (1.0 - 1e-6))
    return _Views(depth_l, colour_l, spec_l, depth_r, colour_r, spec_r, occluded)  # type: ignore[arg-type]


def _camera_response(rng: np.random.Generator, cam: _Camera, colour_left: np.ndarray, look: Look,
                     clean: bool) -> tuple[dict, np.ndarray, np.ndarray | None]:
    """The camera's settings for a scene: (highlight gain, blur and noise; per-pixel gain, exposure times
    vignetting and field stop; a smoke veil or None), exposed on ``colour_left``, the left view's linear colour."""
    yy, xx = np.ogrid[0:cam.height, 0:cam.width]
    r2 = (((xx - cam.cx) ** 2 + (yy - cam.cy) ** 2) / (cam.cx ** 2 + cam.cy ** 2)).astype(np.float32)
    # Sensor noise 0.2-1 % of full scale (0.5-2.5 grey levels), log-uniform: more buries the faint texture deeper
    # than a real camera does (export/image_statistics.py shared_texture, docs/accuracy.md).
    finish = {"spec_gain": rng.uniform(0.5, 1.0), "blur": rng.uniform(0.0, 1.2) * look.blur_scale,
              "noise": float(np.exp(rng.uniform(np.log(0.002), np.log(0.01))))}
    vignette = np.float32(0.0) if clean else np.float32(_draw(rng, look.vignette))
    # One exposure for both views (auto-exposure on the left image): near tissue bright, far tissue dark.
    exposure = _draw(rng, look.exposure) / max(float(np.percentile(colour_left[::4, ::4].max(axis=-1), 90)), 1e-12)
    gain = np.float32(exposure) * (1.0 - vignette * r2)
    veil = None
    if not clean:
        if _happens(rng, look.rim):
            gain *= _field_stop(rng, cam, r2)
        if _happens(rng, look.haze):
            veil = _smoke(rng, cam) * (gain / np.float32(exposure))[..., None]
    return finish, gain, veil


def _field_stop(rng: np.random.Generator, cam: _Camera, r2: np.ndarray) -> np.ndarray:
    """The scope's circular field stop: 1 inside a circle a little smaller than the image diagonal, 0 (black)
    outside, with a soft edge of a few px. Fixed in each camera's image, so the same in both views."""
    radius = rng.uniform(0.75, 1.0)  # as a fraction of the half-diagonal, the unit of r2
    edge = rng.uniform(1.0, 6.0) / math.hypot(cam.cx, cam.cy)
    return _smoothstep((radius - np.sqrt(r2)) / np.float32(edge) + 0.5).astype(np.float32)


def _smoke(rng: np.random.Generator, cam: _Camera) -> np.ndarray:
    """A smoke veil (H, W, 3), exposed linear radiance: smooth, whitish, lit by the scope like the tissue. Drawn in
    image space and the same in both views: smoke is diffuse and near, so it carries no disparity to match."""
    f = cam.focal
    density = _smoothstep(0.5 + 0.5 * _fractal_noise(rng, (cam.height, cam.width), rng.uniform(0.2, 0.5) * f, 2))
    colour = np.array([0.85, 0.82, 0.80], np.float32) * np.float32(rng.uniform(0.05, 0.35))
    return density[..., None] * colour


def _line_doubled(pair: SyntheticPair) -> SyntheticPair:
    """Both views and their ground truth with every odd row a copy of the even row above: a de-interlaced frame
    keeps one field, as in the Hamlyn recordings."""
    def double(a: np.ndarray) -> np.ndarray:
        out = a.copy()
        out[1::2] = a[0:a.shape[0] - 1:2]
        return out
    return dataclasses.replace(pair, left=double(pair.left), right=double(pair.right),
                               disparity_left=double(pair.disparity_left),
                               disparity_right=double(pair.disparity_right),
                               occlusion_left=double(pair.occlusion_left), depth_left=double(pair.depth_left))


def disparity_colours(disparity: np.ndarray) -> np.ndarray:
    """Disparity map -> HxWx3 uint8 RGB (turbo colour map, near = red), scaled to the map's own 1-99 % range."""
    finite = disparity[np.isfinite(disparity)]
    lo, hi = (np.percentile(finite, (1, 99)) if finite.size else (0.0, 1.0))
    scaled = np.clip((disparity - lo) / max(hi - lo, 1e-6), 0.0, 1.0)
    bgr = cv2.applyColorMap((np.nan_to_num(scaled) * 255).astype(np.uint8), cv2.COLORMAP_TURBO)
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def _encode_png(image: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".png", image)
    if not ok:
        raise OSError("could not encode a PNG")
    return buf.tobytes()


def write_sample(out: Path, stem: str, pair: SyntheticPair) -> None:
    """Write one pair in the plain folder layout under ``out``: left/, right/ (RGB PNG), disparity/ and
    disparity_right/ (uint16 PNG, px x 256), occlusion/ (uint8 PNG, 255 = occluded)."""
    atomic_write(out / "left" / f"{stem}.png", _encode_png(cv2.cvtColor(pair.left, cv2.COLOR_RGB2BGR)))
    atomic_write(out / "right" / f"{stem}.png", _encode_png(cv2.cvtColor(pair.right, cv2.COLOR_RGB2BGR)))
    write_uint16_png(out / "disparity" / f"{stem}.png", pair.disparity_left)
    write_uint16_png(out / "disparity_right" / f"{stem}.png", pair.disparity_right)
    atomic_write(out / "occlusion" / f"{stem}.png", _encode_png(pair.occlusion_left.astype(np.uint8) * 255))


def preview_image(pair: SyntheticPair) -> np.ndarray:
    """left | right | colour-mapped left disparity (occluded pixels darkened), one HxWx3 uint8 RGB strip."""
    disp = disparity_colours(pair.disparity_left)
    disp[pair.occlusion_left] //= 3
    return np.concatenate([pair.left, pair.right, disp], axis=1)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m export.synthetic", description=__doc__.split("\n")[0])
    parser.add_argument("--out", type=Path, help="output folder (plain layout); may be omitted with --preview")
    parser.add_argument("--count", type=int, default=1)
    parser.add_argument("--seed", type=int, default=0, help="pair i uses seed + i")
    parser.add_argument("--height", type=int, default=1024)
    parser.add_argument("--width", type=int, default=1280)
    parser.add_argument("--focal", type=float, default=1035.0)
    parser.add_argument("--baseline", type=float, default=4.1)
    parser.add_argument("--look", choices=sorted(LOOKS), default="textured", help="how scenes are painted and lit")
    parser.add_argument("--preview", type=Path, help="also write the first pair as left | right | disparity")
    args = parser.parse_args(argv)
    if args.out is None and args.preview is None:
        parser.error("give --out, --preview or both")
    if args.out is not None:
        for sub in ("left", "right", "disparity", "disparity_right", "occlusion"):
            (args.out / sub).mkdir(parents=True, exist_ok=True)
    count = args.count if args.out is not None else 1
    digits = max(6, len(str(args.seed + count)))
    for i in range(count):
        pair = render_pair(args.seed + i, args.height, args.width, args.focal, args.baseline, look=LOOKS[args.look])
        if args.out is not None:
            write_sample(args.out, f"{args.seed + i:0{digits}d}", pair)
        if i == 0 and args.preview is not None:
            atomic_write(args.preview, _encode_png(cv2.cvtColor(preview_image(pair), cv2.COLOR_RGB2BGR)))


if __name__ == "__main__":
    main()
