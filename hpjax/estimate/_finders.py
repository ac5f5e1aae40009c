"""Coarse detection (host side): finder patterns → validated triples → rough code poses.

Built from scikit-image blocks: Gaussian smoothing, local-mean thresholding, connected-component
labelling and region properties. A finder is a dot-coloured ring with exactly one hole holding a
dot-coloured core, with the ring/core/filled-area ratios of the 1:1:3:1:1 pattern (24 : 9 : 49
modules²). Triples are validated by geometry: a right angle, equal sides, consistent module
sizes, and a finder spacing giving an odd N ≥ 17 modules.
"""

from __future__ import annotations

import dataclasses
import itertools
import math

import numpy as np
from skimage import filters, measure, morphology

from ..layout import FINDER_SIZE


@dataclasses.dataclass(frozen=True)
class Finder:
    """A finder candidate: centre (px), module size (px), polarity, and a shape score (0 best)."""

    x: float
    y: float
    module: float
    polarity: str
    score: float


@dataclasses.dataclass(frozen=True)
class CoarseCode:
    """A validated finder triple: rough pose and size of one code."""

    x: float
    y: float
    theta: float
    module: float
    n_modules: int
    polarity: str
    finders: tuple[Finder, Finder, Finder]  # corner, right, bottom
    score: float

    @property
    def pixel_period(self) -> float:
        return 2 * self.module


def _despeckle(binary: np.ndarray, size: int) -> np.ndarray:
    """Fill holes and drop specks of at most ``size`` px (noise would break the rings)."""
    try:  # scikit-image ≥ 0.26
        binary = morphology.remove_small_holes(binary, max_size=size)
        return morphology.remove_small_objects(binary, max_size=size)
    except TypeError:
        binary = morphology.remove_small_holes(binary, area_threshold=size)
        return morphology.remove_small_objects(binary, min_size=size + 1)


def _finders_in(binary: np.ndarray, polarity: str, min_module: float, max_module: float):
    labels = measure.label(binary, connectivity=2)
    areas = np.bincount(labels.ravel())
    min_area = 24 * min_module**2 * 0.5
    max_filled = 49 * max_module**2 * 1.5
    # region properties only for rings of a plausible area (cheap bincount first): clutter
    # and noise make tens of thousands of components
    ring_labels = np.flatnonzero((areas >= min_area) & (areas <= max_filled))
    ring_labels = ring_labels[ring_labels > 0]
    candidates = np.where(np.isin(labels, ring_labels), labels, 0)
    out = []
    for p in measure.regionprops(candidates):
        r0, c0, r1, c1 = p.bbox
        h, w = r1 - r0, c1 - c0
        if not 0.5 < h / w < 2.0:
            continue
        filled = p.area_filled
        if filled > max_filled or filled <= p.area:  # no hole
            continue
        ring_frac = p.area / filled
        if not 0.25 < ring_frac < 0.8 or p.euler_number != 0:
            continue
        # a square ring: its filled region is convex
        filled_img = p.image_filled
        if filled / p.area_convex < 0.7:
            continue
        fy, fx = np.argwhere(filled_img).mean(axis=0) + (r0, c0)
        iy, ix = int(round(fy)), int(round(fx))
        if not (0 <= iy < labels.shape[0] and 0 <= ix < labels.shape[1]):
            continue
        core_label = labels[iy, ix]
        if core_label == 0 or core_label == p.label:
            continue
        core_frac = areas[core_label] / filled
        if not 0.05 < core_frac < 0.45:
            continue
        # a threshold bias δ grows the outer side (7m + 2δ) and shrinks the hole (5m − 2δ):
        # their mean side, 6m, does not depend on it
        module = (math.sqrt(filled) + math.sqrt(max(filled - p.area, 0.0))) / 12.0
        window = labels[r0:r1, c0:c1] == core_label
        ky, kx = np.argwhere(window).mean(axis=0) + (r0, c0)
        if math.hypot(ky - fy, kx - fx) > module:
            continue
        if not min_module <= module <= max_module:
            continue
        score = abs(ring_frac - 24 / 49) + abs(core_frac - 9 / 49)
        out.append(Finder(float(fx), float(fy), module, polarity, float(score)))
    return out


def noise_to_range(image: np.ndarray) -> float:
    """Robust pixel-noise std over the 1–99 % intensity range (0 for a noise-free image).

    The noise is the median absolute horizontal difference / (√2·0.6745), which flat areas
    dominate in images of a code.
    """
    img = np.asarray(image, dtype=np.float64)
    lo, hi = np.percentile(img, [1, 99])
    if not hi > lo:
        return 0.0
    sigma = np.median(np.abs(np.diff(img, axis=1))) / (np.sqrt(2) * 0.6745)
    return float(sigma / (hi - lo))


def auto_smoothing(image: np.ndarray) -> float:
    """Pre-smoothing σ (px) for the finder search: none for clean images, more when noisy."""
    r = noise_to_range(image)
    return 0.0 if r < 0.02 else (1.0 if r < 0.08 else 2.0)


