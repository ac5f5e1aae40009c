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


def _fill_holes(image: np.ndarray) -> tuple[np.ndarray, int]:
    """A component's image with its holes filled (background not 8-connected to the outside,
    as ``regionprops.image_filled``) and its number of 4-connected holes (Euler = 1 − holes)."""
    h, w = image.shape
    padded = np.ones((h + 2, w + 2), bool)  # (np.pad costs more than the labelling here)
    padded[1:-1, 1:-1] = ~image
    background, count = measure.label(padded, connectivity=1, return_num=True)
    if count == 2:  # one hole (a finder ring): filled unless it touches the outside diagonally
        outside = background == background[0, 0]
        hole = (background != 0) & ~outside
        inner = hole[1:-1, 1:-1]  # the hole never reaches the padding
        if any((inner & outside[1 + dr : h + 1 + dr, 1 + dc : w + 1 + dc]).any()
               for dr, dc in ((-1, -1), (-1, 1), (1, -1), (1, 1))):
            return image.copy(), 1
        return image | inner, 1
    outside = measure.label(padded, connectivity=2)
    return image | (outside[1:-1, 1:-1] != outside[0, 0]), count - 1


def _hull_pixels(image: np.ndarray) -> int:
    """Pixels whose centres lie in the convex hull of a 2-D bool image's pixels (taken by
    the mid-points of their sides, as :func:`skimage.morphology.convex_hull_image` does)."""
    rows = np.flatnonzero(image.any(axis=1))
    left = image[rows].argmax(axis=1)
    right = image.shape[1] - 1 - image[rows, ::-1].argmax(axis=1)
    r = np.repeat(rows, 6).astype(float) + np.tile([0, -0.5, 0.5, 0, -0.5, 0.5], len(rows))
    c = (np.repeat(np.stack([left, right], axis=1), 3, axis=1).ravel().astype(float)
         + np.tile([-0.5, 0, 0, 0.5, 0, 0], len(rows)))
    order = np.lexsort((r, c))
    pts = list(zip(c[order].tolist(), r[order].tolist(), strict=True))  # by x, then y

    def chain(points):  # monotone chain (Andrew): one side of the hull
        out: list[tuple[float, float]] = []
        for q in points:
            while len(out) >= 2 and ((out[-1][0] - out[-2][0]) * (q[1] - out[-2][1])
                                     - (out[-1][1] - out[-2][1]) * (q[0] - out[-2][0])) <= 0:
                out.pop()
            out.append(q)
        return out

    hull = np.array(chain(pts)[:-1] + chain(pts[::-1])[:-1])  # (x, y), counter-clockwise
    if len(hull) < 3:
        return int(image.sum())
    # per pixel row: the hull's x-extent there, from every edge crossing that row
    x0, y0 = hull.T
    x1, y1 = np.roll(x0, -1), np.roll(y0, -1)
    row = np.arange(image.shape[0])[:, None].astype(float)
    dy = y1 - y0
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (row - y0) / dy
        x = x0 + t * (x1 - x0)
    crossing = (dy != 0) & (t >= 0) & (t <= 1)
    lo = np.where(crossing, x, np.inf).min(axis=1)
    hi = np.where(crossing, x, -np.inf).max(axis=1)
    count = np.floor(hi + 1e-9) - np.ceil(lo - 1e-9) + 1
    return int(np.clip(np.where(np.isfinite(count), count, 0), 0, None).sum())


def _pixels_of(labels: np.ndarray, wanted: np.ndarray):
    """Rows, columns and labels of the pixels of the wanted labels (bool per label), in raster
    order."""
    rr, cc = np.nonzero(wanted[labels])
    return rr, cc, labels[rr, cc]


def _bounding_boxes(n: int, rr, cc, ll) -> list[tuple[int, ...]]:
    """(label, r0, c0, r1, c1) of each label (< n) among pixels (rr, cc) labelled ``ll``, in
    label order: the ``bbox`` of :func:`skimage.measure.regionprops`, in one pass."""
    if not len(rr):
        return []
    big = np.iinfo(np.intp).max
    r0, c0 = np.full(n, big), np.full(n, big)
    r1, c1 = np.full(n, -1), np.full(n, -1)
    np.minimum.at(r0, ll, rr)
    np.minimum.at(c0, ll, cc)
    np.maximum.at(r1, ll, rr)
    np.maximum.at(c1, ll, cc)
    found = np.flatnonzero(r1 >= 0)
    return list(zip(found.tolist(), r0[found].tolist(), c0[found].tolist(),
                    (r1[found] + 1).tolist(), (c1[found] + 1).tolist(), strict=True))


