"""Reading the module grid at a measured pose: ID bits with a confidence, and a layout check."""

from __future__ import annotations

import dataclasses
import functools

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
    """Dot-coloured modules (N×N bool) from :func:`module_levels`, and each module's margin
    (None, None when fewer than half the known modules are inside the image).

    The threshold is midway between the medians of the expected dot and background modules of
    an ID-0 layout (the ID row excluded); the margin is |level − threshold| / half-contrast.
    """
    if polarity == "dark":
        levels = -levels
    expected = HPCode(n_modules).modules
    known = np.ones_like(expected)
    known[0, id_bit_columns(n_modules)] = False
    finite = np.isfinite(levels)
    if finite[known].mean() < 0.5:  # (a code cut by the frame: its modules inside are read)
        return None, None
    dot = np.median(levels[expected & known & finite])
    bg = np.median(levels[~expected & known & finite])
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
    layout_match : fraction of modules, ID bits excluded, that agree with the layout (of those
        inside the image).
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

    def spread(index):
        centre, neighbours = index
        e = levels.ravel()[centre] - levels.ravel()[neighbours].sum(axis=0) / 4
        e = e[np.isfinite(e)]
        if len(e) < 8:
            return np.nan
        return float(1.4826 * np.median(np.abs(e - np.median(e))) / np.sqrt(1.25))

    gaps, dots = _noise_neighbours(n_modules)
    return spread(gaps), spread(dots)


@functools.lru_cache(maxsize=64)
def _noise_neighbours(n_modules: int):
    """For :func:`_module_noise`: flat indices of the gaps of odd row and column and of the
    lattice dots (even row and column) whose 4 neighbours of the same kind (1 and 2 modules
    away) are all known modules, and of those neighbours (4, k)."""
    n = n_modules
    known = np.ones((n, n), bool)
    for r0, c0 in ((0, 0), (0, n - 8), (n - 8, 0)):
        known[r0 : r0 + 8, c0 : c0 + 8] = False  # finders and their quiet borders
    known[:2] = False  # the ID row and its gaps
    rows, cols = np.indices((n, n))

    def index(parity, step):
        sel = (rows % 2 == parity) & (cols % 2 == parity)
        r, c = rows[sel], cols[sel]
        inner = (r >= step) & (r < n - step) & (c >= step) & (c < n - step)
        r, c = r[inner], c[inner]
        ok = (known[r, c] & known[r - step, c] & known[r + step, c] & known[r, c - step]
              & known[r, c + step])
        r, c = r[ok], c[ok]
        neighbours = np.stack([(r - step) * n + c, (r + step) * n + c, r * n + c - step,
                               r * n + c + step])
        return r * n + c, neighbours

    return index(1, 1), index(0, 2)


def _edge_neighbours(grid: np.ndarray) -> np.ndarray:
    """Dot-coloured edge neighbours of every module (N×N counts; outside the code: none)."""
    g = np.pad(grid.astype(float), 1)
    n = grid.shape[0]

    def at(dr, dc):
        return g[1 + dr : 1 + dr + n, 1 + dc : 1 + dc + n]

    return at(-1, 0) + at(1, 0) + at(0, -1) + at(0, 1)


REFERENCE_ROWS = 9
"""Module rows (from the ID row) whose known modules are the ID bits' references."""


def _design(r, c, dot, edge_neighbours):
    """Rows of the reference model's design matrix: 1, r, c, dot, dot·r, dot·c, n_edge."""
    one = np.ones(len(r))
    return np.stack([one, r, c, dot, dot * r, dot * c, edge_neighbours], axis=1).astype(float)


@functools.lru_cache(maxsize=64)
def _reference_design(n_modules: int, bit_cols: tuple[int, ...]):
    """For :func:`_reference_model`: rows, columns, dot flags and design matrix of the known
    modules of rows 0…8 (finders, their quiet borders, the ID bits and the modules touching
    an ID bit left out), read-only."""
    n = n_modules
    layout = HPCode(n).modules
    use = np.zeros((n, n), bool)
    use[:REFERENCE_ROWS] = True
    for r0, c0 in ((0, 0), (0, n - 8), (n - 8, 0)):
        use[r0 : r0 + 8, c0 : c0 + 8] = False  # finders and their quiet borders
    for c in bit_cols:
        use[:2, max(c - 1, 0) : c + 2] = False  # the bits and the modules touching them
    rows, cols = np.nonzero(use)
    dots = layout[rows, cols].astype(float)
    x = _design(rows, cols, dots, _edge_neighbours(layout)[rows, cols])
    for a in (rows, cols, dots, x):
        a.flags.writeable = False
    return rows, cols, dots, x


