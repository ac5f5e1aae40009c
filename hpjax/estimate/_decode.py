"""Reading the module grid at a measured pose: ID bits with a confidence, and a layout check."""

from __future__ import annotations

import dataclasses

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


ID_ERROR_THRESHOLD = 1e-2
"""Largest probability that a decoded ID is wrong for a marker to keep status "ok" (above it:
"id-uncertain", the pose still reported)."""
OUTLIER_SIGMAS = 6.0
"""An ID bit whose level lies between the dot and the gap model, beyond this many σ of both, is
unreadable (probability ½ of either value)."""


@dataclasses.dataclass(frozen=True)
class IdReading:
    """The ID read at a measured pose.

    marker_id : the ID (a removed dot means 1); −1 when the grid cannot be read.
    error_probability : probability that the ID is wrong, from each bit's likelihood ratio
        between a present dot (the dots' level there) and a removed one (the gaps' level),
        with the Gaussian noise of the code's own module levels.
    confidence : smallest margin of an ID bit from its threshold, in half-contrasts (0…1).
    layout_match : fraction of modules, ID bits excluded, that agree with the layout.
    noise : rms std of one whole-module level (DN) of the code's gaps and dots.
    """

    marker_id: int
    error_probability: float
    confidence: float
    layout_match: float
    noise: float


def _module_noise(levels: np.ndarray, n_modules: int) -> tuple[float, float]:
    """Stds (DN) of one whole-module level of a gap and of a dot, from the code's own modules
    (N×N levels): each gap of odd row and column against the mean of its 4 neighbouring gaps,
    each lattice dot against its 4 nearest dots (robust: MAD; finders and ID row excluded)."""
    known = np.ones((n_modules, n_modules), bool)
    for r0, c0 in ((0, 0), (0, n_modules - 8), (n_modules - 8, 0)):
        known[r0 : r0 + 8, c0 : c0 + 8] = False  # finders and their quiet borders
    known[:2] = False  # the ID row and its gaps

    def spread(r, c, step):
        inner = (r >= step) & (r < n_modules - step) & (c >= step) & (c < n_modules - step)
        r, c = r[inner], c[inner]
        ok = (known[r, c] & known[r - step, c] & known[r + step, c] & known[r, c - step]
              & known[r, c + step])
        r, c = r[ok], c[ok]
        e = levels[r, c] - (levels[r - step, c] + levels[r + step, c] + levels[r, c - step]
                            + levels[r, c + step]) / 4
        e = e[np.isfinite(e)]
        if len(e) < 8:
            return np.nan
        return float(1.4826 * np.median(np.abs(e - np.median(e))) / np.sqrt(1.25))

    rows, cols = np.indices((n_modules, n_modules))
    odd = (rows % 2 == 1) & (cols % 2 == 1)
    even = (rows % 2 == 0) & (cols % 2 == 0)
    return spread(rows[odd], cols[odd], 1), spread(rows[even], cols[even], 2)


def _plane_at(levels, rows, cols, at_cols):
    """A plane a + b·row + c·col fitted to ``levels[rows, cols]`` (twice: the second time
    without the residuals beyond 3 robust σ), evaluated at row 0 of ``at_cols``; and the
    number of levels used and the robust std of the levels about the plane. NaN where too few
    levels are finite."""
    v = levels[rows, cols]
    ok = np.isfinite(v)
    design = np.stack([np.ones(len(v)), rows, cols], axis=1).astype(float)
    for _ in range(2):
        if ok.sum() < 6:
            return np.full(len(at_cols), np.nan), 0, np.nan
        coef = np.linalg.lstsq(design[ok], v[ok], rcond=None)[0]
        res = np.where(ok, v - design @ coef, np.nan)
        mad = 1.4826 * np.nanmedian(np.abs(res - np.nanmedian(res)))
        ok = ok & (np.abs(np.nan_to_num(res, nan=np.inf)) <= 3 * mad + 1e-12)
    return coef[0] + coef[2] * np.asarray(at_cols, float), int(ok.sum()), float(mad)


def _wide_references(n: int) -> tuple[tuple[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]]:
    """(rows, cols) of reference dots and gaps for a small code: the ID side's (rows 0–6
    between the top finders) and the first rows below the finders across the whole width
    (dots of row 8, gaps of rows 7 and 9)."""
    between = np.arange(8, n - 8)
    dots = [(r, c) for r in (2, 4, 6) for c in between if c % 2 == 0]
    dots += [(8, c) for c in range(0, n, 2)]
    gaps = [(0, c) for c in between if c % 2] + [(1, c) for c in between]
    gaps += [(7, c) for c in range(n)] + [(9, c) for c in range(1, n, 2)]
    (rd, cd), (rg, cg) = np.array(dots).T, np.array(gaps).T
    return (rd, cd), (rg, cg)


