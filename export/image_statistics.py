"""How far rendered training pairs look from real endoscopy: image statistics of both, side by side.

The synthetic renderer is only useful as far as its images resemble real frames, and "resemble" is measured here,
not judged by eye: colour (mean sRGB, saturation, per-channel histograms), texture (the grey gradient-magnitude
distribution and the share of flat pixels), the power spectrum's slope (natural images fall as about 1/f^2), light
(centre-to-rim brightness, black and blown-out pixels). Each rendered look is scored by its Wasserstein-1 distance
to the pooled real frames, for colour and for gradients, in 8-bit units.

    python -m export.image_statistics --real $DATA/scared_d5k1_toolkit_depth/left_51.png ... \\
        --look textured --look endoscopic --count 16 --json stats.json

Real frames are brought to the rendered size (area resampling, or cubic when they are smaller) so that both are
compared at the same focal length in pixels; the real frames' own sizes are in the rows.

With ``--pairs`` (real rectified pairs with GT disparity, at their own size) a second table says how much of the
faint detail both views share (``shared_texture``), for those pairs and the rendered looks: a matcher's evidence
where the texture is weak, which a renderer can get wrong while every single-image statistic above matches.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Iterable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
import numpy as np

from rresm_infer.evaluation.evaluate import load_sample, select_pairs

from .synthetic import LOOKS, render_pair

# A gradient below 2 grey levels per px is flat to a matcher: 8-bit noise alone reaches about that.
FLAT_GRADIENT = 2.0
_SAMPLES = 20000  # values kept per image for the pooled distributions


@dataclass(frozen=True)
class ImageStatistics:
    """Statistics of one image (or the mean over a set of images). Intensities in 8-bit units."""

    mean_rgb: tuple[float, float, float]
    saturation: float  # mean HSV saturation, 0..1
    gradient_median: float  # grey Sobel magnitude / 8, i.e. grey levels per px
    gradient_p90: float
    flat_fraction: float  # share of pixels whose gradient is below FLAT_GRADIENT
    spectral_slope: float  # slope of log power against log frequency, mid band
    centre_to_rim: float  # mean brightness of the central disc over that of the outer ring
    black_fraction: float  # grey <= 10
    blown_fraction: float  # grey >= 250


def grey_gradient(rgb: np.ndarray) -> np.ndarray:
    """Gradient magnitude of the grey image in grey levels per px (Sobel divided by its gain of 8)."""
    grey = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY).astype(np.float32)
    gx = cv2.Sobel(grey, cv2.CV_32F, 1, 0, ksize=3) / 8.0
    gy = cv2.Sobel(grey, cv2.CV_32F, 0, 1, ksize=3) / 8.0
    return np.sqrt(gx * gx + gy * gy)


def spectral_slope(grey: np.ndarray) -> float:
    """Slope of the radially averaged log power spectrum against log frequency, fitted between 1/32 and 1/4
    cycles per px (above the image's own size, below the pixel and noise scales), with a Hann window."""
    h, w = grey.shape
    window = np.outer(np.hanning(h), np.hanning(w))
    spectrum = np.abs(np.fft.fft2((grey - grey.mean()) * window)) ** 2
    fy = np.fft.fftfreq(h)[:, None]
    fx = np.fft.fftfreq(w)[None, :]
    radius = np.sqrt(fx * fx + fy * fy)
    edges = np.geomspace(1.0 / 32.0, 0.25, 13)
    logf, logp = [], []
    for lo, hi in zip(edges[:-1], edges[1:]):
        ring = (radius >= lo) & (radius < hi)
        if ring.any():
            logf.append(math.log(math.sqrt(lo * hi)))
            logp.append(math.log(float(spectrum[ring].mean()) + 1e-30))
    return float(np.polyfit(logf, logp, 1)[0])


def centre_to_rim(grey: np.ndarray) -> float:
    """Mean grey of the central disc (radius 0.3 of the half-diagonal) over that of the ring beyond 0.8."""
    h, w = grey.shape
    yy, xx = np.ogrid[0:h, 0:w]
    r = np.sqrt((xx - (w - 1) / 2.0) ** 2 + (yy - (h - 1) / 2.0) ** 2) / math.hypot((w - 1) / 2.0, (h - 1) / 2.0)
    rim = float(grey[r > 0.8].mean())
    return float(grey[r < 0.3].mean()) / max(rim, 1.0)


def image_statistics(rgb: np.ndarray) -> ImageStatistics:
    """Statistics of one HxWx3 uint8 RGB image."""
    grey = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
    gradient = grey_gradient(rgb)
    hsv = cv2.cvtColor(rgb, cv2.COLOR_RGB2HSV)
    mean = rgb.reshape(-1, 3).mean(axis=0)
    return ImageStatistics(
        mean_rgb=(float(mean[0]), float(mean[1]), float(mean[2])),
        saturation=float(hsv[..., 1].mean()) / 255.0,
        gradient_median=float(np.median(gradient)),
        gradient_p90=float(np.percentile(gradient, 90)),
        flat_fraction=float((gradient < FLAT_GRADIENT).mean()),
        spectral_slope=spectral_slope(grey.astype(np.float64)),
        centre_to_rim=centre_to_rim(grey.astype(np.float64)),
        black_fraction=float((grey <= 10).mean()),
        blown_fraction=float((grey >= 250).mean()),
    )


def mean_statistics(stats: Sequence[ImageStatistics]) -> ImageStatistics:
    """Field-wise mean over images."""
    fields = asdict(stats[0]).keys()
    means = {}
    for name in fields:
        values = np.array([getattr(s, name) for s in stats], dtype=np.float64)
        means[name] = tuple(float(v) for v in values.mean(axis=0)) if values.ndim == 2 else float(values.mean())
    return ImageStatistics(**means)


def wasserstein1(a: np.ndarray, b: np.ndarray) -> float:
    """Wasserstein-1 (earth mover's) distance between two 1-D samples: the mean absolute difference of their
    quantile functions, evaluated on 1000 levels."""
    levels = (np.arange(1000) + 0.5) / 1000.0
    return float(np.mean(np.abs(np.quantile(a, levels) - np.quantile(b, levels))))


def _samples(rgb: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """(N, 3) colour values and (N,) gradients at random pixels, so that every image weighs the same in a pool."""
    flat = rgb.reshape(-1, 3)
    pick = rng.integers(0, flat.shape[0], _SAMPLES)
    return flat[pick].astype(np.float32), grey_gradient(rgb).ravel()[pick]


@dataclass(frozen=True)
class SetComparison:
    name: str
    images: int
    statistics: ImageStatistics
    colour_w1: float  # mean over R, G, B of the Wasserstein-1 distance to the real pool, grey levels
    gradient_w1: float  # the same for the gradient magnitude, grey levels per px


def compare_sets(real: Sequence[np.ndarray], rendered: dict[str, Sequence[np.ndarray]],
                 seed: int = 0) -> list[SetComparison]:
    """One row for the real frames (distances 0 by definition) and one per rendered set."""
    rng = np.random.default_rng(seed)

    def pool(images: Iterable[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
        colours, gradients = zip(*(_samples(im, rng) for im in images))
        return np.concatenate(colours), np.concatenate(gradients)

    real_colour, real_gradient = pool(real)
    rows = [SetComparison("real", len(real), mean_statistics([image_statistics(im) for im in real]), 0.0, 0.0)]
    for name, images in rendered.items():
        colour, gradient = pool(images)
        colour_w1 = float(np.mean([wasserstein1(colour[:, c], real_colour[:, c]) for c in range(3)]))
        rows.append(SetComparison(name, len(images), mean_statistics([image_statistics(im) for im in images]),
                                  colour_w1, wasserstein1(gradient, real_gradient)))
    return rows


def markdown_table(rows: Sequence[SetComparison], real_rows: Sequence[tuple[str, ImageStatistics]] = ()) -> str:
    head = ("| set | n | mean RGB | sat. | grad. median / p90 | flat | spectrum slope | centre/rim | black | blown "
            "| colour W1 | gradient W1 |\n|---|---|---|---|---|---|---|---|---|---|---|---|\n")

    def line(name: str, n: str, s: ImageStatistics, colour: str, gradient: str) -> str:
        rgb = "/".join(f"{v:.0f}" for v in s.mean_rgb)
        return (f"| {name} | {n} | {rgb} | {s.saturation:.2f} | {s.gradient_median:.2f} / {s.gradient_p90:.2f} "
                f"| {s.flat_fraction:.2f} | {s.spectral_slope:.2f} | {s.centre_to_rim:.2f} "
                f"| {s.black_fraction:.3f} | {s.blown_fraction:.3f} | {colour} | {gradient} |\n")

    text = "".join(line(name, "1", s, "", "") for name, s in real_rows)
    for row in rows:
        dist = ("-", "-") if row.name == "real" else (f"{row.colour_w1:.1f}", f"{row.gradient_w1:.2f}")
        text += line(f"**{row.name}**" if row.name == "real" else row.name, str(row.images), row.statistics, *dist)
    return head + text


# Bins of the left view's grey standard deviation over 9 x 9 (8-bit levels): faint, weak and moderate texture.
TEXTURE_BINS: tuple[tuple[float, float], ...] = ((0.0, 2.0), (2.0, 4.0), (4.0, 8.0))


def shared_texture(pairs: Iterable[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]],
                   bins: Sequence[tuple[float, float]] = TEXTURE_BINS) -> list[float]:
    """How much of what is faint in an image both views share, per bin of the left view's local grey std.

    ``pairs``: (left, right RGB uint8, left disparity px, bool mask of the pixels to use: GT known and visible in
    the right view). The right view is warped onto the left by the disparity; both greys are high-passed (each
    minus its 5 x 5 mean), and each bin gives their correlation over its pixels, pooled over the pairs: 1 where the
    faint detail is surface texture both cameras see, 0 where it is noise drawn apart for each view (a matcher's
    evidence there, or the lack of it). NaN for a bin with under 100 pixels.
    """
    pooled: list[list[tuple[np.ndarray, np.ndarray]]] = [[] for _ in bins]
    for left, right, disparity, mask in pairs:
        grey_l = cv2.cvtColor(left, cv2.COLOR_RGB2GRAY).astype(np.float32)
        grey_r = cv2.cvtColor(right, cv2.COLOR_RGB2GRAY).astype(np.float32)
        h, w = grey_l.shape
        d = np.where(mask, disparity, 0.0).astype(np.float32)
        xs = np.arange(w, dtype=np.float32)[None, :] - d
        ys = np.broadcast_to(np.arange(h, dtype=np.float32)[:, None], (h, w)).copy()
        warped = cv2.remap(grey_r, xs, ys, cv2.INTER_LINEAR)
        high_l, high_r = grey_l - cv2.blur(grey_l, (5, 5)), warped - cv2.blur(warped, (5, 5))
        mean = cv2.blur(grey_l, (9, 9))
        std = np.sqrt(np.maximum(cv2.blur(grey_l * grey_l, (9, 9)) - mean * mean, 0.0))
        use = mask & (xs >= 2)  # the 5 x 5 mean of the warped view needs its neighbours inside the image
        for k, (lo, hi) in enumerate(bins):
            sel = use & (std >= lo) & (std < hi)
            pooled[k].append((high_l[sel], high_r[sel]))
    out = []
    for parts in pooled:
        a = np.concatenate([p[0] for p in parts]) if parts else np.zeros(0)
        b = np.concatenate([p[1] for p in parts]) if parts else np.zeros(0)
        out.append(float(np.corrcoef(a, b)[0, 1]) if a.size >= 100 else math.nan)
    return out


def shared_texture_rows(folders: Sequence[Path], rendered: dict[str, Sequence]) -> list[dict]:
    """:func:`shared_texture` of each folder's GT pairs (visible pixels where an occlusion mask is given) and of each
    rendered set (``SyntheticPair``s: their exact disparity, pixels the right camera sees)."""
    rows = []
    for folder in folders:
        samples = [load_sample(p) for p in select_pairs(folder)]
        pairs = [(s.left, s.right, s.gt, np.isfinite(s.gt) & (s.gt > 0)
                  & (s.nonoccluded if s.nonoccluded is not None else True)) for s in samples]
        rows.append({"name": folder.name, "pairs": len(pairs), "correlation": shared_texture(pairs)})
    for name, looks in rendered.items():
        pairs = [(p.left, p.right, p.disparity_left, ~p.occlusion_left) for p in looks]
        rows.append({"name": name, "pairs": len(pairs), "correlation": shared_texture(pairs)})
    return rows


def shared_texture_table(rows: Sequence[dict]) -> str:
    head = ("| set | pairs | " + " | ".join(f"grey std {lo:g}-{hi:g}" for lo, hi in TEXTURE_BINS) + " |\n|"
            + "---|" * (2 + len(TEXTURE_BINS)) + "\n")
    return head + "".join(f"| {r['name']} | {r['pairs']} | " + " | ".join(f"{c:.2f}" for c in r["correlation"])
                          + " |\n" for r in rows)


def load_real(path: Path, size: tuple[int, int]) -> np.ndarray | None:
    """An RGB frame at ``size`` (height, width): area resampling down, cubic up; alpha dropped. None: unreadable."""
    raw = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if raw is None:
        return None
    rgb = cv2.cvtColor(raw, cv2.COLOR_BGR2RGB)
    smaller = rgb.shape[0] * rgb.shape[1] < size[0] * size[1]
    return cv2.resize(rgb, (size[1], size[0]), interpolation=cv2.INTER_CUBIC if smaller else cv2.INTER_AREA)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m export.image_statistics", description=__doc__.split("\n")[0])
    parser.add_argument("--real", type=Path, nargs="+", required=True, help="real left frames")
    parser.add_argument("--look", action="append", choices=sorted(LOOKS), help="rendered looks to compare")
    parser.add_argument("--count", type=int, default=16, help="rendered pairs per look")
    parser.add_argument("--seed", type=int, default=700000)
    parser.add_argument("--height", type=int, default=512)
    parser.add_argument("--width", type=int, default=640)
    parser.add_argument("--focal", type=float, default=517.5, help="px; SCARED's at half size")
    parser.add_argument("--pairs", type=Path, nargs="+", default=[],
                        help="real rectified pairs with GT disparity (rresm-eval's layouts), for the shared-texture "
                             "table: each folder one row, at its own size")
    parser.add_argument("--json", type=Path, help="also write the rows as JSON")
    args = parser.parse_args(argv)
    size = (args.height, args.width)
    real = [load_real(p, size) for p in args.real]
    for path, image in zip(args.real, real):
        if image is None:
            print(f"{path}: not a readable image", file=sys.stderr)
            raise SystemExit(2)
    rendered = {name: [render_pair(args.seed + i, *size, args.focal, look=LOOKS[name]).left
                       for i in range(args.count)] for name in (args.look or ["textured", "endoscopic"])}
    rows = compare_sets(real, rendered)
    print(markdown_table(rows, [(p.parent.name + "/" + p.name, image_statistics(im))
                                for p, im in zip(args.real, real)]), end="")
    document = {"size": size, "focal_px": args.focal, "real": [str(p) for p in args.real],
                "rows": [asdict(r) for r in rows]}
    if args.pairs:
        shared = shared_texture_rows(args.pairs, {name: [render_pair(args.seed + i, *size, args.focal,
                                                                     look=LOOKS[name]) for i in range(args.count)]
                                                  for name in (args.look or ["textured", "endoscopic"])})
        print(shared_texture_table(shared), end="")
        document["shared_texture"] = {"bins": [list(b) for b in TEXTURE_BINS], "rows": shared}
    if args.json is not None:
        args.json.write_text(json.dumps(document, indent=1) + "\n")


if __name__ == "__main__":
    main()