def _reference_model(levels: np.ndarray, n_modules: int, bit_cols: np.ndarray):
    """The two models of every ID bit, fitted to the known modules near the ID row.

    The known modules of rows 0…8 (finders, their quiet borders, the ID bits and the modules
    touching an ID bit left out) are fitted, robustly, by a background plane, plus a contrast
    plane for dot modules, plus the spill of the dot-coloured edge neighbours (blur): level =
    b(r, c) + dot·k(r, c) + a·n_edge. A bit's edge neighbours are gaps, so its models are b and
    b + k at row 0 of its column: a removed dot reads as the background (with the small spill
    of diagonal dots, which the lattice's gaps all share: a diagonal term is not identifiable
    from them), not as the gaps beside dots.

    Returns ``(gap, dot, var_gap, var_dot, s_gap, s_dot, n_obs)``: the models' values at the
    bits (DN), the variance (DN²) of those values from the fit per unit of level variance
    (times the module variance: the models' own noise), the robust stds (DN) of the gap and
    dot residuals, and the number of levels used. NaN values (and 0 used) where too few are
    finite.
    """
    rows, cols, dots, x = _reference_design(n_modules, tuple(int(c) for c in bit_cols))
    v = levels[rows, cols]
    finite = np.isfinite(v)
    if not finite.all():
        rows, cols, dots, x, v = rows[finite], cols[finite], dots[finite], x[finite], v[finite]
    nan = np.full(len(bit_cols), np.nan)
    ok = np.ones(len(v), bool)
    for _ in range(2):  # the second fit without the residuals beyond 3 robust σ
        if ok.sum() < 2 * x.shape[1] or min(dots[ok].sum(), (1 - dots[ok]).sum()) < 4:
            return nan, nan, nan, nan, np.nan, np.nan, 0
        coef, *_ = np.linalg.lstsq(x[ok], v[ok], rcond=None)
        res = v - x @ coef
        mad = 1.4826 * np.median(np.abs(res[ok] - np.median(res[ok])))
        # at least 5 % of the contrast: a noise-free image's residuals are the model's own
        # small, structured error, which must not reject most levels
        ok &= np.abs(res) <= max(3 * mad, 0.05 * abs(coef[3])) + 1e-12
    zero = np.zeros(len(bit_cols))
    at_gap = _design(zero, bit_cols, zero, zero)
    at_dot = _design(zero, bit_cols, zero + 1, zero)
    cov = np.linalg.pinv(x[ok].T @ x[ok])
    var_gap = np.einsum("ij,jk,ik->i", at_gap, cov, at_gap)
    var_dot = np.einsum("ij,jk,ik->i", at_dot, cov, at_dot)

    def spread(mask):
        r = res[ok & mask]
        return float(1.4826 * np.median(np.abs(r - np.median(r)))) if len(r) >= 8 else np.nan

    return (at_gap @ coef, at_dot @ coef, var_gap, var_dot, spread(dots == 0),
            spread(dots == 1), int(ok.sum()))


def read_id(image, n_modules, x, y, theta, module_px, polarity) -> IdReading:
    """ID, its error probability, confidence and layout match of a code at a measured pose
    (module levels averaged over whole modules).

    Each ID bit (row 0) is compared with its two models, a present dot and the background, at
    its place (:func:`_reference_model`: planes with the blur's spill of neighbouring dots,
    fitted to the known modules near the ID row, so illumination gradients do not flip bits);
    the bit is the likelier of the two Gaussian models (noise from the code's own gaps and
    dots, the fit's own variance included).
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
    gap, dot, fit_gap, fit_dot, e_gap, e_dot, n_obs = _reference_model(levels, n_modules, cols)
    half = 0.5 * (dot - gap)
    mid = 0.5 * (dot + gap)
    value = levels[0][cols]
    # a floor of 5 % of the contrast: the models' own error (blur, spill of farther dots)
    known = half[np.isfinite(half)]  # none where the reference fit fails (clipped codes)
    contrast = float(np.median(2 * known)) if known.size else 0.0
    floor = max(0.05 * contrast, 1e-12) if contrast > 0 else np.inf
    # the module noise from the code's own lattice, else (small codes) from the references'
    # scatter about their fit
    s_gap, s_dot = (max(v if np.isfinite(v) else e, floor) if np.isfinite(v) or np.isfinite(e)
                    else np.inf for v, e in zip(_module_noise(levels, n_modules), (e_gap, e_dot),
                                                strict=True))
    # a model's value carries the fit's own variance (the fit's levels are as noisy as one)
    var_dot = s_dot**2 * (1 + fit_dot) if n_obs else np.full(len(cols), np.inf)
    var_gap = s_gap**2 * (1 + fit_gap) if n_obs else np.full(len(cols), np.inf)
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
    known = np.isfinite(levels)
    known[0, cols] = False
    match = float(np.mean(grid[known] == expected[known]))
    return IdReading(marker_id, error, confidence, match, float(sigma))


def decode(image, n_modules, x, y, theta, module_px, polarity):
    """``(marker_id, id_confidence, layout_match)`` of :func:`read_id` (``(-1, 0.0, 0.0)`` when
    the grid cannot be read)."""
    r = read_id(image, n_modules, x, y, theta, module_px, polarity)
    return r.marker_id, r.confidence, r.layout_match
