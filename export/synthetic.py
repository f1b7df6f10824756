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
import math
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from rresm_infer.formats import atomic_write, write_uint16_png

DEPTH_RANGE_MM = (20.0, 200.0)
# Largest left-to-right column step of a tissue surface, in px per px: below 1 the right view never folds onto
# itself, so a row of the right image is the exact, monotone re-parameterisation of a row of the left grid.
MAX_DISPARITY_STEP = 0.85


def _gaussian_quantiles(levels: int) -> np.ndarray:
    """Standard-normal quantiles at the centres of ``levels`` equiprobable bins (inverse error function by Newton)."""
    p = (np.arange(levels, dtype=np.float64) + 0.5) / levels
    y = 2.0 * p - 1.0
    x = np.zeros_like(y)
    for _ in range(60):  # erf(x) = y; converges in a handful of steps, 60 is a safe bound on 256 values
        err = np.array([math.erf(v) for v in x]) - y
        x -= err / (2.0 / math.sqrt(math.pi) * np.exp(-x * x))
    return (math.sqrt(2.0) * x).astype(np.float32)


# Sensor noise from one random byte a pixel through this table: several times faster than numpy's normal sampler
# and indistinguishable from Gaussian at 8-bit output.
_GAUSS_LUT = _gaussian_quantiles(256)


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


@dataclass(frozen=True)
class _Grid:
    """The left-view sampling grid of the tissue layers: column ``j`` is left-image column ``x0 + j``."""

    x0: int
    width: int

    def columns(self) -> np.ndarray:
        return np.arange(self.x0, self.x0 + self.width, dtype=np.float64)


@dataclass
class _Tissue:
    inv_depth: np.ndarray  # (H, grid.width) float64, 1/mm
    alpha: np.ndarray | None  # (H, grid.width) float32 presence, present where >= 0.5; None: present everywhere
    colour: np.ndarray  # (H, grid.width, 3) float32 linear RGB, albedo times diffuse light
    specular: tuple[np.ndarray, np.ndarray]  # (H, grid.width) float32 highlight seen from the left / right camera


@dataclass(frozen=True)
class _Shaft:
    tip: np.ndarray  # centre of the hemispherical tip, mm, left camera frame
    axis: np.ndarray  # unit vector from the tip along the shaft, away from the tip
    radius: float
    metal_length: float  # mm of bright metal behind the tip; the rest of the shaft is dark plastic
    metal: np.ndarray  # linear RGB
    plastic: np.ndarray
    shininess: float
    far_depth: float  # largest depth of the visible part of the axis, mm (for the coarse culling margin)


@dataclass
class _Hits:
    """What one view's rays hit on one surface: ``depth`` (inf: missed), colour and highlight where shaded, and for
    a layer with a soft border its ``alpha`` (the layer counts as hit where alpha >= 0.5)."""

    depth: np.ndarray
    colour: np.ndarray | None = None
    specular: np.ndarray | None = None
    alpha: np.ndarray | None = None


def _srgb_to_linear(rgb: tuple[float, float, float]) -> np.ndarray:
    return np.asarray(rgb, dtype=np.float32) ** 2.2


# Tissue colours (sRGB): pink mucosa, pale pink, dark red, fat yellow, liver brown-red; vessels are darker red.
_TISSUE_PALETTE = np.stack(
    [_srgb_to_linear(c) for c in ((0.82, 0.40, 0.36), (0.92, 0.60, 0.55), (0.62, 0.18, 0.16), (0.93, 0.80, 0.48),
                                  (0.55, 0.20, 0.14))]
)
_VESSEL_COLOUR = _srgb_to_linear((0.40, 0.04, 0.06))


def _interp_rows(knots_x: np.ndarray, knots_v: np.ndarray, queries: np.ndarray) -> np.ndarray:
    """Row-wise piecewise-linear interpolation: row r of ``queries`` looked up in (knots_x[r], knots_v[r]).

    ``knots_x`` must increase along each row and span each row's queries. All rows go through one ``np.interp`` call:
    offsetting row r by r * stride makes the concatenated knots globally increasing.
    """
    h = knots_x.shape[0]
    lo = min(float(knots_x.min()), float(queries.min()))
    stride = max(float(knots_x.max()), float(queries.max())) - lo + 16.0
    offset = (np.arange(h, dtype=np.float64) * stride)[:, None]
    values = np.broadcast_to(knots_v, knots_x.shape)
    out = np.interp((queries + offset).ravel(), (knots_x + offset).ravel(), values.ravel())
    return out.reshape(queries.shape)