def read_id(image, n_modules, x, y, theta, module_px, polarity) -> IdReading:
    """ID, its error probability, confidence and layout match of a code at a measured pose
    (module levels averaged over whole modules).

    Each ID bit (row 0) is compared with two references at its place: planes fitted to the
    ID side's dots (rows 2 and 4) and gaps (rows 0–1), so illumination gradients do not flip
    bits; the bit is the likelier of the two Gaussian models (noise from the code's own gaps
    and dots, the planes' own variance included).
    """
    # whole modules: a dot's neighbours are gaps, so the whole module holds its signal (≈ 1.4×
    # the SNR of the central 70 %)
    levels = module_levels(image, n_modules, x, y, theta, module_px, extent=1.0)
    grid, _ = read_grid(levels, n_modules, polarity)
    if grid is None:
        return IdReading(-1, 1.0, 0.0, 0.0, np.nan)
    if polarity == "dark":
        levels = -levels
    cols = np.asarray(id_bit_columns(n_modules), dtype=int).reshape(-1)
    # references at each bit: planes through the ID side's dots (rows 2–4) and gaps (rows
    # 0–1), fitted robustly (illumination gradients; a few references' noise, not 3 or 5)
    span = np.arange(8, n_modules - 8)
    r_dot, c_dot = np.meshgrid([2, 4], span[span % 2 == 0], indexing="ij")
    gap_cells = [(0, c) for c in span if c % 2] + [(1, c) for c in span]
    r_gap, c_gap = np.array(gap_cells).T
    dot, n_dot, e_dot = _plane_at(levels, r_dot.ravel(), c_dot.ravel(), cols)
    gap, n_gap, e_gap = _plane_at(levels, r_gap, c_gap, cols)
    if n_dot == 0 or n_gap == 0:  # a small code (N < 25): too few references beside its bits
        (r_dot, c_dot), (r_gap, c_gap) = _wide_references(n_modules)
        dot, n_dot, e_dot = _plane_at(levels, r_dot, c_dot, cols)
        gap, n_gap, e_gap = _plane_at(levels, r_gap, c_gap, cols)
    half = 0.5 * (dot - gap)
    mid = 0.5 * (dot + gap)
    value = levels[0][cols]
    # a floor of 5 % of the contrast: the models' own error (blur, spill of neighbouring dots)
    known = half[np.isfinite(half)]  # none where the reference planes fail (clipped codes)
    contrast = float(np.median(2 * known)) if known.size else 0.0
    floor = max(0.05 * contrast, 1e-12) if contrast > 0 else np.inf
    # the module noise from the code's own lattice, else (small codes) from the references'
    # scatter about their planes
    s_gap, s_dot = (max(v if np.isfinite(v) else e, floor) if np.isfinite(v) or np.isfinite(e)
                    else np.inf for v, e in zip(_module_noise(levels, n_modules), (e_gap, e_dot),
                                                strict=True))
    var_dot = s_dot**2 * (1 + 3.0 / max(n_dot, 1))  # a plane's value: ≈ 3/n of one level's
    var_gap = s_gap**2 * (1 + 3.0 / max(n_gap, 1))
    sigma = float(np.sqrt(0.5 * (s_gap**2 + s_dot**2)))
    with np.errstate(invalid="ignore", divide="ignore"):
        # log-likelihood ratio removed : present (a bit of 1 : 0)
        llr = (0.5 * ((value - dot) ** 2 / var_dot - (value - gap) ** 2 / var_gap)
               + 0.5 * np.log(var_dot / var_gap))
        # a level between the models and beyond OUTLIER_SIGMAS of both (damage, dust) fits
        # neither: unreadable (beyond the gaps' side or the dots' it is clearly read)
        between = ((value - gap > OUTLIER_SIGMAS * np.sqrt(var_gap))
                   & (dot - value > OUTLIER_SIGMAS * np.sqrt(var_dot)))
        llr = np.where(np.isfinite(llr) & (half > 0) & ~between, llr, 0.0)
        margins = np.where(half > 0, np.abs(value - mid) / np.where(half > 0, half, 1.0), 0.0)
    bits = (llr > 0).tolist()
    # P(ID wrong) = 1 − Π_b P(bit b right), P(bit right) = sigmoid(|LLR|)
    log_right = -np.logaddexp(0.0, -np.abs(llr)).sum()
    error = float(-np.expm1(log_right))
    marker_id = int(sum(int(b) << i for i, b in enumerate(bits)))
    confidence = float(np.clip(np.min(margins), 0, 1)) if len(cols) else 1.0
    expected = HPCode(n_modules, 1.0, marker_id).modules
    known = np.ones_like(expected)
    known[0, cols] = False
    match = float(np.mean(grid[known] == expected[known]))
    return IdReading(marker_id, error, confidence, match, float(sigma))


def decode(image, n_modules, x, y, theta, module_px, polarity):
    """``(marker_id, id_confidence, layout_match)`` of :func:`read_id` (``(-1, 0.0, 0.0)`` when
    the grid cannot be read)."""
    r = read_id(image, n_modules, x, y, theta, module_px, polarity)
    return r.marker_id, r.confidence, r.layout_match
