"""A cheap check that a rectified pair really is rectified: matched features must lie on the same row.

A calibration that does not fit the images (another camera, a re-assembled scope, a resized video) still rectifies
without any error and the network still returns a smooth, plausible disparity map, but depth is wrong. The one
symptom that survives is vertical misalignment, so we measure it: corners in the left image
(``goodFeaturesToTrack``), tracked into the right one by pyramidal Lucas-Kanade, kept only if tracking back lands
on the start (forward-backward check), on a grey copy scaled to at most ``max_width`` pixels wide for speed.

The verdict is the median of |dy| over the kept tracks, in input pixels: rows that disagree by more than
``threshold_px`` (2 px: a good SCARED calibration gives ~0.4 px, stereo matchers degrade visibly beyond ~1-2 px)
mean the calibration does not fit. |dy| rather than dy, because a rotation error tilts the rows, which leaves the
signed median near zero. Fewer than ``min_matches`` tracks (flat, dark or blurred frames) give no verdict, and
say so: a result whose alignment could not be checked must not read like one that passed.

The same tracks give the horizontal disparity dx = x_left - x_right, positive for a left and right in order. Mostly
negative dx means the views are swapped (the network then still returns a smooth map, ~40 % too near on SCARED);
|dx| and |dy| both ~0 on nearly every track means the two views are the same picture.

Raw views swapped under a calibration whose principal points lie far apart can still give positive dx: SCARED
dataset 1's differ by 91 px, so a swap maps d to ~183 - d. Then the calibration itself is the witness, when its
cameras differ: the tracks are carried back onto the raw images (exactly, through each camera's rectifying
rotation, distortion and intrinsics) and rectified the other way round, image A with camera 2's model and B with
camera 1's. A calibration that fits the views far better that way round (rows that agree there, disagree as given)
says the views are swapped. Where the two cameras' models differ too little to move the rows (identical cameras,
rectified inputs, SCARED dataset 1, whose swap changes |dy| by 0.01 px) the two orders measure the same and this
says nothing; without a calibration it is not measured.

Row re-alignment: within the threshold the rows still disagree by tenths of a pixel (Middlebury Motorcycle Q 0.3 px,
KITTI 2015 000005 0.3 px and a vertical scale, a good SCARED calibration 0.33 px), and the refinement's block match
at the end of the graph is as sensitive to that as a classical matcher: from the ground truth itself it leaves 9.5 %
of Motorcycle's pixels over 1 px off, 4.5 % with the right view moved 0.25 px down. :func:`fit_rows` fits the
vertical offset of matched features as a plane in the image, dy = offset + tilt * x + stretch * y (a constant
offset, a rotation about the optical axis, a vertical scale), keeping only the terms that every part of the image
agrees on, and :func:`realign_rows` resamples the right view so that its rows meet the left's. Only the right view
moves, and only vertically, so disparities and depth stay on the left's grid (docs/accuracy.md has the numbers).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import cv2
import numpy as np

if TYPE_CHECKING:
    from .rectification import StereoRectifier

DEFAULT_THRESHOLD_PX = 2.0
DEFAULT_MIN_MATCHES = 20
DEFAULT_MAX_WIDTH = 320
_MAX_CORNERS = 100
_FORWARD_BACKWARD_PX = 0.5  # in the scaled image; a genuine track returns to within a fraction of a pixel
_BORDER_PX = 7  # keep corners this far from the invalid (black) border, whose edge is a corner of its own
_LK_WINDOW = (15, 15)
_LK_LEVELS = 3  # 15 px window over 3 pyramid levels follows disparities up to ~100 scaled px
_LK_CRITERIA = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 20, 0.03)
# The row fit's tracking: finer than the verdict's (tenths of a pixel matter), at up to ROW_FIT_MAX_WIDTH and
# with a deeper pyramid, which follows the larger disparities of the finer copy.
ROW_FIT_MAX_WIDTH = 1280
_ROW_FIT_CORNERS = 400
_ROW_FIT_CORNER_WIDTH = 640
_ROW_FIT_LEVELS = 5
_ROW_FIT_CRITERIA = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, 0.01)
_ROW_FIT_FORWARD_BACKWARD_PX = 0.25
# Re-aligned only where the fitted plane reaches this somewhere in the image: pairs rectified exactly (rendered
# ones) fit 0.00-0.03 px, tracking noise.
MIN_ROW_CORRECTION_PX = 0.1
# A term of the plane (offset, tilt, stretch) is kept only where the tracks in every part of the image agree on
# it: its standard error, jackknifed over a _TILES x _TILES grid of image tiles (left out one at a time, so that
# errors clustered in a region count as one), is at most 1 / MIN_TERM_T of it. Tracks on rendered endoscopic pairs
# (rows exact) scatter with heavy, clustered tails (moving highlights, smooth tissue) that a plain fit tilts to:
# their terms reached t 2.7 at most over 40 pairs; real misalignments 3.1-24 (docs/accuracy.md).
_TILES = 4
MIN_TERM_T = 3.0
# Swapped: over this share of the tracks move the wrong way by more than the tracking noise. A real pair has a few
# wrong-way tracks at most (repeated texture, specular highlights); a swapped one has nearly all of them.
SWAPPED_FRACTION = 0.6
_SWAP_NOISE_PX = 0.5  # input pixels; |dx| below this is "no motion", neither sign
# Identical: this share of the tracks moved less than _SAME_PX in both axes. A stereo pair has disparity everywhere
# except at infinity; the same frame twice (or a right view that is a copy of the left) has none.
SAME_FRACTION = 0.9
_SAME_PX = 0.25
# Swapped, from the calibration's fit: rectified as given the rows disagree by at least SWAP_FIT_MIN_PX (median |dy|)
# and by over SWAP_FIT_FACTOR times what the same tracks give rectified the other way round, which must itself pass
# threshold_px with forward disparities. Correctly ordered pairs with a good calibration track at 0.14-0.51 px
# (the sample 0.14, the Hamlyn phantom 0.48, SCARED d1k1 raw 0.51), so the floor keeps tracking noise from ever
# counting; the Hamlyn phantom swapped gives 19.1 px as given against 0.44 px the other way round (43x).
SWAP_FIT_MIN_PX = 1.0
SWAP_FIT_FACTOR = 3.0
# undistortPoints iterates 5 times by default and does not converge under strong distortion
_UNDISTORT_CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 20, 1e-6)


@dataclass(frozen=True)
class AlignmentCheck:
    """Vertical misalignment of a rectified pair, in input pixels; dy = y_left - y_right of matched features."""

    median_abs_dy_px: float | None  # the verdict's measure; None with too few matches
    median_dy_px: float | None  # signed: a constant offset shows here, a tilt only in the absolute value
    matches: int
    threshold_px: float = DEFAULT_THRESHOLD_PX
    min_matches: int = DEFAULT_MIN_MATCHES
    median_dx_px: float | None = None  # dx = x_left - x_right: the tracks' disparity, positive for an ordered pair
    negative_dx_fraction: float | None = None  # share of tracks with dx < -0.5 px (moving the wrong way)
    static_fraction: float | None = None  # share of tracks with |dx| and |dy| under 0.25 px (no disparity at all)
    # The same tracks rectified the other way round (raw image A with camera 2's model, B with camera 1's): median
    # |dy| and median dx there. None without a calibration (rectified inputs) or with too few tracks.
    other_order_abs_dy_px: float | None = None
    other_order_dx_px: float | None = None

    @property
    def misaligned(self) -> bool | None:
        """True: the calibration does not fit; False: rows agree; None: too few matches to tell."""
        if self.median_abs_dy_px is None:
            return None
        return self.median_abs_dy_px > self.threshold_px

    @property
    def swapped(self) -> bool | None:
        """True: most tracks move the wrong way, or the calibration fits the views far better the other way round
        (:attr:`fits_swapped`); the left and right views look swapped. None: too few tracks."""
        if self.negative_dx_fraction is None:
            return None
        return self.negative_dx_fraction > SWAPPED_FRACTION or bool(self.fits_swapped)

    @property
    def fits_swapped(self) -> bool | None:
        """True: rectified the other way round the rows agree, as given they disagree (SWAP_FIT_MIN_PX,
        SWAP_FIT_FACTOR); None: no calibration to refit, or too few tracks."""
        if self.median_abs_dy_px is None or self.other_order_abs_dy_px is None or self.other_order_dx_px is None:
            return None
        return (
            self.median_abs_dy_px >= SWAP_FIT_MIN_PX
            and self.median_abs_dy_px > SWAP_FIT_FACTOR * self.other_order_abs_dy_px
            and self.other_order_abs_dy_px <= self.threshold_px
            and self.other_order_dx_px > 0
        )

    @property
    def identical(self) -> bool | None:
        """True: nearly no track moved at all, the two views look like the same picture; None: too few tracks."""
        if self.static_fraction is None:
            return None
        return self.static_fraction > SAME_FRACTION

    def warnings(self) -> tuple[str, ...]:
        """Every warning this check gives: misaligned rows, swapped views, identical views, or no verdict."""
        if self.median_abs_dy_px is None:
            return (
                f"alignment not verifiable: only {self.matches} features could be tracked between the views "
                f"(need {self.min_matches}); the calibration and the left/right order are unchecked",
            )
        if self.fits_swapped:
            # The rows disagree because of the order, not the calibration: say that instead of "does not fit".
            found = [
                "views look swapped: the calibration fits them better the other way round (median vertical error "
                f"{self.median_abs_dy_px:.1f} px vs {self.other_order_abs_dy_px:.1f} px); depth is wrong"
            ]
        else:
            found = [self.warning()]
        if self.swapped and not self.fits_swapped:
            found.append(
                f"left and right look swapped: {self.negative_dx_fraction:.0%} of {self.matches} matched features "
                f"lie further right in the left view (median disparity {self.median_dx_px:+.1f} px); depth is wrong"
            )
        if self.identical:
            found.append(
                f"the two views look identical: {self.static_fraction:.0%} of {self.matches} matched features have "
                "no disparity; depth is meaningless (the same image passed twice?)"
            )
        return tuple(w for w in found if w is not None)

    def warning(self) -> str | None:
        """The misalignment warning alone (rows that disagree), or None."""
        if not self.misaligned:
            return None
        return (
            f"rectified rows disagree: median |dy| {self.median_abs_dy_px:.1f} px (signed {self.median_dy_px:+.1f} px) "
            f"over {self.matches} matched features, threshold {self.threshold_px:g} px; "
            "the calibration does not fit these images, depth is unreliable"
        )

    def as_dict(self) -> dict[str, float | int | bool | None]:
        return {
            "median_abs_dy_px": _rounded(self.median_abs_dy_px),
            "median_dy_px": _rounded(self.median_dy_px),
            "matches": self.matches,
            "threshold_px": self.threshold_px,
            "misaligned": self.misaligned,
            "median_dx_px": _rounded(self.median_dx_px),
            "swapped": self.swapped,
            "identical": self.identical,
            "other_order_median_abs_dy_px": _rounded(self.other_order_abs_dy_px),
        }


# Two input views whose grey copies (at most DEFAULT_MAX_WIDTH wide) differ by less than this mean absolute level are
# the same picture: real pairs differ by 15-47 levels (SCARED d1k1 raw 14.9, its rectified pair 26.9, the sample 47.4),
# a JPEG re-encoding of one view by 0.4-1.3, and even a 1-pixel shift by 2.4-5.4.
SAME_VIEWS_LEVELS = 2.0


def views_difference(left: np.ndarray, right: np.ndarray, max_width: int = DEFAULT_MAX_WIDTH) -> float:
    """Mean absolute grey-level difference of the two views, on copies at most ``max_width`` wide (cheap)."""
    h, w = left.shape[:2]
    scale = min(1.0, max_width / w)
    size = (max(1, round(w * scale)), max(1, round(h * scale)))
    return float(cv2.absdiff(_grey(left, size), _grey(right, size)).mean())


def identical_views_warning(left: np.ndarray, right: np.ndarray) -> str | None:
    """A warning when the two input views are (nearly) the same picture: no stereo, so no depth to measure.

    Checked on the inputs rather than the rectified views, because rectifying one image with both cameras' maps
    (the same raw frame passed twice) shifts it by the principal points' difference and hides the copy.
    """
    diff = views_difference(left, right)
    if diff >= SAME_VIEWS_LEVELS:
        return None
    return (
        f"the two views are nearly identical (mean difference {diff:.2f} grey levels, real pairs differ by 15 or "
        "more): the same image passed twice? depth is meaningless"
    )


def _rounded(v: float | None) -> float | None:
    return None if v is None else round(v, 3)


def _grey(image: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    # Channel order does not matter for tracking; the BGR weights are fine for RGB input too.
    grey = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY) if image.ndim == 3 else image
    return grey if grey.shape[::-1] == size else cv2.resize(grey, size, interpolation=cv2.INTER_AREA)


def _scaled_greys(
    left: np.ndarray, right: np.ndarray, valid: np.ndarray | None, max_width: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray, tuple[int, int]]:
    """(grey left, grey right, corner mask, (width, height)) at most ``max_width`` wide; the mask keeps corners
    _BORDER_PX from anything ``valid`` leaves out."""
    h, w = left.shape[:2]
    scale = min(1.0, max_width / w)
    size = (max(1, round(w * scale)), max(1, round(h * scale)))
    mask = np.full(size[::-1], 255, np.uint8) if valid is None else valid.astype(np.uint8) * 255
    if mask.shape[::-1] != size:
        mask = cv2.resize(mask, size, interpolation=cv2.INTER_NEAREST)
    mask = cv2.erode(mask, np.ones((2 * _BORDER_PX + 1,) * 2, np.uint8), borderValue=0)
    return _grey(left, size), _grey(right, size), mask, size


def _tracked(
    grey_l: np.ndarray, grey_r: np.ndarray, start: np.ndarray, levels: int, criteria: tuple, forward_backward_px: float
) -> tuple[np.ndarray, np.ndarray]:
    """(start, ahead) N x 2 of the corners tracked into the right view and back to within ``forward_backward_px``."""
    ahead, ok_ahead, _ = cv2.calcOpticalFlowPyrLK(
        grey_l, grey_r, start, None, winSize=_LK_WINDOW, maxLevel=levels, criteria=criteria
    )
    back, ok_back, _ = cv2.calcOpticalFlowPyrLK(
        grey_r, grey_l, ahead, None, winSize=_LK_WINDOW, maxLevel=levels, criteria=criteria
    )
    start, ahead, back = (p.reshape(-1, 2) for p in (start, ahead, back))
    kept = (
        (ok_ahead.ravel() == 1)
        & (ok_back.ravel() == 1)
        & (np.linalg.norm(back - start, axis=1) < forward_backward_px)
    )
    return start[kept], ahead[kept]


def check_alignment(
    left: np.ndarray,
    right: np.ndarray,
    valid: np.ndarray | None = None,
    *,
    threshold_px: float = DEFAULT_THRESHOLD_PX,
    min_matches: int = DEFAULT_MIN_MATCHES,
    max_width: int = DEFAULT_MAX_WIDTH,
    rectifier: StereoRectifier | None = None,
) -> AlignmentCheck:
    """Measure vertical misalignment of a rectified uint8 pair; ``valid`` marks left pixels with image content.

    ``rectifier``: the one that rectified the pair from raw images; with it the tracks are also rectified the other
    way round (``other_order_abs_dy_px``), which tells swapped raw views where the two cameras' models differ.
    """
    h, w = left.shape[:2]
    grey_l, grey_r, mask, size = _scaled_greys(left, right, valid, max_width)
    scale = size[0] / w
    start = cv2.goodFeaturesToTrack(grey_l, _MAX_CORNERS, qualityLevel=0.01, minDistance=8, mask=mask, blockSize=7)
    if start is None or len(start) < min_matches:
        return AlignmentCheck(None, None, 0, threshold_px, min_matches)
    start, ahead = _tracked(grey_l, grey_r, start, _LK_LEVELS, _LK_CRITERIA, _FORWARD_BACKWARD_PX)
    matches = len(start)
    if matches < min_matches:
        return AlignmentCheck(None, None, matches, threshold_px, min_matches)
    dx = (start[:, 0] - ahead[:, 0]) / scale
    dy = (start[:, 1] - ahead[:, 1]) / scale
    other_dy = other_dx = None
    if rectifier is not None:
        # Pixel centres of the scaled copy back to input pixels, per axis (the sizes were rounded).
        to_input = np.array([w / size[0], h / size[1]])
        left_px, right_px = ((p + 0.5) * to_input - 0.5 for p in (start, ahead))
        other_dy, other_dx = other_order_residuals(left_px, right_px, rectifier)
    return AlignmentCheck(
        float(np.median(np.abs(dy))), float(np.median(dy)), matches, threshold_px, min_matches,
        median_dx_px=float(np.median(dx)),
        negative_dx_fraction=float(np.mean(dx < -_SWAP_NOISE_PX)),
        static_fraction=float(np.mean((np.abs(dx) < _SAME_PX) & (np.abs(dy) < _SAME_PX))),
        other_order_abs_dy_px=other_dy,
        other_order_dx_px=other_dx,
    )


@dataclass(frozen=True)
class RowFit:
    """How far the right view's rows lie above the left's, as a plane over the image in input pixels:
    dy(x, y) = offset_px + tilt_px * (x - w/2) / w + stretch_px * (y - h/2) / h, with dy = y_left - y_right of a
    matched feature (:func:`fit_rows`)."""

    offset_px: float  # at the image centre
    tilt_px: float  # change across the width: a rotation about the optical axis
    stretch_px: float  # change down the height: a vertical scale
    width: int
    height: int
    inliers: int
    residual_px: float  # robust spread (1.4826 x median absolute deviation) of the inliers about the 3-term fit

    def at(self, x: np.ndarray | float, y: np.ndarray | float) -> np.ndarray | float:
        return (self.offset_px + self.tilt_px * (x - self.width / 2) / self.width
                + self.stretch_px * (y - self.height / 2) / self.height)

    @property
    def largest_px(self) -> float:
        """The largest |dy| the plane reaches in the image (at a corner: it is a plane)."""
        return float(max(abs(self.at(x, y)) for x in (0, self.width) for y in (0, self.height)))

    def corrects(self, threshold_px: float = DEFAULT_THRESHOLD_PX) -> bool:
        """Whether :func:`realign_rows` should move the right view: the plane reaches MIN_ROW_CORRECTION_PX, and
        stays within ``threshold_px`` everywhere. Beyond that the calibration does not fit the images, which moving
        rows would hide without making depth right."""
        return MIN_ROW_CORRECTION_PX <= self.largest_px <= threshold_px

    def as_dict(self) -> dict[str, float | int]:
        return {"offset_px": _rounded(self.offset_px), "tilt_px": _rounded(self.tilt_px),
                "stretch_px": _rounded(self.stretch_px), "inliers": self.inliers,
                "residual_px": _rounded(self.residual_px), "largest_px": _rounded(self.largest_px)}


def fit_rows(
    left: np.ndarray,
    right: np.ndarray,
    valid: np.ndarray | None = None,
    *,
    min_matches: int = DEFAULT_MIN_MATCHES,
    max_width: int = ROW_FIT_MAX_WIDTH,
) -> RowFit | None:
    """The vertical offsets of a rectified uint8 pair (:class:`RowFit`): a plane fitted robustly to features
    tracked from the left view into the right, refitted with only the terms the image's tiles agree on
    (MIN_TERM_T); all three zero where none is. None with fewer than ``min_matches`` tracks left: too little
    texture to tell."""
    h, w = left.shape[:2]
    grey_l, grey_r, mask, size = _scaled_greys(left, right, valid, max_width)
    to_input = w / size[0]
    # Corners from a copy at most _ROW_FIT_CORNER_WIDTH wide (the detector is the costliest step at full size);
    # LK then tracks them from there at the finer size.
    corner_width = min(size[0], _ROW_FIT_CORNER_WIDTH)
    corner_size = (corner_width, max(1, round(size[1] * corner_width / size[0])))  # a 2x4000 pair rounds to 0
    to_fine = size[0] / corner_width
    coarse = cv2.resize(grey_l, corner_size, interpolation=cv2.INTER_AREA) if to_fine > 1 else grey_l
    coarse_mask = cv2.resize(mask, corner_size, interpolation=cv2.INTER_NEAREST) if to_fine > 1 else mask
    start = cv2.goodFeaturesToTrack(coarse, _ROW_FIT_CORNERS, qualityLevel=0.01,
                                    minDistance=max(8, corner_size[0] // 60), mask=coarse_mask, blockSize=7)
    if start is None or len(start) < min_matches:
        return None
    start = ((start + 0.5) * to_fine - 0.5).astype(np.float32)
    start, ahead = _tracked(grey_l, grey_r, start, _ROW_FIT_LEVELS, _ROW_FIT_CRITERIA, _ROW_FIT_FORWARD_BACKWARD_PX)
    if len(start) < min_matches:
        return None
    x, y = ((start + 0.5) * to_input - 0.5).T  # input pixels
    dy = (start[:, 1] - ahead[:, 1]) * to_input
    design = np.column_stack([np.ones_like(x), (x - w / 2) / w, (y - h / 2) / h])
    plane = _robust_fit(design, dy, min_matches)
    if plane is None:
        return None
    full, spread, inliers = plane
    tile = (np.minimum((design[:, 1] + 0.5) * _TILES, _TILES - 1).astype(int) * _TILES
            + np.minimum((design[:, 2] + 0.5) * _TILES, _TILES - 1).astype(int))
    kept = np.abs(full) >= MIN_TERM_T * _jackknife_error(design, dy, tile, min_matches)
    coefficients = np.zeros(3)
    if kept.any():
        coefficients[kept] = np.linalg.lstsq(design[inliers][:, kept], dy[inliers], rcond=None)[0]
    offset, tilt, stretch = (float(c) for c in coefficients)
    return RowFit(offset, tilt, stretch, w, h, int(inliers.sum()), spread)


def _jackknife_error(design: np.ndarray, dy: np.ndarray, tile: np.ndarray, min_matches: int) -> np.ndarray:
    """Standard error of each coefficient of the robust fit, jackknifed over the tiles: the fit repeated with each
    tile's tracks left out (infinite where fewer than two such fits exist)."""
    left_out = [fit[0] for t in np.unique(tile)
                if (fit := _robust_fit(design[tile != t], dy[tile != t], min_matches)) is not None]
    if len(left_out) < 2:
        return np.full(design.shape[1], np.inf)
    c = np.array(left_out)
    g = len(c)
    return np.sqrt((g - 1) / g * ((c - c.mean(0)) ** 2).sum(0))