def _smooth_noise(rng: np.random.Generator, shape: tuple[int, int], cell: float) -> np.ndarray:
    """Zero-mean, roughly unit-variance noise with features about ``cell`` px wide: a random lattice with spacing
    ``cell``, bicubic-interpolated straight onto the output (cost follows the output size, not the lattice's)."""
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
    """Sum of ``octaves`` smooth noises, each half the feature size and ``persistence`` times the amplitude."""
    out = np.zeros(shape, np.float32)
    amp, norm = 1.0, 0.0
    for k in range(octaves):
        c = cell / 2 ** k
        if c < 1.5:  # finer than the pixels: would only alias
            break
        out += np.float32(amp) * _smooth_noise(rng, shape, c)
        norm += amp * amp
        amp *= persistence
    return out / np.float32(math.sqrt(max(norm, 1e-12)))


def _smoothstep(x: np.ndarray) -> np.ndarray:
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)


def _slope_limited(w_plane: np.ndarray, w_full: np.ndarray, fb: float) -> np.ndarray:
    """Blend ``w_plane + s (w_full - w_plane)`` with the largest s <= 1 whose disparity never rises faster than
    MAX_DISPARITY_STEP px per column (the plane alone must already satisfy it)."""
    step_p = fb * np.diff(w_plane, axis=1)
    step_r = fb * np.diff(w_full - w_plane, axis=1)
    rising = step_r > 1e-12
    s = 1.0
    if rising.any():
        s = min(1.0, float(np.min((MAX_DISPARITY_STEP - step_p[rising]) / step_r[rising])))
    return w_plane + max(s, 0.0) * (w_full - w_plane)


def _tissue_inverse_depth(rng: np.random.Generator, cam: _Camera, grid: _Grid, centre_depth: float,
                          depth_range: tuple[float, float]) -> np.ndarray:
    """Inverse depth of a smooth tissue surface on the grid: a tilted plane times a multi-scale relief with folds."""
    h = cam.height
    u = (grid.columns() - cam.cx) / cam.focal
    v = (np.arange(h, dtype=np.float64) - cam.cy) / cam.focal
    # A plane n.P = k has 1/Z = (n_x u + n_y v + n_z) / k: linear in the image coordinates.
    tilt, azimuth = rng.uniform(0.0, 1.0) ** 1.5 * math.radians(65.0), rng.uniform(0.0, 2.0 * math.pi)
    nx, ny, nz = math.sin(tilt) * math.cos(azimuth), math.sin(tilt) * math.sin(azimuth), math.cos(tilt)
    gx = float(np.clip(nx / nz / centre_depth, -0.5 / cam.baseline, 0.5 / cam.baseline))
    w_plane = (1.0 + ny / nz * v)[:, None] / centre_depth + gx * u[None, :]

    # Relief in physical-ish units: feature sizes are angles (px = angle * focal), so a small image at the same
    # focal sees the same statistics as a crop of a large one.
    shape = (h, grid.width)
    relief = 0.25 * rng.uniform(0.2, 1.0) * _fractal_noise(rng, shape, rng.uniform(0.25, 0.5) * cam.focal, 3, 0.45)
    for _ in range(rng.integers(0, 4)):  # folds: a crease or ridge along a wavy line
        theta = rng.uniform(0.0, math.pi)
        xs = (grid.columns() - cam.cx)[None, :]
        ys = (np.arange(h) - cam.cy)[:, None]
        along = -math.sin(theta) * xs + math.cos(theta) * ys
        across = math.cos(theta) * xs + math.sin(theta) * ys - rng.uniform(-0.4, 0.4) * cam.width
        across = across + 0.03 * cam.focal * np.sin(along / (rng.uniform(0.08, 0.25) * cam.focal)
                                                   + rng.uniform(0, 2 * math.pi))
        width = rng.uniform(0.02, 0.08) * cam.focal
        relief = relief + rng.uniform(-0.25, 0.2) * np.exp(-(across / width) ** 2).astype(np.float32)
    w_full = w_plane * np.exp(relief.astype(np.float64))
    w = _slope_limited(w_plane, w_full, cam.fb)
    return np.clip(w, 1.0 / depth_range[1], 1.0 / depth_range[0])


