"""Which pixels of a crop the refinement's fit models, and which of those it keeps.

The model is rendered on the pixels the code can reach from its start pose (:func:`near_count`,
:func:`near_pixels`); for modules of 8 px and more the fit keeps only those near the module
edges and a sample of the rest (:func:`fit_count`, :func:`select_pixels`).
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

from .._pose import Pose
from ..layout import HPCode
from ..render._forward import TAIL_SIGMAS
from ._refine_config import MAX_MOVE, Config


def near_count(size: float, pixel_size_min: float, sigma: float, shape) -> int:
    """Static number of pixels the model is rendered on: every pixel centre within
    6.5σ + 0.75 + ``MAX_MOVE`` px of the code's N·λ/2 square (``size``, physical units) at the
    smallest pixel size, at any angle (a convex set of side L holds ≤ (L + 2)² pixel centres);
    beyond, the renderer's coverage is < 1e-10 and the model is the background. Rounded up to
    a multiple of 1024: it is a compile-time size, and refining a stream of images, whose
    pixel sizes all differ a little, must not compile anew for each (one compilation per image
    crashed XLA after ≈ 100 in the 200-image acceptance sweep)."""
    side = size / pixel_size_min + 2 * near_margin(sigma)
    count = 1024 * math.ceil((side + 2) ** 2 / 1024)
    # most of the crop: all of it (the selection would cost more than the pixels it leaves)
    return int(shape[0] * shape[1] if count >= 0.8 * shape[0] * shape[1] else count)


def near_margin(sigma: float) -> float:
    """px around the code's N·λ/2 square beyond which the model is the background: the PSF's
    6.5σ, the pixel aperture (0.75 px) and the largest move (``MAX_MOVE``)."""
    return TAIL_SIGMAS * sigma + 0.75 + MAX_MOVE


def near_pixels(x0, y0, th0, s0, cfg: Config, dtype):
    """The crop pixels within ``cfg.near_margin`` px of the code's square (Chebyshev distance
    in the code frame), at most ``cfg.n_near`` (:func:`near_count` bounds their number): their
    flat indices (the unused entries out of range, for scatters that drop them) and the same
    clamped into the crop (for gathers), a 0/1 weight of the used entries, their centres (px),
    and a 0/1 weight of the other (far) pixels. A threshold and a cumulative sum
    (``nonzero``), not a sort of the crop."""
    rows, cols = cfg.crop
    idx = jnp.arange(rows * cols)
    if cfg.n_near < rows * cols:
        u, v = Pose(x0, y0, th0).to_code((idx % cols).astype(dtype),
                                         (idx // cols).astype(dtype), s0)
        half = cfg.n_modules * cfg.period / 4 + cfg.near_margin * s0  # physical units
        inside = jnp.maximum(jnp.abs(u), jnp.abs(v)) <= half
        near = jnp.nonzero(inside, size=cfg.n_near, fill_value=rows * cols)[0]
    else:
        near = idx
    used = (near < rows * cols).astype(dtype)
    at = jnp.minimum(near, rows * cols - 1)
    px, py = (at % cols).astype(dtype), (at // cols).astype(dtype)
    far = jnp.ones(rows * cols, dtype).at[near].set(0.0, mode="drop")
    return near, at, used, px, py, far


FLAT_STRIDE = 16
"""Of the modelled pixels away from the module edges, one in this many (by crop index) is kept
in a fit on selected pixels (:func:`fit_count`): they inform the levels."""

BAND_SIGMAS = 1.5
"""Half-width (in σ of the PSF and pixel aperture together) of the band around the module
edges whose pixels a fit on selected pixels keeps: the pose's information density falls as
exp(−d²/σ²) with the distance d from an edge, 99.96 % of it lies within ±2.5σ."""

SELECT_MODULE_PX = 8.0
"""Pixels are selected only for modules of at least this many px: smaller modules leave few
pixels away from an edge (at 4 px modules and σ = 1 px, none)."""


def active_edges(code: HPCode) -> int:
    """Unit module edges of the layout between a dot and an empty cell (its outline included);
    for an :class:`HPCode` the most of any ID (ID 0: no border dot removed)."""
    grids = [np.asarray(code.modules, int)]
    if type(code) is HPCode:
        grids.append(np.asarray(HPCode(code.n_modules, code.period, 0).modules, int))
    count = 0
    for g in grids:
        g = np.pad(g, 1)
        count = max(count, int(np.abs(np.diff(g, axis=0)).sum() + np.abs(np.diff(g, axis=1)).sum()))
    return count


def fit_count(code: HPCode, pixel_size_min: float, sigma: float, n_near: int) -> int:
    """The static number of pixels a fit keeps of its ``n_near`` modelled ones (0: all): for
    modules of at least ``SELECT_MODULE_PX`` px at ``pixel_size_min``, the pixels of the
    ``BAND_SIGMAS`` band around the active module edges (their length × the band's width,
    + 25 % for corners and the pixel grid) and one in ``FLAT_STRIDE`` of the rest, rounded up
    to 1024 (one compilation for nearby pixel sizes); 0 when that would keep most of them."""
    module_px = code.module_size / pixel_size_min
    if module_px < SELECT_MODULE_PX:
        return 0
    half_width = BAND_SIGMAS * math.sqrt(sigma * sigma + 1 / 12)
    band = 1.25 * active_edges(code) * module_px * 2 * half_width
    count = 1024 * math.ceil((band + n_near / FLAT_STRIDE) / 1024)
    return 0 if count > 0.6 * n_near else count


def select_pixels(cov0, used, at, cfg: Config, dtype):
    """Indices (into the modelled pixels) of the ``cfg.n_fit`` pixels a fit keeps, and a 0/1
    weight of the used entries: one in ``FLAT_STRIDE`` of all (by crop index), then the
    others by how close their start coverage is to ½ (cov·(1 − cov): the module edges first,
    the flat levels last), down to a threshold found by bisection on the count."""
    score = jnp.where(used > 0, cov0 * (1 - cov0), -1.0)
    score = jnp.where((used > 0) & (at % FLAT_STRIDE == 0), 1.0, score)

    def halve(_, bounds):
        lo, hi = bounds  # count(score ≥ hi) ≤ n_fit throughout
        mid = 0.5 * (lo + hi)
        fits = jnp.sum(score >= mid) <= cfg.n_fit
        return jnp.where(fits, lo, mid), jnp.where(fits, mid, hi)

    _, threshold = jax.lax.fori_loop(0, 24, halve, (jnp.asarray(0.0, dtype),
                                                   jnp.asarray(1.0, dtype)))
    keep = jnp.nonzero(score >= threshold, size=cfg.n_fit, fill_value=cov0.shape[0])[0]
    return jnp.minimum(keep, cov0.shape[0] - 1), (keep < cov0.shape[0]).astype(dtype)