def _robust_fit(design: np.ndarray, dy: np.ndarray, min_matches: int) -> tuple[np.ndarray, float, np.ndarray] | None:
    """(coefficients, robust spread, inlier mask) of dy ~ design by least squares, tracks off the fit by more than
    three robust spreads (and 0.05 px) dropped and the fit redone, four times; None where fewer than
    ``min_matches`` tracks are left."""
    inliers = np.ones(len(dy), bool)
    for _ in range(4):
        if inliers.sum() < min_matches:
            return None
        coefficients = np.linalg.lstsq(design[inliers], dy[inliers], rcond=None)[0]
        residual = dy - design @ coefficients
        spread = 1.4826 * float(np.median(np.abs(residual[inliers])))
        inliers = np.abs(residual) < max(3.0 * spread, 0.05)
    if inliers.sum() < min_matches:
        return None
    return coefficients, spread, inliers


def aligned_right(
    left: np.ndarray, right: np.ndarray, valid: np.ndarray | None = None, *, threshold_px: float = DEFAULT_THRESHOLD_PX,
    fit: RowFit | None = None,
) -> tuple[RowFit | None, np.ndarray]:
    """(the rows' fit or None, the right view re-aligned where the fit :meth:`~RowFit.corrects`, else as given):
    what the estimator runs before the network, and ``rresm-eval`` before SGBM too, so that the two matchers see
    the same pair. ``fit``: apply this one (another pair's of the same cameras, the same size) instead of fitting."""
    if fit is None:
        fit = fit_rows(left, right, valid)
    if fit is None or not fit.corrects(threshold_px):
        return fit, right
    return fit, realign_rows(right, fit)