def _vessel_map(rng: np.random.Generator, shape: tuple[int, int], scale: float) -> np.ndarray:
    """Branching dark curves (vessel trees) as a float32 coverage map in [0, 1]; ``scale`` is px per unit size."""
    h, w = shape
    canvas = np.zeros(shape, np.float32)
    for _ in range(rng.integers(2, 7)):
        # Each branch: (x, y, heading, thickness, remaining steps); a loop over branches, not pixels.
        stack = [(rng.uniform(-0.1, 1.1) * w, rng.uniform(-0.1, 1.1) * h, rng.uniform(0, 2 * math.pi),
                  rng.uniform(1.5, 5.0) * scale, int(rng.integers(20, 60)))]
        strength = rng.uniform(0.35, 1.0)
        while stack:
            x, y, heading, thick, steps = stack.pop()
            pts = [(x, y)]
            step = max(2.0, 4.0 * scale)
            for _ in range(steps):
                heading += rng.normal(0.0, 0.25)
                x, y = x + step * math.cos(heading), y + step * math.sin(heading)
                pts.append((x, y))
                if thick > 1.2 * scale and rng.random() < 0.06 and len(stack) < 40:
                    stack.append((x, y, heading + rng.choice((-1, 1)) * rng.uniform(0.4, 1.1), thick * 0.65,
                                  int(steps * 0.6)))
            line = np.round(np.asarray(pts) * 4).astype(np.int32)  # 2 fractional bits: sub-pixel placement
            cv2.polylines(canvas, [line], False, float(strength * min(1.0, thick)), max(1, int(round(thick))),
                          cv2.LINE_AA, shift=2)
            thick *= 0.8
    return cv2.GaussianBlur(canvas, (0, 0), max(0.6, 0.5 * scale))


def _tissue_albedo(rng: np.random.Generator, cam: _Camera, shape: tuple[int, int]) -> np.ndarray:
    """Linear-RGB albedo: palette mixtures, fat patches, multi-scale detail with low-contrast areas, vessels."""
    f = cam.focal
    idx = rng.choice(len(_TISSUE_PALETTE), size=2, replace=False, p=(0.4, 0.25, 0.15, 0.05, 0.15))
    tint = rng.uniform(0.9, 1.1, 3).astype(np.float32)
    a, b = _TISSUE_PALETTE[idx[0]] * tint, _TISSUE_PALETTE[idx[1]] * tint
    mix = _smoothstep(0.5 + 0.6 * _fractal_noise(rng, shape, rng.uniform(0.1, 0.3) * f, 3))
    albedo = a[None, None, :] + mix[..., None] * (b - a)[None, None, :]
    if rng.random() < 0.4:  # fat: yellow patches with soft borders
        fat = _smoothstep(2.0 * (_fractal_noise(rng, shape, rng.uniform(0.08, 0.2) * f, 3) - rng.uniform(0.3, 1.2)))
        albedo += fat[..., None] * (_TISSUE_PALETTE[3] * tint - albedo)
    # Detail texture whose contrast fades to almost nothing in places: low-texture regions are where stereo fails.
    contrast = 0.03 + 0.25 * _smoothstep(0.5 + 0.7 * _fractal_noise(rng, shape, 0.2 * f, 2))
    detail = _fractal_noise(rng, shape, rng.uniform(0.01, 0.03) * f, 4, 0.6)
    albedo *= np.exp(contrast * detail)[..., None]
    vessels = _vessel_map(rng, shape, f / 1035.0) * np.float32(rng.uniform(0.5, 0.95))
    albedo += vessels[..., None] * (_VESSEL_COLOUR * tint - albedo)
    return np.clip(albedo, 0.0, 1.0).astype(np.float32)