def _finders_in(binary: np.ndarray, polarity: str, min_module: float, max_module: float,
                quick: bool = False):
    labels = measure.label(binary, connectivity=2)
    areas = np.bincount(labels.ravel())
    min_area = 24 * min_module**2 * 0.5
    max_filled = 49 * max_module**2 * 1.5
    # region properties only for rings of a plausible area (cheap bincount first): clutter
    # and noise make tens of thousands of components
    ring_labels = np.flatnonzero((areas >= min_area) & (areas <= max_filled))
    ring_labels = ring_labels[ring_labels > 0]
    keep = np.zeros(len(areas), bool)
    keep[ring_labels] = True
    rr, cc, ll = _pixels_of(labels, keep)  # the plausible rings' pixels
    if quick and len(ring_labels):
        # a ring's centroid lies on its core (another component): vectorised, before the
        # per-region work
        cy = np.bincount(ll, rr, len(areas))[ring_labels] / areas[ring_labels]
        cx = np.bincount(ll, cc, len(areas))[ring_labels] / areas[ring_labels]
        inner = labels[np.rint(cy).astype(int), np.rint(cx).astype(int)]
        keep[ring_labels[(inner == 0) | (inner == ring_labels)]] = False
        on_ring = keep[ll]
        rr, cc, ll = rr[on_ring], cc[on_ring], ll[on_ring]
    out = []
    for label, r0, c0, r1, c1 in _bounding_boxes(len(areas), rr, cc, ll):
        h, w = r1 - r0, c1 - c0
        if not 0.5 < h / w < 2.0:
            continue
        if quick and labels[(r0 + r1) // 2, (c0 + c1) // 2] in (0, label):
            continue  # no core at the bbox centre: skip the costly hole filling
        # (the helpers give regionprops' area_filled, euler_number, area_convex, cheaper)
        area = int(areas[label])
        filled_img, holes = _fill_holes(labels[r0:r1, c0:c1] == label)
        filled = int(filled_img.sum())
        if filled > max_filled or filled <= area:  # no hole
            continue
        ring_frac = area / filled
        if not 0.25 < ring_frac < 0.8 or holes != 1:  # Euler number 0
            continue
        # a square ring: its filled region is convex
        if filled < 0.7 * h * w and filled / _hull_pixels(filled_img) < 0.7:
            continue  # (the hull lies in the bounding box: the first test is cheap)
        fy, fx = np.argwhere(filled_img).mean(axis=0) + (r0, c0)
        iy, ix = int(round(fy)), int(round(fx))
        if not (0 <= iy < labels.shape[0] and 0 <= ix < labels.shape[1]):
            continue
        core_label = labels[iy, ix]
        if core_label == 0 or core_label == label:
            continue
        core_frac = areas[core_label] / filled
        if not 0.05 < core_frac < 0.45:
            continue
        # a threshold bias δ grows the outer side (7m + 2δ) and shrinks the hole (5m − 2δ):
        # their mean side, 6m, does not depend on it
        module = (math.sqrt(filled) + math.sqrt(max(filled - area, 0.0))) / 12.0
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
    quick: bool = False,
) -> list[Finder]:
    """Finder candidates of either (or the given) polarity in a 2-D float image.

    The image is smoothed by ``smoothing`` px (Gaussian σ; None chooses it from the image's
    noise, see :func:`auto_smoothing`), thresholded against its local mean at each of
    ``background_scales`` (px, Gaussian σ), and the ring-with-core components of each binary
    image are kept; duplicates across scales are merged. ``quick`` skips, before the costly
    hole filling, components whose centroid or bounding-box centre is not on another
    component (a core).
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
            found.extend(_finders_in(binary, pol, min_module, max_module, quick))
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


def reduce_image(image: np.ndarray, factor: int, average: bool = False):
    """A reduced 2-D image and the image coordinate (px) of its pixel 0.

    Every ``factor``-th pixel (point samples, a view: cheap, keeps the pixel noise) or, with
    ``average``, the means of ``factor``² blocks (one pass over the image, noise / factor).
    Reduced pixel i lies at image pixel ``factor·i + offset``.
    """
    f = int(factor)
    if not average:
        return image[f // 2 :: f, f // 2 :: f], float(f // 2)
    r, c = image.shape[0] // f * f, image.shape[1] // f * f
    rows = sum(image[i:r:f, :c] for i in range(f))
    return sum(rows[:, j::f] for j in range(f)) / f**2, (f - 1) / 2


def active_boxes(image: np.ndarray, tile: int = 16, contrast: float = 2.0,
                 max_fraction: float = 0.5) -> list[tuple[slice, slice]]:
    """Regions of interest (row, col slices) of a 2-D image: the tiles (``tile`` px square)
    whose intensity std exceeds ``contrast`` × the 10th percentile of all tiles' std (the
    noise floor of the flat areas), grown by one tile and merged into boxes. The whole image
    when more than ``max_fraction`` of the tiles are active, or when it is smaller than 3 tiles.
    """
    rows, cols = image.shape
    nr, nc = rows // tile, cols // tile
    whole = [(slice(0, rows), slice(0, cols))]
    if nr < 3 or nc < 3:
        return whole

    def tile_sums(a):  # the last tile row / column takes the remainder
        t = a[: nr * tile].reshape(nr, tile, cols).sum(axis=1)  # rows first: fast
        if rows > nr * tile:
            t[-1] += a[nr * tile :].sum(axis=0)
        b = t[:, : nc * tile].reshape(nr, nc, tile).sum(axis=2)
        if cols > nc * tile:
            b[:, -1] += t[:, nc * tile :].sum(axis=1)
        return b

    counts = np.full(nr, float(tile))
    counts[-1] += rows - nr * tile
    ccounts = np.full(nc, float(tile))
    ccounts[-1] += cols - nc * tile
    n = counts[:, None] * ccounts[None, :]
    a = np.ascontiguousarray(image, dtype=np.float64)  # a strided view: copied once
    mean = tile_sums(a) / n
    std = np.sqrt(np.maximum(tile_sums(a * a) / n - mean**2, 0.0))
    floor = np.percentile(std, 10)
    active = morphology.dilation(std > contrast * floor, np.ones((3, 3), bool))
    if active.mean() > max_fraction:
        return whole
    boxes = []
    labels = measure.label(active, connectivity=2)
    n_labels = int(labels.max()) + 1
    for _, r0, c0, r1, c1 in _bounding_boxes(n_labels,
                                             *_pixels_of(labels, np.arange(n_labels) > 0)):
        boxes.append((slice(r0 * tile, rows if r1 == nr else r1 * tile),
                      slice(c0 * tile, cols if c1 == nc else c1 * tile)))
    return boxes


def find_finders_reduced(
    small: np.ndarray,
    factor: int,
    offset: float,
    boxes: list[tuple[slice, slice]],
    *,
    polarity: str | None = None,
    background_scales: tuple[float, ...] = (3.0,),
    min_module: float = 1.5,
) -> list[Finder]:
    """Finder candidates of a reduced image (:func:`reduce_image`), in full-image px.

    Searched without smoothing, only within ``boxes`` (row, col slices of ``small``), with
    local-mean scales ``background_scales`` and the smallest module ``min_module``, both in
    reduced px.
    """
    f = int(factor)
    found: list[Finder] = []
    for rs, cs in boxes:
        part = small[rs, cs]
        if min(part.shape) < 16:
            continue
        for k in find_finders(part, polarity=polarity, min_module=min_module, smoothing=0.0,
                              background_scales=background_scales, quick=True):
            found.append(dataclasses.replace(
                k, x=f * (k.x + cs.start) + offset, y=f * (k.y + rs.start) + offset,
                module=f * k.module))
    return found


def coarse_codes_reduced(
    image: np.ndarray,
    factor: int,
    *,
    average: bool = False,
    polarity: str | None = None,
    n_modules: int | None = None,
    min_module: float = 2.25,
    background_scales: tuple[float, ...] = (3.0, 8.0),
) -> tuple[list[CoarseCode], float | None]:
    """Validated triples found on a reduced image (:func:`reduce_image`), in full-image px.

    The search covers the :func:`active_boxes` (for point samples, from every 3f-th pixel); the
    local-mean scales (reduced px) are tried in turn until one gives a triple. Only a search
    whose every triple has modules of ≥ ``min_module`` reduced px (every crossing of a finder
    ring then holds ≥ 2 samples), and which leaves no finder of that size unpaired (a code
    found at full resolution only), is trusted; anything else returns no codes so that the
    caller searches the full image. The second value is the module (px) of triples rejected
    as too small (None otherwise): a hint that coarser reductions cannot work either.
    """
    f = int(factor)
    image = np.asarray(image)
    small, offset = reduce_image(image, f, average)
    if average:
        boxes = active_boxes(small)
    else:  # from every 3f-th pixel: its sample j is sample 3j of the f grid (tiles 18² px)
        boxes = [(slice(3 * r.start, 3 * r.stop), slice(3 * c.start, 3 * c.stop))
                 for r, c in active_boxes(image[f // 2 :: 3 * f, f // 2 :: 3 * f], tile=6)]
    for scale in background_scales:
        finders = find_finders_reduced(small, f, offset, boxes, polarity=polarity,
                                       background_scales=(scale,))
        codes = group_triples(finders, n_modules=n_modules)
        if not codes:
            continue
        module = float(np.median([c.module for c in codes]))
        if min(c.module for c in codes) < min_module * f:
            return [], module
        used = {id(k) for c in codes for k in c.finders}
        if any(id(k) not in used and abs(k.module / module - 1) < 0.3 for k in finders):
            return [], None
        return codes, None
    return [], None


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
        a = (p.x - c.x, p.y - c.y)  # plain floats: this loop runs n³ times
        b = (q.x - c.x, q.y - c.y)
        if a[0] * b[1] - a[1] * b[0] < 0:
            a, b, p, q = b, a, q, p
        la, lb = math.hypot(*a), math.hypot(*b)
        if la == 0 or lb == 0:
            continue
        side_err = abs(la - lb) / (0.5 * (la + lb))
        if side_err > side_tol:
            continue
        cosang = (a[0] * b[0] + a[1] * b[1]) / (la * lb)
        ang_err = abs(math.asin(min(max(cosang, -1.0), 1.0)))
        if ang_err > angle_tol:
            continue
        mean_module = (c.module + p.module + q.module) / 3
        if max(abs(m / mean_module - 1) for m in (c.module, p.module, q.module)) > module_tol:
            continue
        d = 0.5 * (la + lb)
        n_est = d / mean_module + FINDER_SIZE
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
