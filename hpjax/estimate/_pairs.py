"""Code hypotheses from two finders (the third occluded, damaged or haloed).

Two finders of one code are either adjacent corners (the corner finder and the right or the
bottom one, |d| = (N − 7)·module) or the diagonal pair (right and bottom, |d| = √2·(N − 7)·
module). Each pair with consistent module sizes and an odd N ≥ 17 gives the codes it could
belong to (four for an adjacent pair, two for a diagonal one); :func:`hpjax.detect` measures
them and keeps only those whose lattice has the period and angle the finders predict and whose
modules read as the HP-code layout.
"""

from __future__ import annotations

import itertools
import math

from ..layout import FINDER_SIZE
from ._finders import CoarseCode, Finder, nearest_code_size

MAX_PAIRS = 12
"""Most finder pairs turned into hypotheses per image (best pairs first)."""
PAIR_PENALTY = 1.0
"""Score added to a two-finder hypothesis (a triple always ranks first)."""


def _code(corner_xy, theta, module, n, polarity, finders, score) -> CoarseCode:
    half = (n - FINDER_SIZE) / 2 * module
    ct, st = math.cos(theta), math.sin(theta)
    cx = corner_xy[0] + half * (ct - st)
    cy = corner_xy[1] + half * (st + ct)
    return CoarseCode(cx, cy, theta, module, n, polarity, finders, score + PAIR_PENALTY)


def _predicted(x, y, module, polarity) -> Finder:
    """The missing finder's predicted place (a placeholder: score ∞)."""
    return Finder(float(x), float(y), float(module), polarity, math.inf)


def _size(d, module, n_modules):
    n_est = d / module + FINDER_SIZE
    n = nearest_code_size(n_est) if n_modules is None else int(n_modules)
    return (n, abs(n_est - n) / n) if abs(n_est - n) <= 1.6 + 0.06 * n else (None, math.inf)


def _adjacent(f: Finder, g: Finder, module, n, score) -> list[CoarseCode]:
    """Codes where f is the corner finder and g the right or the bottom one."""
    d = (n - FINDER_SIZE) * module
    a = math.atan2(g.y - f.y, g.x - f.x)
    out = []
    for theta, role in ((a, "right"), (a - math.pi / 2, "bottom")):
        ct, st = math.cos(theta), math.sin(theta)
        if role == "right":  # the bottom finder is missing
            q = _predicted(f.x - st * d, f.y + ct * d, module, f.polarity)
            finders = (f, g, q)
        else:
            p = _predicted(f.x + ct * d, f.y + st * d, module, f.polarity)
            finders = (f, p, g)
        out.append(_code((f.x, f.y), theta, module, n, f.polarity, finders, score))
    return out


def _diagonal(p: Finder, q: Finder, module, n, score) -> CoarseCode:
    """The code with p the right finder and q the bottom one (the corner finder missing)."""
    theta = math.atan2(q.y - p.y, q.x - p.x) - 3 * math.pi / 4
    d = (n - FINDER_SIZE) * module
    ct, st = math.cos(theta), math.sin(theta)
    corner = (p.x - ct * d, p.y - st * d)
    c = _predicted(*corner, module, p.polarity)
    return _code(corner, theta, module, n, p.polarity, (c, p, q), score)


def pair_codes(finders: list[Finder], *, n_modules: int | None = None,
               module_tol: float = 0.2) -> list[CoarseCode]:
    """Code hypotheses from every pair of ``finders`` (same polarity, modules within
    ``module_tol`` of their mean, a spacing of an odd N ≥ 17 or of ``n_modules``), best pairs
    (shape scores, size error) first, at most :data:`MAX_PAIRS` pairs."""
    pairs = []
    for f, g in itertools.combinations(finders, 2):
        if f.polarity != g.polarity:
            continue
        module = 0.5 * (f.module + g.module)
        if max(abs(f.module / module - 1), abs(g.module / module - 1)) > module_tol:
            continue
        d = math.hypot(g.x - f.x, g.y - f.y)
        score = f.score + g.score
        for diagonal, spacing in ((False, d), (True, d / math.sqrt(2))):
            n, err = _size(spacing, module, n_modules)
            if n is not None:
                pairs.append((score + err, diagonal, f, g, spacing / (n - FINDER_SIZE), n))
    pairs.sort(key=lambda t: t[0])
    out: list[CoarseCode] = []
    for score, diagonal, f, g, module, n in pairs[:MAX_PAIRS]:
        if diagonal:
            out += [_diagonal(f, g, module, n, score), _diagonal(g, f, module, n, score)]
        else:
            out += _adjacent(f, g, module, n, score) + _adjacent(g, f, module, n, score)
    return out