def _shading(rng: np.random.Generator, cam: _Camera, grid: _Grid, inv_depth: np.ndarray,
             light: np.ndarray) -> tuple[np.ndarray, tuple[np.ndarray, np.ndarray]]:
    """Diffuse light (inverse-square falloff from the light at the endoscope tip) and the specular highlight seen
    from each camera, computed on a 4x coarser grid (lighting is smooth) and upsampled to the tissue grid."""
    k = 4
    h, w = inv_depth.shape
    z = 1.0 / inv_depth[::k, ::k]
    u = ((grid.columns()[::k] - cam.cx) / cam.focal)[None, :]
    v = ((np.arange(h)[::k] - cam.cy) / cam.focal)[:, None]
    p = np.stack(np.broadcast_arrays(u * z, v * z, z), axis=-1)
    du, dv = np.gradient(p, axis=1), np.gradient(p, axis=0)
    n = np.cross(dv, du)
    n /= np.linalg.norm(n, axis=-1, keepdims=True) + 1e-12
    n *= np.where(n[..., 2:3] > 0, -1.0, 1.0)  # face the camera
    to_light = light - p
    dist = np.linalg.norm(to_light, axis=-1, keepdims=True)
    to_light /= dist
    diffuse = (0.15 + 0.85 * np.clip(np.sum(n * to_light, axis=-1), 0.0, 1.0)) / (dist[..., 0] ** 2)

    # Wet tissue: micro-relief perturbs the normals, so a smooth surface still glints in small scattered spots.
    bump = 0.35 * np.stack([_fractal_noise(rng, z.shape, 6.0, 2), _fractal_noise(rng, z.shape, 6.0, 2)], axis=-1)
    nb = n.copy()
    nb[..., :2] += bump
    nb /= np.linalg.norm(nb, axis=-1, keepdims=True)
    shininess, strength = rng.uniform(40.0, 120.0), rng.uniform(0.0, 1.5) ** 2
    speculars = []
    for cam_x in (0.0, cam.baseline):
        to_eye = np.array([cam_x, 0.0, 0.0]) - p
        half = to_light + to_eye / np.linalg.norm(to_eye, axis=-1, keepdims=True)
        half /= np.linalg.norm(half, axis=-1, keepdims=True)
        spec = strength * np.clip(np.sum(nb * half, axis=-1), 0.0, 1.0) ** shininess
        speculars.append(cv2.resize(spec.astype(np.float32), (w, h), interpolation=cv2.INTER_LINEAR))
    diffuse_full = cv2.resize(diffuse.astype(np.float32), (w, h), interpolation=cv2.INTER_LINEAR)
    return diffuse_full, (speculars[0], speculars[1])


def _flap_alpha(rng: np.random.Generator, cam: _Camera, grid: _Grid) -> np.ndarray:
    """Presence of a front tissue layer: one side of a wavy line through the view, with a soft (fuzzy) border."""
    theta = rng.uniform(0.0, 2.0 * math.pi)
    xs = (grid.columns() - cam.cx)[None, :]
    ys = (np.arange(cam.height) - cam.cy)[:, None]
    along = -math.sin(theta) * xs + math.cos(theta) * ys
    across = math.cos(theta) * xs + math.sin(theta) * ys + rng.uniform(-0.3, 0.3) * min(cam.width, cam.height)
    wobble = np.zeros_like(along)
    for period in (0.3, 0.1, 0.03):
        wobble += period * 0.12 * cam.focal * np.sin(along / (period * cam.focal) + rng.uniform(0, 2 * math.pi))
    fuzz = rng.uniform(1.0, 6.0) * cam.focal / 1035.0
    return _smoothstep(0.5 + (across + wobble) / (2.0 * fuzz)).astype(np.float32)


def _make_tissue(rng: np.random.Generator, cam: _Camera, grid: _Grid, centre_depth: float,
                 depth_range: tuple[float, float], light: np.ndarray, with_alpha: bool) -> _Tissue:
    inv_depth = _tissue_inverse_depth(rng, cam, grid, centre_depth, depth_range)
    albedo = _tissue_albedo(rng, cam, (cam.height, grid.width))
    diffuse, specular = _shading(rng, cam, grid, inv_depth, light)
    alpha = _flap_alpha(rng, cam, grid) if with_alpha else None
    return _Tissue(inv_depth, alpha, albedo * diffuse[..., None], specular)