def realign_rows(right: np.ndarray, fit: RowFit) -> np.ndarray:
    """The right view resampled (bicubic, replicated border) so that each row y reads the right view at
    y - dy(x, y): its features meet their left-view rows. Columns stay where they are.

    OpenCV's bicubic kernel (a = -0.75) misplaces a sub-pixel shift by up to 0.05 px, under the fit's own spread; a
    kernel exact to that (Keys, a = -0.5, written in numpy) scored the same on the four real frames at 2-4x the time,
    and bilinear (exact, but it blurs half-pixel shifts) lost 0.03 px on KITTI."""
    w, h = fit.width, fit.height
    # Inverse map, output -> source: x_src = x, y_src = y - (offset + tilt (x - w/2) / w + stretch (y - h/2) / h).
    m = np.array([[1.0, 0.0, 0.0],
                  [-fit.tilt_px / w, 1.0 - fit.stretch_px / h, -fit.offset_px + fit.tilt_px / 2 + fit.stretch_px / 2]])
    return cv2.warpAffine(right, m, (w, h), flags=cv2.INTER_CUBIC | cv2.WARP_INVERSE_MAP,
                          borderMode=cv2.BORDER_REPLICATE)


def other_order_residuals(
    left_px: np.ndarray, right_px: np.ndarray, rectifier: StereoRectifier
) -> tuple[float, float]:
    """(median |dy|, median dx) of matched rectified points when the raw views are rectified the other way round.

    ``left_px``/``right_px`` (N x 2, input pixels) are matches in the rectified left and right views. Each point is
    carried back exactly onto its raw image (A: the left input, B: the right), then A is rectified with camera 2's
    model and B with camera 1's; B is then the left view, so dy = y_B - y_A and dx = x_B - x_A.
    """
    c, r = rectifier.calibration, rectifier
    raw_a = _to_raw(left_px, c.K1, c.D1, r.R1, r.P1)
    raw_b = _to_raw(right_px, c.K2, c.D2, r.R2, r.P2)
    a = _rectified(raw_a, c.K2, c.D2, r.R2, r.P2)
    b = _rectified(raw_b, c.K1, c.D1, r.R1, r.P1)
    return float(np.median(np.abs(b[:, 1] - a[:, 1]))), float(np.median(b[:, 0] - a[:, 0]))


def _to_raw(points: np.ndarray, K: np.ndarray, D: np.ndarray, rotation: np.ndarray, P: np.ndarray) -> np.ndarray:
    """Rectified pixels -> the raw (distorted) pixels they were sampled from, as initUndistortRectifyMap maps them."""
    rays = np.column_stack([(points[:, 0] - P[0, 2]) / P[0, 0], (points[:, 1] - P[1, 2]) / P[1, 1],
                            np.ones(len(points))])
    # Rows times the rectifying rotation: each ray turned back by its transpose into the camera's own frame.
    raw, _ = cv2.projectPoints(rays @ rotation, np.zeros(3), np.zeros(3), K, D)
    return raw.reshape(-1, 2)


def _rectified(points: np.ndarray, K: np.ndarray, D: np.ndarray, rotation: np.ndarray, P: np.ndarray) -> np.ndarray:
    """Raw pixels -> rectified pixels of this camera model."""
    out = cv2.undistortPoints(points.reshape(-1, 1, 2), K, D, R=rotation, P=P, criteria=_UNDISTORT_CRITERIA)
    return out.reshape(-1, 2)