def find_finders(
    image: np.ndarray,
    *,
    polarity: str | None = None,
    min_module: float = 1.5,
    max_module: float = 60.0,
    smoothing: float | None = None,
    background_scales: tuple[float, ...] = (3.0, 8.0, 24.0),
) -> list[Finder]:
    """Finder candidates of either (or the given) polarity in a 2-D float image.

    The image is smoothed by ``smoothing`` px (Gaussian σ; None chooses it from the image's
    noise, see :func:`auto_smoothing`), thresholded against its local mean at each of
    ``background_scales`` (px, Gaussian σ), and the ring-with-core components of each binary
    image are kept; duplicates across scales are merged.
    """
    img = np.asarray(image, dtype=np.float64)
    if smoothing is None:
        smoothing = auto_smoothing(img)
    if smoothing > 0:
        img = filters.gaussian(img, sigma=smoothing, preserve_range=True)
    polarities = ("bright", "dark") if polarity is None else (polarity,)
    found: list[Finder] = []
    for scale in background_scales:
        local = filters.gaussian(img, sigma=scale, preserve_range=True)
        for pol in polarities:
            binary = img > local if pol == "bright" else img < local
            if smoothing > 0:  # noisy: break thin noise bridges, fill specks
                binary = _despeckle(morphology.opening(binary, morphology.disk(1)), 6)
            found.extend(_finders_in(binary, pol, min_module, max_module))
    # merge duplicates (same polarity, centres within one module): keep the best-scored
    found.sort(key=lambda f: f.score)
    kept: list[Finder] = []
    for f in found:
        if not any(
            k.polarity == f.polarity and math.hypot(k.x - f.x, k.y - f.y) < max(k.module, f.module)
            for k in kept
        ):
            kept.append(f)
    return kept


def nearest_code_size(n_est: float) -> int:
    """The odd size N ≥ 17 nearest to ``n_est``."""
    return max(17, 2 * round((n_est - 1) / 2) + 1)


def group_triples(
    finders: list[Finder],
    *,
    n_modules: int | None = None,
    angle_tol: float = math.radians(6.0),
    side_tol: float = 0.08,
    module_tol: float = 0.3,
) -> list[CoarseCode]:
    """Validated, disjoint finder triples, best first.

    A triple (corner C, right R, bottom B) needs CR ⟂ CB within ``angle_tol`` with CB the +90°
    (clockwise on screen) rotation of CR, |CR| = |CB| within ``side_tol``, module sizes within
    ``module_tol`` of their mean, and (|CR|/module + 7) within 1.6 modules (+6 %) of an odd size
    ≥ 17 (or of ``n_modules`` when given). The size is provisional: the finder module estimate
    is good to a few %, so :func:`detect` re-derives N from the finder spacing and the measured
    lattice period.
    """
    candidates = []
    for c, p, q in itertools.permutations(finders, 3):
        if id(p) > id(q) or not (c.polarity == p.polarity == q.polarity):
            continue
        a = np.array([p.x - c.x, p.y - c.y])
        b = np.array([q.x - c.x, q.y - c.y])
        if a[0] * b[1] - a[1] * b[0] < 0:
            a, b, p, q = b, a, q, p
        la, lb = np.hypot(*a), np.hypot(*b)
        if la == 0 or lb == 0:
            continue
        side_err = abs(la - lb) / (0.5 * (la + lb))
        if side_err > side_tol:
            continue
        cosang = float(a @ b) / (la * lb)
        ang_err = abs(math.asin(np.clip(cosang, -1, 1)))
        if ang_err > angle_tol:
            continue
        mods = np.array([c.module, p.module, q.module])
        if np.max(np.abs(mods / mods.mean() - 1)) > module_tol:
            continue
        d = 0.5 * (la + lb)
        n_est = d / mods.mean() + FINDER_SIZE
        n = nearest_code_size(n_est) if n_modules is None else int(n_modules)
        if abs(n_est - n) > 1.6 + 0.06 * n:
            continue
        module = d / (n - FINDER_SIZE)
        theta_a = math.atan2(a[1], a[0])
        theta_b = math.atan2(b[1], b[0]) - math.pi / 2
        theta = math.atan2(math.sin(theta_a) + math.sin(theta_b),
                           math.cos(theta_a) + math.cos(theta_b))
        # centre: midpoint of right and bottom finders, averaged with the corner's projection
        half = (n - FINDER_SIZE) / 2 * module
        ct, st = math.cos(theta), math.sin(theta)
        cx_c = c.x + half * (ct - st)
        cy_c = c.y + half * (st + ct)
        cx = (0.5 * (p.x + q.x) * 2 + cx_c) / 3
        cy = (0.5 * (p.y + q.y) * 2 + cy_c) / 3
        score = side_err + ang_err + abs(n_est - n) / n + c.score + p.score + q.score
        candidates.append(
            CoarseCode(cx, cy, theta, module, n, c.polarity, (c, p, q), float(score))
        )
    candidates.sort(key=lambda t: t.score)
    used: set[int] = set()
    out = []
    for t in candidates:
        ids = {id(f) for f in t.finders}
        if ids & used:
            continue
        used |= ids
        out.append(t)
    return out