def _shaft_hit(shaft: _Shaft, cam_x: float, u: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, ...]:
    """Nearest intersection of the rays (cam_x, 0, 0) + s (u, v, 1) with the shaft: a cylinder of the given radius
    around the axis behind the tip, capped by a sphere at the tip. Returns depth (inf: miss), axial coordinate of
    the hit (mm behind the tip centre) and the unit normal components."""
    o = np.array([cam_x, 0.0, 0.0]) - shaft.tip
    a = shaft.axis
    d = np.stack(np.broadcast_arrays(u, v, np.ones_like(u)), axis=-1)
    da = d @ a
    oa = float(o @ a)
    d_perp = d - da[..., None] * a
    o_perp = o - oa * a
    qa = np.sum(d_perp * d_perp, axis=-1)
    qb = 2.0 * (d_perp @ o_perp)
    qc = float(o_perp @ o_perp) - shaft.radius ** 2
    disc = qb * qb - 4.0 * qa * qc
    with np.errstate(invalid="ignore", divide="ignore"):
        s_cyl = (-qb - np.sqrt(disc)) / (2.0 * qa)
    t_cyl = oa + s_cyl * da
    s_cyl = np.where((disc >= 0) & (s_cyl > 0) & (t_cyl >= 0), s_cyl, np.inf)
    sa = np.sum(d * d, axis=-1)
    sb = 2.0 * (d @ o)
    sc = float(o @ o) - shaft.radius ** 2
    sdisc = sb * sb - 4.0 * sa * sc
    with np.errstate(invalid="ignore"):
        s_sph = (-sb - np.sqrt(sdisc)) / (2.0 * sa)
    s_sph = np.where((sdisc >= 0) & (s_sph > 0), s_sph, np.inf)
    s = np.minimum(s_cyl, s_sph)
    hit = np.isfinite(s)
    s_f = np.where(hit, s, 0.0)
    rel = o + s_f[..., None] * d  # hit point relative to the tip centre
    t = rel @ a
    on_cyl = s_cyl <= s_sph
    normal = rel - np.where(on_cyl, np.maximum(t, 0.0), 0.0)[..., None] * a
    normal /= np.linalg.norm(normal, axis=-1, keepdims=True) + 1e-12
    return s, t, normal


def _make_shafts(rng: np.random.Generator, cam: _Camera, grid: _Grid, tissue: _Tissue,
                 depth_range: tuple[float, float], count: int) -> list[_Shaft]:
    """Rigid instruments entering from outside the view, tips in front of the tissue."""
    half_u, half_v = cam.cx / cam.focal, cam.cy / cam.focal
    shafts = []
    for _ in range(count):
        ut, vt = rng.uniform(-0.7, 0.7) * half_u, rng.uniform(-0.7, 0.7) * half_v
        col = int(np.clip(round(ut * cam.focal + cam.cx) - grid.x0, 0, grid.width - 1))
        row = int(np.clip(round(vt * cam.focal + cam.cy), 0, cam.height - 1))
        radius = rng.uniform(2.5, 5.0)
        tissue_z = 1.0 / tissue.inv_depth[row, col]
        zt = max(depth_range[0] + radius + 2.0, tissue_z * rng.uniform(0.35, 0.85))
        tip = np.array([ut * zt, vt * zt, zt])
        phi = rng.uniform(0.0, 2.0 * math.pi)
        dz = rng.uniform(-0.4, 0.15)
        # Lower the slope towards the camera until the visible part of the axis stays beyond the near limit.
        for attempt in range(8):
            if attempt == 7:
                dz = abs(dz)  # receding from the tip: nothing of the shaft is nearer than the tip itself
            axis = np.array([math.cos(phi), math.sin(phi), dz])
            axis /= np.linalg.norm(axis)
            pts = tip + np.linspace(0.0, 6.0 * zt, 400)[:, None] * axis
            z = pts[:, 2]
            # In view, counting the shaft's thickness (the axis may be outside while its surface shows).
            inside = ((z > 1.0) & (np.abs(pts[:, 0]) < 1.05 * half_u * z + 2.0 * radius)
                      & (np.abs(pts[:, 1]) < 1.05 * half_v * z + 2.0 * radius))
            first_out = int(np.argmin(inside)) if not inside.all() else len(z)
            visible_z = z[:max(first_out, 1)]
            if visible_z.min() - radius >= depth_range[0]:
                break
            dz = dz / 2.0 + 0.05
        metal = _srgb_to_linear(tuple(rng.uniform(0.3, 0.5) * np.array([1.0, 1.0, rng.uniform(1.0, 1.08)])))
        plastic = _srgb_to_linear(tuple(np.full(3, rng.uniform(0.06, 0.2))))
        shafts.append(_Shaft(tip, axis, radius, rng.uniform(6.0, 25.0), metal, plastic, rng.uniform(60.0, 300.0),
                             float(visible_z.max())))
    return shafts


