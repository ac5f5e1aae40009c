"""Finder search for noisy images, in whole-array operations (no per-blob work).

A finder (1:1:3:1:1 rings, module m) is found by its 3m core: the mean over a 2m box minus the
mean over the surrounding frame out to a 4m box. That response is ≈ 0.55 of the dot contrast
for a finder at any rotation and ≈ 0 on the dot lattice (every 2k·m box holds a quarter of dots).
It is computed by integral images on a pyramid of 2×2 block means (levels 1, 2, …: modules of
≈ 3 px and more), three box sizes per level. The peaks beyond 6σ of the response's noise are
the candidates; each is then scored against the 7×7 finder model — its angle from the 4th
harmonic of a circle through the outer ring, its module from the best of five scales — by the
correlation of its 49 module levels with the pattern (offset- and contrast-free: the contrast
is measured locally, so a halo or an uneven background does not disqualify a ring).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from ..layout import finder_pattern
from ._decode import _bilinear_within
from ._finders import Finder

CORE_BOXES = ((3, 7), (4, 8), (5, 9))
"""(core, frame) box sides (level px) per pyramid level: modules of 1.5, 2 and 2.5 level px."""
PEAK_SIGMAS = 6.0  # candidates: core responses beyond this many noise σ
MIN_CORRELATION = 0.75  # a finder's module levels correlate with the pattern by at least this
MAX_CANDIDATES = 64  # per level and polarity, strongest first
_LADDER_STEP = 1.15
_LADDER = 1.3 * _LADDER_STEP ** np.arange(7)  # modules tried (level-1 px per level px)
_PATTERN = finder_pattern().astype(float)
_NEIGHBOURS = [(dr, dc) for dr in range(-2, 3) for dc in range(-2, 3) if dr or dc]


def block_mean(a: np.ndarray) -> np.ndarray:
    """Means of the 2×2 blocks of a 2-D array (level pixel i lies at input pixel 2i + 0.5)."""
    r, c = a.shape[0] // 2 * 2, a.shape[1] // 2 * 2
    return 0.25 * ((a[0:r:2, 0:c:2] + a[1:r:2, 0:c:2]) + (a[0:r:2, 1:c:2] + a[1:r:2, 1:c:2]))


def noise_sigma(a: np.ndarray) -> float:
    """Robust white-noise std of a 2-D array: median |horizontal difference| / (√2·0.6745),
    from every other row."""
    d = np.abs(np.diff(a[::2], axis=1))
    return float(np.median(d) / (np.sqrt(2) * 0.6745)) if d.size else 0.0


@dataclasses.dataclass(frozen=True)
class Pyramid:
    """Levels 1, 2, … (2×2 block means) of an image, and the white-noise std of level 1."""

    levels: tuple[np.ndarray, ...]
    sigma: float
    contrast_range: float  # 1–99 % range of level 1 (DN)

    @classmethod
    def of(cls, image: np.ndarray, min_side: int = 24) -> Pyramid:
        levels = [block_mean(image)]
        while min(levels[-1].shape) >= 2 * min_side:
            levels.append(block_mean(levels[-1]))
        lo, hi = np.percentile(levels[0][::2, ::2], [1, 99])
        return cls(tuple(levels), noise_sigma(levels[0]), float(hi - lo))

    @property
    def noise_to_range(self) -> float:
        """Level-1 noise over the intensity range (≈ half the full image's for white noise)."""
        return self.sigma / self.contrast_range if self.contrast_range > 0 else 0.0


def core_responses(level: np.ndarray) -> np.ndarray:
    """Core response per box pair of :data:`CORE_BOXES` (3, rows, cols): core-box mean minus
    frame mean, centred on each pixel (pixel + 0.5 for even boxes), 0 near the border."""
    h, w = level.shape
    s = np.zeros((h + 1, w + 1))
    np.cumsum(level, axis=0, out=s[1:, 1:])
    np.cumsum(s[1:, 1:], axis=1, out=s[1:, 1:])

    def box(n):  # sums over n×n boxes, top-left at each pixel
        return s[n:, n:] - s[:-n, n:] - s[n:, :-n] + s[:-n, :-n]

    out = np.zeros((len(CORE_BOXES), h, w))
    for k, (a, b) in enumerate(CORE_BOXES):
        lo = (a - 1) // 2
        ha = (b - a) // 2  # the core box's offset inside the frame box
        big = box(b)
        core = box(a)[ha : ha + big.shape[0], ha : ha + big.shape[1]]
        r = core * (1.0 / a**2 + 1.0 / (b * b - a * a)) - big * (1.0 / (b * b - a * a))
        out[k, lo + ha : lo + ha + r.shape[0], lo + ha : lo + ha + r.shape[1]] = r
    return out


def _response_sigmas(sigma: float) -> np.ndarray:
    a, b = np.array(CORE_BOXES, float).T
    return sigma * np.sqrt(1 / a**2 + 1 / (b * b - a * a))


def _peaks(resp: np.ndarray, thresholds: np.ndarray, sign: float):
    """Local maxima (5×5) of ``sign`` × the responses' excess over their ``thresholds``
    (the best box per pixel): (row, col) sub-pixel, the strongest :data:`MAX_CANDIDATES`."""
    zb = sign * resp[0] - thresholds[0]
    for k in range(1, len(resp)):
        np.maximum(zb, sign * resp[k] - thresholds[k], out=zb)
    h, w = zb.shape
    padded = np.full((h + 4, w + 4), -np.inf)
    padded[2:-2, 2:-2] = zb
    flat = np.flatnonzero(padded > 0)  # few pixels: the 5×5 maximum test on them alone
    offsets = np.array([dr * (w + 4) + dc for dr, dc in _NEIGHBOURS])
    val = padded.ravel()[flat]
    flat = flat[val >= padded.ravel()[flat[:, None] + offsets].max(axis=1)]
    if not len(flat):
        return np.zeros((0, 2))
    val = padded.ravel()[flat]
    pos = np.stack(np.divmod(flat, w + 4), axis=1) - 2
    pos = pos[np.argsort(-val)[:MAX_CANDIDATES]]
    r = np.clip(pos[:, 0], 1, h - 2)
    c = np.clip(pos[:, 1], 1, w - 2)
    # the best box at each peak, and a parabola through its 3 samples per axis
    k = (sign * resp[:, r, c] - thresholds[:, None]).argmax(axis=0)

    def vertex(lo, mid, hi):  # offset of the vertex of the parabola through three samples
        den = lo - 2 * mid + hi
        return np.where(den < 0, 0.5 * (lo - hi) / np.where(den < 0, den, -1.0), 0.0)

    dr = sign * vertex(resp[k, r - 1, c], resp[k, r, c], resp[k, r + 1, c])
    dc = sign * vertex(resp[k, r, c - 1], resp[k, r, c], resp[k, r, c + 1])
    half = np.array([(a - 1) % 2 * 0.5 for a, _ in CORE_BOXES])[k]  # even boxes: +0.5
    return np.stack([r + np.clip(dr, -0.5, 0.5) + half, c + np.clip(dc, -0.5, 0.5) + half], 1)


def _sample(level, x, y):
    """Bilinear samples of a 2-D array at (x, y) px, the points clipped to the array."""
    rows, cols = level.shape
    return _bilinear_within(level, np.clip(x, 0, cols - 1.000001), np.clip(y, 0, rows - 1.000001))


def _model_levels(level1, x1, y1, m1, theta):
    """Levels of the 7×7 modules (n, scales, 49) of candidates at level-1 (x, y) px with
    modules m1 (n, scales) level-1 px and angles θ (n, scales) rad."""
    idx = np.arange(7) - 3.0
    u = np.repeat(idx, 7)[None, None, :] * m1[..., None]  # module row offsets
    v = np.tile(idx, 7)[None, None, :] * m1[..., None]  # module column offsets
    c, s = np.cos(theta)[..., None], np.sin(theta)[..., None]
    px = x1[:, None, None] + c * v - s * u
    py = y1[:, None, None] + s * v + c * u
    return _sample(level1, px, py)


def _angles(level1, x1, y1, m1, polarity):
    """Finder angles (n, scales) rad, modulo π/2, from the 4th harmonic of a circle of radius
    3 modules m1 (n, scales) level-1 px (the outer ring lies on it along the axes, the gap
    ring near the diagonals)."""
    alpha = np.arange(24) * (2 * np.pi / 24)
    r = 3.0 * m1[..., None]
    ring = _sample(level1, x1[:, None, None] + r * np.cos(alpha),
                           y1[:, None, None] + r * np.sin(alpha))
    z = (ring @ np.exp(4j * alpha)) * polarity[:, None]
    return np.angle(z) / 4


def _refine_by_mass(level1, x1, y1, m1, theta, sign, gap, contrast):
    """Centres and modules (level-1 px) from the dot-coloured mass of a ±4.2-module window
    about each finder (the finder and its quiet border alone): its mass is 33 modules² and its
    centroid the centre, whatever the blur."""
    t = (np.arange(34) + 0.5) / 34 * 8.4 - 4.2  # window samples (modules)
    step = m1 * (8.4 / 34)
    u = t[None, :, None] * m1[:, None, None]
    v = t[None, None, :] * m1[:, None, None]
    c, s = np.cos(theta)[:, None, None], np.sin(theta)[:, None, None]
    px = x1[:, None, None] + c * v - s * u
    py = y1[:, None, None] + s * v + c * u
    w = (_sample(level1, px, py) * sign[:, None, None] - gap[:, None, None])
    w /= np.where(contrast > 0, contrast, 1.0)[:, None, None]
    mass = w.sum(axis=(1, 2))
    ok = mass > 0
    safe = np.where(ok, mass, 1.0)
    dx = np.where(ok, (w * (px - x1[:, None, None])).sum(axis=(1, 2)) / safe, 0.0)
    dy = np.where(ok, (w * (py - y1[:, None, None])).sum(axis=(1, 2)) / safe, 0.0)
    big = np.abs(dx) + np.abs(dy) < m1  # a centroid a module away: not a clean finder window
    m_mass = np.sqrt(np.where(ok, mass, 0.0) / 33.0) * step
    good = ok & big & (np.abs(m_mass / m1 - 1) < 0.2)
    return (np.where(good, x1 + dx, x1), np.where(good, y1 + dy, y1),
            np.where(good, m_mass, m1))


def finder_candidates(pyramid: Pyramid, polarity: str | None = None,
                      min_module: float = 2.8, max_module: float = 60.0):
    """Finder candidates of a :class:`Pyramid`: (x, y, module, polarity sign, correlation,
    contrast, angle, gap level) arrays in level-1 px, DN, rad, before any threshold."""
    signs = (1.0, -1.0) if polarity is None else ((1.0,) if polarity == "bright" else (-1.0,))
    sig = _response_sigmas(pyramid.sigma)
    level1 = pyramid.levels[0]
    out = []
    for k, level in enumerate(pyramid.levels):
        f = 2**k  # level-1 px per level-k px
        modules = np.array([a / 2 for a, _ in CORE_BOXES]) * 2 * f  # full px
        fits = min(level1.shape) * 2 / 17  # full px: the largest module of a code in the frame
        if modules[-1] < min_module / 1.1 or modules[0] > min(max_module, fits) * 1.1:
            continue
        resp = core_responses(level)
        for sign in signs:
            sub = _peaks(resp, PEAK_SIGMAS * sig / f, sign)
            if not len(sub):
                continue
            # level-k px → level-1 px: pixel i ↦ f·i + (f − 1)/2
            y1 = f * sub[:, 0] + (f - 1) / 2
            x1 = f * sub[:, 1] + (f - 1) / 2
            m1 = np.full(len(x1), f * 1.0)
            out.append((x1, y1, m1, np.full(len(x1), sign)))
    if not out:
        return None
    x1, y1, m1, sign = (np.concatenate(v) for v in zip(*out, strict=True))
    ladder = m1[:, None] * _LADDER[None, :]  # (n, scales) level-1 px
    theta = _angles(level1, x1, y1, ladder, sign)
    levels = _model_levels(level1, x1, y1, ladder, theta) * sign[:, None, None]
    lv = levels
    pat = _PATTERN.ravel() - _PATTERN.mean()
    dev = lv - lv.mean(axis=2, keepdims=True)
    norm = np.sqrt((dev**2).sum(axis=2) * (pat**2).sum())
    corr = np.where(norm > 0, (dev @ pat) / np.where(norm > 0, norm, 1.0), -1.0)
    top = corr.argmax(axis=1)
    best = np.clip(top, 1, len(_LADDER) - 2)
    rows = np.arange(len(x1))
    lo, mid, hi = corr[rows, best - 1], corr[rows, best], corr[rows, best + 1]
    den = lo - 2 * mid + hi
    step = np.where(den < 0, 0.5 * (lo - hi) / np.where(den < 0, den, -1.0), 0.0)
    step = np.where(top == best, np.clip(step, -1, 1), 0.0)
    module1 = ladder[rows, top] * _LADDER_STEP ** (step + best - top)
    c_best = corr[rows, top]
    lvb = lv[rows, top]
    on = _PATTERN.ravel() > 0
    gap = lvb[:, ~on].mean(axis=1)
    contrast = lvb[:, on].mean(axis=1) - gap
    return x1, y1, module1, sign, c_best, contrast, theta[rows, top], gap


def scan_finders(pyramid: Pyramid, polarity: str | None = None, min_module: float = 2.8,
                 max_module: float = 60.0) -> list[Finder]:
    """Finders of a :class:`Pyramid`: module levels correlated with the pattern by ≥
    :data:`MIN_CORRELATION`, a contrast over 1.5σ of the level-1 pixel noise (≈ 8σ of the
    contrast's own noise), centre and module from the window's mass; duplicates (same
    polarity, centres within a module) merged, the best-correlated kept."""
    found = finder_candidates(pyramid, polarity, min_module, max_module)
    if found is None:
        return []
    x1, y1, m1, sign, corr, contrast, theta, gap = found
    ok = ((corr >= MIN_CORRELATION) & (contrast > 1.5 * pyramid.sigma)
          & (2 * m1 >= min_module) & (2 * m1 <= max_module))
    i = np.flatnonzero(ok)
    x1, y1, m1 = _refine_by_mass(pyramid.levels[0], x1[i], y1[i], m1[i], theta[i], sign[i],
                                 gap[i] * sign[i], contrast[i])
    # level-1 px → full px: i ↦ 2i + 0.5
    x, y, m, sign, corr = 2 * x1 + 0.5, 2 * y1 + 0.5, 2 * m1, sign[i], corr[i]
    order = np.argsort(-corr)
    kept: list[Finder] = []
    for i in order:  # the accepted finders only: a handful
        if any(k.polarity == ("bright" if sign[i] > 0 else "dark")
               and np.hypot(k.x - x[i], k.y - y[i]) < max(k.module, m[i]) for k in kept):
            continue
        kept.append(Finder(float(x[i]), float(y[i]), float(m[i]),
                           "bright" if sign[i] > 0 else "dark", float(1.0 - corr[i])))
    return kept
