"""``estimate_noise``: the pixel-noise model of an image, so that :func:`hpjax.refine` of a real
image needs no guessed camera.

The noise is measured from differences of neighbouring pixels in flat areas, where the image
itself does not change: pixels away from every marker (the substrate) and, inside each marker,
the pixels where the code's blurred coverage is flat at the dot colour or at the substrate
colour (from the renderer's coverage at the marker's pose). For a flat area,
var(a − b) = 2·var(pixel); the spread is the median absolute deviation (× 1.4826), robust to
the few pairs that straddle an unmodelled edge. On large frames the substrate's pairs are a
row and column sample (:data:`MAX_PAIRS`), and the code's coverage is rendered with one node
per pixel in float32 (flatness needs no more). Two levels (substrate and dots) give the
variance model var = read² + level/gain of :class:`hpjax.Camera` (shot noise), when the two
variances differ significantly; otherwise the read noise alone.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence

import numpy as np

from .._pose import Pose
from ..layout import HPCode
from ..render._camera import Camera
from ..render._render import render_image
from ..render._validate import check_number
from ._gray import as_gray_image
from ._marker import Marker
from ._saturation import footprint, full_scale_level

MIN_PAIRS = 50
"""Fewest flat neighbour pairs a level needs to enter the estimate."""

MIN_GAIN_PAIRS = 1000
"""Fewest pairs per level for a gain (the variance of each level is then known to ≈ 5 %)."""

MAX_PAIRS = 2**18
"""Most neighbour pairs the substrate level is measured on: on larger images every s-th row
gives the horizontal pairs and every s-th column the vertical ones (s the smallest stride
within this count; the variance is then known to ≈ 0.3 %)."""

WINDOW_STEP = 64
"""px: the coverage of a code is rendered on a window rounded up to a multiple of this, so that
the codes of a stream of images share a few compilations."""

FLAT = 0.02
"""A pixel inside a code is flat where its coverage differs by < 2 % of the contrast from its
neighbours'; the model's (small) difference is subtracted from the pixel difference."""


@dataclasses.dataclass(frozen=True)
class NoiseEstimate:
    """Pixel-noise model of an image (DN).

    Attributes
    ----------
    read_noise : std of the signal-independent noise (DN).
    gain : electrons per DN of the shot noise (var = read² + level/gain), or None when the
        variance does not change measurably with the level, or when a level has fewer than
        :data:`MIN_GAIN_PAIRS` flat pairs (small modules: the dots have no flat interior).
    levels, variances : (substrate, dot) mean level (DN) and noise variance (DN²) of the flat
        areas (NaN where a level had fewer than :data:`MIN_PAIRS` pairs).
    n_pairs : neighbour pairs used per level.
    shape : the image shape (rows, cols).
    """

    read_noise: float
    gain: float | None
    levels: tuple[float, float]
    variances: tuple[float, float]
    n_pairs: tuple[int, int]
    shape: tuple[int, int]

    def camera(self, markers: Sequence[Marker] = (), *, psf_sigma: float = 1.0,
               bits: int | None = None) -> Camera:
        """A :class:`hpjax.Camera` with this noise model, the image shape and the first ok
        marker's pixel size and polarity (for :func:`hpjax.refine`)."""
        ok = [m for m in markers if m.ok]
        pixel_size = float(ok[0].pixel_size) if ok else 1.0
        polarity = ok[0].polarity if ok else "bright"
        return Camera(self.shape, pixel_size=pixel_size, psf_sigma=psf_sigma, polarity=polarity,
                      read_noise=self.read_noise, gain=self.gain, bits=bits)

    def __str__(self) -> str:
        gain = "none" if self.gain is None else f"{self.gain:.4g} e⁻/DN"
        return (f"NoiseEstimate(read_noise={self.read_noise:.4g} DN, gain={gain}, "
                f"levels={self.levels[0]:.4g}/{self.levels[1]:.4g} DN, "
                f"pairs={self.n_pairs[0]}/{self.n_pairs[1]})")