def _shaft_candidates(shaft: _Shaft, cam: _Camera, cam_x: float) -> np.ndarray:
    """Pixels of a view that may see the shaft: rays every 4 px against a shaft inflated by >= 4 px, upsampled.
    Lets the exact intersection run on a fraction of the image."""
    step = 4
    xs = np.arange(0, cam.width + step, step, dtype=np.float64)
    ys = np.arange(0, cam.height + step, step, dtype=np.float64)
    u = ((xs - cam.cx) / cam.focal)[None, :]
    v = ((ys - cam.cy) / cam.focal)[:, None]
    u, v = np.broadcast_arrays(u, v)
    margin = 5.0 * shaft.far_depth / cam.focal
    wide = _Shaft(shaft.tip, shaft.axis, shaft.radius + margin, 0.0, shaft.metal, shaft.plastic, 1.0,
                  shaft.far_depth)
    coarse = np.isfinite(_shaft_hit(wide, cam_x, u, v)[0]).astype(np.uint8)
    # Nearest coarse sample of pixel x is round(x / step): repeat each sample over its neighbourhood.
    idx_x = np.clip(np.round(np.arange(cam.width) / step).astype(int), 0, coarse.shape[1] - 1)
    idx_y = np.clip(np.round(np.arange(cam.height) / step).astype(int), 0, coarse.shape[0] - 1)
    return coarse[idx_y[:, None], idx_x[None, :]].astype(bool)


def _shaft_view(shaft: _Shaft, cam: _Camera, cam_x: float, xs: np.ndarray, candidates: np.ndarray,
                light: np.ndarray, shade: bool) -> _Hits:
    """Depth (and, with ``shade``, colour and highlight) of the shaft for the rays through columns ``xs`` (HxW,
    any real values) on each row, evaluated only at ``candidates``."""
    depth = np.full(xs.shape, np.inf)
    rows, cols = np.nonzero(candidates)
    if rows.size == 0:
        return _Hits(depth, np.zeros(xs.shape + (3,), np.float32) if shade else None,
                     np.zeros(xs.shape, np.float32) if shade else None)
    u = (xs[rows, cols] - cam.cx) / cam.focal
    v = (rows - cam.cy) / cam.focal
    s, t, normal = _shaft_hit(shaft, cam_x, u, v)
    depth[rows, cols] = s
    if not shade:
        return _Hits(depth)
    hit = np.isfinite(s)
    p = np.stack([cam_x + s * u, s * v, s], axis=-1)
    p[~hit] = shaft.tip
    to_light = light - p
    dist = np.linalg.norm(to_light, axis=-1, keepdims=True)
    to_light /= dist
    lambert = np.clip(np.sum(normal * to_light, axis=-1), 0.0, 1.0)
    # Metal near the tip, with two dark rings; plastic behind. Functions of the axial coordinate: same in both views.
    is_metal = t < shaft.metal_length
    ring = (np.abs(t - 0.6 * shaft.metal_length) < 0.6) | (np.abs(t - 0.8 * shaft.metal_length) < 0.4)
    albedo = np.where(is_metal[:, None], shaft.metal, shaft.plastic) * np.where(ring, 0.3, 1.0)[:, None]
    colour = albedo * ((0.1 + 0.9 * lambert) / dist[:, 0] ** 2)[:, None]
    to_eye = np.array([cam_x, 0.0, 0.0]) - p
    half = to_light + to_eye / np.linalg.norm(to_eye, axis=-1, keepdims=True)
    half /= np.linalg.norm(half, axis=-1, keepdims=True)
    spec = np.where(is_metal, 1.0, 0.25) * np.clip(np.sum(normal * half, axis=-1), 0, 1) ** shaft.shininess
    colour_img = np.zeros(xs.shape + (3,), np.float32)
    spec_img = np.zeros(xs.shape, np.float32)
    colour_img[rows, cols] = colour
    spec_img[rows, cols] = spec
    return _Hits(depth, colour_img, spec_img)


