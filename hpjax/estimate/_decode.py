"""Reading the module grid at a measured pose: ID bits with a confidence, and a layout check."""

from __future__ import annotations

import warnings

import numpy as np

from ..layout import HPCode, id_bit_columns


def sample_bilinear(image: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Bilinear samples of ``image`` at (x, y) px (pixel centres at integers); NaN outside."""
    image = np.asarray(image)
    rows, cols = image.shape
    x = np.asarray(x, float)
    y = np.asarray(y, float)
    inside = (x >= 0) & (x <= cols - 1) & (y >= 0) & (y <= rows - 1)
    xc = np.clip(x, 0, cols - 1)
    yc = np.clip(y, 0, rows - 1)
    x0 = np.minimum(xc.astype(int), cols - 2 if cols > 1 else 0)  # floor: xc ≥ 0
    y0 = np.minimum(yc.astype(int), rows - 2 if rows > 1 else 0)
    fx, fy = xc - x0, yc - y0
    # gather the four neighbours from the flat image (one index array, offsets 1 and cols)
    flat = image.ravel()
    i00 = y0 * cols + x0
    dx = 1 if cols > 1 else 0
    dy = cols if rows > 1 else 0
    v00, v01 = flat[i00], flat[i00 + dx]
    v10, v11 = flat[i00 + dy], flat[i00 + dy + dx]
    top = v00 + fx * (v01 - v00)
    v = top + fy * (v10 + fx * (v11 - v10) - top)
    return np.where(inside, v, np.nan)


def _bilinear_within(image: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """:func:`sample_bilinear` for points known to lie in [0, cols − 2] × [0, rows − 2] (no
    clipping, no NaN test)."""
    cols = image.shape[1]
    x0 = x.astype(np.intp)  # floor: x ≥ 0
    y0 = y.astype(np.intp)
    fx, fy = x - x0, y - y0
    flat = image.ravel()
    i00 = y0 * cols + x0
    v00, v01 = flat[i00], flat[i00 + 1]
    v10, v11 = flat[i00 + cols], flat[i00 + cols + 1]
    top = v00 + fx * (v01 - v00)
    return top + fy * (v10 + fx * (v11 - v10) - top)


def module_levels(image, n_modules, x, y, theta, module_px, samples: int = 5,
                  extent: float = 0.7, rows: int | None = None) -> np.ndarray:
    """Mean image level over the central ``extent`` (fraction of the side) of every module,
    N×N [row, col] (NaN outside); only the first ``rows`` module rows when given."""
    idx = np.arange(n_modules) - (n_modules - 1) / 2
    off = (np.arange(samples) - (samples - 1) / 2) / samples * extent  # within ±extent/2
    u = (idx[:, None] + off[None, :]) * module_px  # [col, sample] (px)
    v = (idx[:rows, None] + off[None, :]) * module_px  # [row, sample]
    c, s = np.cos(theta), np.sin(theta)
    # separable: [row, col, row sample, col sample]
    px = (x + c * u)[None, :, None, :] - (s * v)[:, None, :, None]
    py = (y + s * u)[None, :, None, :] + (c * v)[:, None, :, None]
    height, width = np.shape(image)
    c0, c1 = np.floor(px.min()) - 1, np.ceil(px.max()) + 2
    r0, r1 = np.floor(py.min()) - 1, np.ceil(py.max()) + 2
    if c0 >= 0 and r0 >= 0 and c1 <= width and r1 <= height:
        # all samples inside: gather from the code's crop (cache-friendly on large images)
        c0, c1, r0, r1 = int(c0), int(c1), int(r0), int(r1)
        crop = np.ascontiguousarray(image[r0:r1, c0:c1], dtype=np.float64)
        return _bilinear_within(crop, px - c0, py - r0).mean(axis=(2, 3))
    return sample_bilinear(image, px, py).mean(axis=(2, 3))


def read_grid(levels: np.ndarray, n_modules: int, polarity: str):
    """Dot-coloured modules (N×N bool) from :func:`module_levels`, and each module's margin.

    The threshold is midway between the medians of the expected dot and background modules of
    an ID-0 layout (the ID row excluded); the margin is |level − threshold| / half-contrast.
    """
    if polarity == "dark":
        levels = -levels
    expected = HPCode(n_modules).modules
    known = np.ones_like(expected)
    known[0, id_bit_columns(n_modules)] = False
    finite = np.isfinite(levels)
    if not finite[known].all():
        return None, None
    dot = np.median(levels[expected & known])
    bg = np.median(levels[~expected & known])
    half = 0.5 * (dot - bg)
    if not half > 0:
        return None, None
    mid = 0.5 * (dot + bg)
    return levels > mid, np.abs(levels - mid) / half


def decode(image, n_modules, x, y, theta, module_px, polarity):
    """ID, ID confidence and layout match of a code at a measured pose.

    Each ID bit is compared with a local threshold, midway between its neighbouring dots (row
    2) and gaps (rows 0–1), so illumination gradients do not flip bits.

    Returns ``(marker_id, id_confidence, layout_match)``: the ID (a missing dot means 1), the
    smallest margin of an ID bit (0…1; ≥ 0.5 is clear), and the fraction of modules, ID bits
    excluded, that agree with the layout. ``(-1, 0.0, 0.0)`` when the grid cannot be read.
    """
    levels = module_levels(image, n_modules, x, y, theta, module_px)
    grid, _ = read_grid(levels, n_modules, polarity)
    if grid is None:
        return -1, 0.0, 0.0
    # the ID bits and their references are averaged over whole modules: their neighbours are
    # gaps, so the whole module holds the dot's signal (≈ 1.4× the SNR of the central 70 %)
    levels = module_levels(image, n_modules, x, y, theta, module_px, extent=1.0, rows=3)
    if polarity == "dark":
        levels = -levels
    cols = np.asarray(id_bit_columns(n_modules), dtype=int).reshape(-1)
    # per bit (vectorised): its neighbouring dots in row 2 and gaps in rows 0–1
    dots = levels[2][cols[:, None] + np.array([-2, 0, 2])]
    gaps = np.concatenate([levels[1][cols[:, None] + np.array([-1, 0, 1])],
                           levels[0][cols[:, None] + np.array([-1, 1])]], axis=1)
    if np.isfinite(dots).all() and np.isfinite(gaps).all():  # median: faster than nanmedian
        dot, gap = np.median(dots, axis=1), np.median(gaps, axis=1)
    else:
        with np.errstate(invalid="ignore"), warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN neighbours: NaN
            dot, gap = np.nanmedian(dots, axis=1), np.nanmedian(gaps, axis=1)
    half = 0.5 * (dot - gap)
    mid = 0.5 * (dot + gap)
    value = levels[0][cols]
    bits = (value < mid).tolist()
    with np.errstate(invalid="ignore", divide="ignore"):
        margins = np.where(half > 0, np.abs(value - mid) / np.where(half > 0, half, 1.0), 0.0)
    marker_id = int(sum(int(b) << i for i, b in enumerate(bits)))
    confidence = float(np.clip(np.min(margins), 0, 1)) if len(cols) else 1.0
    expected = HPCode(n_modules, 1.0, marker_id).modules
    known = np.ones_like(expected)
    known[0, cols] = False
    match = float(np.mean(grid[known] == expected[known]))
    return marker_id, confidence, match