def _pairs(img: np.ndarray, flat: np.ndarray, model: np.ndarray, stride: int = 1):
    """Horizontal (every ``stride``-th row) and vertical (every ``stride``-th column) neighbour
    differences, less the ``model``'s difference, and mean levels where both pixels are flat."""
    rows, cols = img[::stride], img[:, ::stride]
    h = flat[::stride, 1:] & flat[::stride, :-1]
    v = flat[1:, ::stride] & flat[:-1, ::stride]
    res_h, res_v = rows - model[::stride], cols - model[:, ::stride]
    diff = np.concatenate([(res_h[:, 1:] - res_h[:, :-1])[h], (res_v[1:] - res_v[:-1])[v]])
    level = np.concatenate([(rows[:, 1:] + rows[:, :-1])[h], (cols[1:] + cols[:-1])[v]]) / 2
    return diff, level


def _stride(shape) -> int:
    """The row and column stride of :func:`_pairs` that keeps ≤ ``MAX_PAIRS`` pairs."""
    return max(1, math.ceil(2 * shape[0] * shape[1] / MAX_PAIRS))


def _box(mask: np.ndarray) -> tuple[slice, slice]:
    """The bounding box (row, column slices) of a bool image's True pixels."""
    rows, cols = np.flatnonzero(mask.any(axis=1)), np.flatnonzero(mask.any(axis=0))
    if rows.size == 0:
        return slice(0, 0), slice(0, 0)
    return slice(rows[0], rows[-1] + 1), slice(cols[0], cols[-1] + 1)


def _smooth(cov: np.ndarray) -> np.ndarray:
    """Pixels where the coverage changes by < ``FLAT`` to each 4-neighbour."""
    pad = np.pad(cov, 1, mode="edge")
    step = np.maximum.reduce([np.abs(pad[1:-1, 2:] - cov), np.abs(pad[1:-1, :-2] - cov),
                              np.abs(pad[2:, 1:-1] - cov), np.abs(pad[:-2, 1:-1] - cov)])
    return step < FLAT


def _spread(diff: np.ndarray) -> float:
    """Pixel variance (DN²) from neighbour differences: (1.4826·MAD)²/2."""
    if diff.size < MIN_PAIRS:
        return math.nan
    mad = np.median(np.abs(diff - np.median(diff)))
    return float((1.4826 * mad) ** 2 / 2)


def _coverage(mk: Marker, rows: slice, cols: slice, psf_sigma: float) -> np.ndarray:
    """The marker's blurred dot coverage (0…1) on an image window, at the pixel centres (one
    quadrature node: enough to tell flat pixels) in float32."""
    shape = (rows.stop - rows.start, cols.stop - cols.start)
    padded = tuple(WINDOW_STEP * math.ceil(n / WINDOW_STEP) for n in shape)
    f32 = lambda v: np.float32(np.asarray(v))
    pose = Pose(f32(mk.pose.x) - np.float32(cols.start), f32(mk.pose.y) - np.float32(rows.start),
                f32(mk.pose.theta))
    cam = Camera(padded, pixel_size=f32(mk.pixel_size), psf_sigma=f32(psf_sigma), quadrature=1)
    cov = render_image(HPCode(mk.n_modules, mk.period, max(mk.id, 0)), pose, cam)
    return np.asarray(cov, float)[:shape[0], :shape[1]]


def _inside_any(shape, windows) -> np.ndarray:
    out = np.zeros(shape, bool)
    for rows, cols, inside, _, _ in windows:
        out[rows, cols] |= inside
    return out