def _tissue_view(layer: _Tissue, cam: _Camera, grid: _Grid, cam_x: float, xs: np.ndarray, shade: bool) -> _Hits:
    """Surface depth (and colour) of a tissue layer seen through columns ``xs`` (HxW) of the camera at ``cam_x``,
    with the layer's alpha there (presence is alpha >= 0.5; the caller applies it).

    The left-grid column hit by the ray is found by inverting x_view = x_l - f cam_x w(x_l) row by row: exact for
    the piecewise-linear surface, since the inverse of a monotone piecewise-linear map is piecewise linear.
    """
    cols = grid.columns()[None, :]
    knots = cols - cam.focal * cam_x * layer.inv_depth
    if cam_x == 0.0:
        xl = xs
    else:
        xl = _interp_rows(knots, np.broadcast_to(cols, knots.shape), xs)
    # Depth from the ray geometry: the hit lies where the view column and the grid column differ by its disparity.
    if cam_x == 0.0:
        w = _interp_rows(np.broadcast_to(cols, knots.shape), layer.inv_depth, xs)
    else:
        w = (xl - xs) / (cam.focal * cam_x)
    depth = 1.0 / w
    alpha = None
    if layer.alpha is not None:
        alpha = _interp_rows(np.broadcast_to(cols, knots.shape), layer.alpha, xl).astype(np.float32)
    if not shade:
        return _Hits(depth, alpha=alpha)
    map_x = (xl - grid.x0).astype(np.float32)
    map_y = np.broadcast_to(np.arange(cam.height, dtype=np.float32)[:, None], map_x.shape).copy()
    colour = cv2.remap(layer.colour, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    view = 0 if cam_x == 0.0 else 1
    spec = cv2.remap(layer.specular[view], map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    return _Hits(depth, colour, spec, alpha)


@dataclass
class _Scene:
    cam: _Camera
    grid: _Grid
    light: np.ndarray
    tissues: list[_Tissue]  # [background, optional front flap]
    shafts: list[_Shaft]


def _make_scene(rng: np.random.Generator, cam: _Camera, depth_range: tuple[float, float],
                max_instruments: int) -> _Scene:
    grid = _Grid(-3, cam.width + int(math.ceil(cam.fb / depth_range[0])) + 8)
    light = np.array([cam.baseline / 2.0, -1.0, 0.0])  # the light guide sits between the lenses, slightly above
    lo, hi = math.log(max(depth_range[0] * 1.5, 30.0)), math.log(min(depth_range[1] * 0.75, 150.0))
    centre = math.exp(rng.uniform(lo, hi))
    tissues = [_make_tissue(rng, cam, grid, centre, depth_range, light, with_alpha=False)]
    if rng.random() < 0.45:
        tissues.append(_make_tissue(rng, cam, grid, centre * rng.uniform(0.55, 0.85), depth_range, light,
                                    with_alpha=True))
    count = int(rng.choice(np.arange(max_instruments + 1))) if max_instruments > 0 else 0
    return _Scene(cam, grid, light, tissues, _make_shafts(rng, cam, grid, tissues[0], depth_range, count))


def _trace(scene: _Scene, cam_x: float, xs: np.ndarray, shade: bool,
           shaft_candidates: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
    """Nearest-surface depth of the view at ``cam_x`` through columns ``xs`` (HxW); with ``shade`` also its linear
    colour (the front flap's soft border blended over what lies behind it) and specular highlight."""
    tissue_hits = [_tissue_view(t, scene.cam, scene.grid, cam_x, xs, shade) for t in scene.tissues]
    shaft_hits = [_shaft_view(s, scene.cam, cam_x, xs, c, scene.light, shade)
                  for s, c in zip(scene.shafts, shaft_candidates)]
    solid = [tissue_hits[0]] + shaft_hits  # everything but the flap, whose border is translucent
    solid_depth = np.stack([h.depth for h in solid])
    nearest = np.argmin(solid_depth, axis=0)
    depth = np.take_along_axis(solid_depth, nearest[None], 0)[0]
    flap = tissue_hits[1] if len(tissue_hits) > 1 else None
    flap_front = None
    if flap is not None:
        flap_front = flap.depth < depth  # the flap's surface, present or not, lies in front of the solid hit
        depth = np.where(flap_front & (flap.alpha >= 0.5), flap.depth, depth)
    if not shade:
        return depth, None, None
    colour = np.take_along_axis(np.stack([h.colour for h in solid]), nearest[None, ..., None], 0)[0]
    spec = np.take_along_axis(np.stack([h.specular for h in solid]), nearest[None], 0)[0]
    if flap is not None:
        # Soft border: the flap's alpha blends it over what it covers, while the ground truth switches at 0.5.
        a = np.where(flap_front, flap.alpha, 0.0).astype(np.float32)
        colour = colour + a[..., None] * (flap.colour - colour)
        spec = spec + a * (flap.specular - spec)
    return depth, colour, spec


def _finish(rng: np.random.Generator, linear: np.ndarray, spec: np.ndarray, exposure: float, look: dict,
            clean: bool) -> np.ndarray:
    """Linear radiance -> 8-bit sRGB: exposure, highlights, vignetting, blur, sensor noise, gamma."""
    img = linear * np.float32(exposure)
    if not clean:
        img = img + spec[..., None] * np.float32(look["spec_gain"])
        img = img * look["vignette"][..., None]
        if look["blur"] > 0.3:
            img = cv2.GaussianBlur(img, (0, 0), look["blur"])
    # Soft shoulder instead of a hard clip: near instruments and highlights saturate gradually, as on a real sensor.
    img = (1.0 - np.exp(np.float32(-1.4) * np.maximum(img, 0.0))) ** np.float32(1.0 / 2.2)
    if not clean:
        noise = _GAUSS_LUT[rng.integers(0, 256, img.shape, dtype=np.uint8)]
        img = img + noise * np.float32(look["noise"]) * (0.5 + np.sqrt(img))
    return np.clip(img * 255.0 + 0.5, 0, 255).astype(np.uint8)


def render_pair(seed: int, height: int, width: int, focal_px: float = 1035.0, baseline_mm: float = 4.1, *,
                depth_range_mm: tuple[float, float] = DEPTH_RANGE_MM, max_instruments: int = 2,
                clean: bool = False) -> SyntheticPair:
    """Render the stereo pair of scene ``seed`` at ``height`` x ``width`` px with its exact ground truth.

    Same arguments, same arrays. ``clean=True`` renders the same scene without the effects that legitimately differ
    between the views (highlights, vignetting, blur, noise): then ``right`` warped by ``disparity_left`` matches
    ``left`` on non-occluded pixels, up to texture interpolation.
    """
    if height < 8 or width < 8:
        raise ValueError("render_pair needs at least 8 x 8 pixels")
    rng = np.random.default_rng(seed)
    cam = _Camera(height, width, float(focal_px), float(baseline_mm))
    scene = _make_scene(rng, cam, depth_range_mm, max_instruments)
    xs = np.broadcast_to(np.arange(width, dtype=np.float64)[None, :], (height, width))

    cand_l = [_shaft_candidates(s, cam, 0.0) for s in scene.shafts]
    cand_r = [_shaft_candidates(s, cam, cam.baseline) for s in scene.shafts]
    depth_l, colour_l, spec_l = _trace(scene, 0.0, xs, True, cand_l)
    depth_r, colour_r, spec_r = _trace(scene, cam.baseline, xs, True, cand_r)
    disp_l = cam.fb / depth_l
    disp_r = cam.fb / depth_r

    # Occlusion: follow each left pixel's point to its continuous right column and ask what the right ray hits.
    xr = xs - disp_l
    outside = (xr < 0.0) | (xr > width - 1)
    xr_in = np.clip(xr, 0.0, width - 1.0)
    near_col = np.clip(np.round(xr_in).astype(int), 0, width - 1)
    rows = np.arange(height)[:, None]
    cand_q = [c[rows, near_col] for c in cand_r]
    depth_seen, _, _ = _trace(scene, cam.baseline, xr_in, False, cand_q)
    occluded = outside | (depth_seen < depth_l * (1.0 - 1e-6))

    yy, xx = np.mgrid[0:height, 0:width].astype(np.float32)
    r2 = ((xx - cam.cx) ** 2 + (yy - cam.cy) ** 2) / (cam.cx ** 2 + cam.cy ** 2)
    look = {
        "spec_gain": rng.uniform(0.5, 1.0),
        "vignette": (1.0 - rng.uniform(0.15, 0.5) * r2).astype(np.float32),
        "blur": rng.uniform(0.0, 1.2),
        "noise": rng.uniform(0.003, 0.02),
    }
    # One exposure for both views (auto-exposure on the left image): bright near tissue, dark far tissue.
    exposure = 0.75 / max(float(np.percentile(colour_l[::4, ::4].max(axis=-1), 90)), 1e-12)
    left = _finish(rng, colour_l, spec_l, exposure, look, clean)
    right = _finish(rng, colour_r, spec_r, exposure, look, clean)
    return SyntheticPair(left, right, disp_l.astype(np.float32), disp_r.astype(np.float32), occluded,
                         depth_l.astype(np.float32), cam.focal, cam.baseline)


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
        pair = render_pair(args.seed + i, args.height, args.width, args.focal, args.baseline)
        if args.out is not None:
            write_sample(args.out, f"{args.seed + i:0{digits}d}", pair)
        if i == 0 and args.preview is not None:
            atomic_write(args.preview, _encode_png(cv2.cvtColor(preview_image(pair), cv2.COLOR_RGB2BGR)))


if __name__ == "__main__":
    main()