def estimate_noise(image, markers: Sequence[Marker] = (), *,
                   psf_sigma: float = 1.0) -> NoiseEstimate:
    """Estimate the read noise (and, where measurable, the gain) of an image (DN).

    Parameters
    ----------
    image : 2-D gray or RGB(A) image (DN), as given to :func:`hpjax.detect`.
    markers : the image's markers (from :func:`hpjax.detect`); their codes' dot-coloured flat
        areas give the second level. Without markers only the substrate level is used, and
        every pixel pair whose difference is not an outlier counts as flat.
    psf_sigma : PSF σ (px) of the coverage that tells flat pixels inside a code.

    Returns
    -------
    :class:`NoiseEstimate`; ``.camera(markers)`` builds the :class:`hpjax.Camera` for
    :func:`hpjax.refine`. Pixels at the image's full scale (saturated) are left out.
    """
    if np.iscomplexobj(image):
        raise TypeError("estimate_noise expects a real image, got complex values")
    img = as_gray_image(image)
    psf_sigma = check_number(psf_sigma, "psf_sigma", positive=True)
    usable = np.isfinite(img)
    top = full_scale_level(img)
    if top is not None:
        usable &= img < top - 0.5
    substrate = usable.copy()
    dots = np.zeros(img.shape, bool)
    model = np.zeros(img.shape)
    windows = []
    for mk in markers:
        if not isinstance(mk, Marker):
            raise TypeError(f"estimate_noise expects Marker objects, got {type(mk).__name__}")
        if not mk.ok:
            continue
        rows, cols, inside = footprint(img.shape, mk, margin_px=3 * psf_sigma + 1)
        if inside.any():
            cov = _coverage(mk, rows, cols, psf_sigma)
            windows.append((rows, cols, inside, cov, mk.polarity))
    stride = _stride(img.shape)
    d_sub, l_sub = _pairs(img, substrate & ~_inside_any(img.shape, windows), model, stride)
    base = float(np.median(l_sub)) if l_sub.size else float(np.nanmedian(img))
    for rows, cols, inside, cov, polarity in windows:
        flat = inside & _smooth(cov) & usable[rows, cols]
        high = flat & (cov > 0.5)
        if np.sum(high) > 0:
            contrast = abs(float(np.median(img[rows, cols][high])) - base)
            sign = 1.0 if polarity == "bright" else -1.0
            model[rows, cols] = np.where(inside, sign * contrast * cov, 0.0)
        substrate[rows, cols] &= ~inside | (flat & (cov <= 0.5))
        dots[rows, cols] |= high
    d_sub, l_sub = _pairs(img, substrate, model, stride)
    box = _box(dots)  # the dots lie in the codes' windows: their pairs from there alone
    d_dot, l_dot = _pairs(img[box], dots[box], model[box])
    v = (_spread(d_sub), _spread(d_dot))
    levels = (float(np.median(l_sub)) if l_sub.size else math.nan,
              float(np.median(l_dot)) if l_dot.size else math.nan)
    n = (int(d_sub.size), int(d_dot.size))
    gain = None
    if all(np.isfinite(v)) and min(n) >= MIN_GAIN_PAIRS:
        lo, hi = (0, 1) if levels[0] < levels[1] else (1, 0)
        # the variance of a MAD-based variance estimate is ≈ 2.7·v²/n (Gaussian)
        err = math.sqrt(2.7 * (v[lo] ** 2 / n[lo] + v[hi] ** 2 / n[hi]))
        if v[hi] - v[lo] > 4 * err and levels[hi] > levels[lo]:
            gain = (levels[hi] - levels[lo]) / (v[hi] - v[lo])
    if gain is not None:
        read2 = max(v[0] - levels[0] / gain, v[1] - levels[1] / gain, 0.0)
    else:
        finite = [(x, k) for x, k in zip(v, n, strict=True) if np.isfinite(x)]
        if not finite:
            raise ValueError("estimate_noise: too few flat pixel pairs to measure the noise")
        read2 = sum(x * k for x, k in finite) / sum(k for _, k in finite)
    return NoiseEstimate(read_noise=math.sqrt(read2), gain=gain, levels=levels, variances=v,
                         n_pairs=n, shape=tuple(int(s) for s in img.shape))
