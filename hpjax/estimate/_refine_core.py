"""The compiled core of the ML refinement: one marker's Levenberg–Marquardt fit on its crop.

Residuals ``(image − model)/std`` with the model of :mod:`hpjax.render._forward` (the forward
model :func:`hpjax.render_image` and :func:`hpjax.crlb` use), evaluated only on the pixels the
code can reach; elsewhere the model is the background. For Gaussian noise this is the
maximum-likelihood estimate, which reaches the Cramér–Rao bound (Kay, *Fundamentals of
Statistical Signal Processing, Vol. 1*, 1993, ch. 7: the MLE is asymptotically efficient).
"""

from __future__ import annotations

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, Int

from .._pose import Pose, wrap_angle
from .._status import status_names
from ..layout import HPCode
from ..render._camera import Camera
from ..render._fit_kernel import fit_coverage, fit_pixels
from ..render._forward import TAIL_SIGMAS, coverage_at, pixel_variance, signal_levels
from ._saturation import SATURATED_FRACTION, plateau


class RefineStatus(eqx.Enumeration):
    """Outcome of one marker's refinement; ``REFINE_STATUS[i]`` is the name of code ``i``."""

    converged = "the fit met its tolerances"
    max_steps = "the step limit was reached; the last iterate is kept"
    non_finite = "non-finite parameters or fewer than half of the pixels usable; start kept"
    moved_too_far = "a corner of the code moved more than 1 px from the start; start kept"
    border = "the code is not fully inside the image; not fitted"
    failed = "the solver failed; start kept"
    overlap = "another marker covers half of the code; not fitted"
    not_moved = "the fit never left the start (no usable information); start kept"
    noise_dominated = "the pose's standard error exceeds 0.25 px: the noise dominates; start kept"
    model_mismatch = "reduced χ² above 2: the model does not fit the image; start kept"
    saturated = "more than 1 % of the code's pixels on a full-scale plateau; start kept"


REFINE_STATUS = tuple(name.replace("_", "-") for name in RefineStatus._name_to_item)
"""Names of the refinement statuses (``quality["refine_status"]``), indexed by code."""

KEPT = ("converged", "max-steps")
"""Statuses whose fitted parameters are returned; the others keep the start."""

MAX_MOVE = 1.0
"""px: a fit that moves any corner of the code farther than this from the start is rejected."""

NOISE_LIMIT = 0.25
"""px: a fit whose x or y standard error exceeds this is "noise-dominated"."""

CHI2_MAX = 2.0
"""A reduced χ² above this (with a noise model) is "model-mismatch": the model leaves structure
in the residuals (wrong N, illumination, unmodelled saturation). A χ² below 1 only says that
the camera's noise is overstated: the pose is unaffected, its standard errors are too large by
1/√χ²."""


SIGMA_HEADROOM = 1.2
"""The model's module window is sized for a PSF σ up to this × the starting σ (beyond, the
truncation at 6.5·1.2 = 7.8 starting σ still leaves an erf tail far below 1e-8 of the contrast
for a σ 50 % larger)."""

_TRACES = [0]
"""Number of times the compiled core was traced (tests check one compilation per batch)."""


class GridCode(HPCode):
    """An :class:`HPCode` whose module grid is an array (possibly traced).

    The renderer reads only ``n_modules``, ``module_size`` and ``modules`` of a code, so markers
    with different IDs (different grids) but the same N and period can share one compiled,
    vmapped fit. Used only inside the compiled core; never hashed or used as a static.
    """

    def __init__(self, n_modules: int, period: float, grid):
        # no HPCode validation: any layout (finder-less patches, N < 17) has a grid
        object.__setattr__(self, "n_modules", int(n_modules))
        object.__setattr__(self, "period", float(period))
        object.__setattr__(self, "marker_id", 0)
        object.__setattr__(self, "_grid_array", grid)

    @property
    def modules(self):
        return self._grid_array


class Config(eqx.Module):
    """Static configuration of one compiled batch fit (hashable: all fields static)."""

    n_modules: int = eqx.field(static=True)
    period: float = eqx.field(static=True)
    crop: tuple[int, int] = eqx.field(static=True)
    reach: float | None = eqx.field(static=True)
    chunk: int = eqx.field(static=True)
    quadrature: int = eqx.field(static=True)
    fit_psf: bool = eqx.field(static=True)
    max_steps: int = eqx.field(static=True)
    rtol: float = eqx.field(static=True)
    atol: float = eqx.field(static=True)
    n_near: int = eqx.field(static=True)
    near_margin: float = eqx.field(static=True)
    n_fit: int = eqx.field(static=True, default=0)
    std: bool = eqx.field(static=True, default=True)
    full_scale: float | None = eqx.field(static=True, default=None)

    @property
    def n_par(self) -> int:
        return 7 if self.fit_psf else 6


def unpack(p, start, cfg: Config):
    """Physical parameters from the O(1)-scaled offsets ``p`` of the LM problem.

    p = (Δx px, Δy px, R·Δθ, R·Δlog s, Δbackground/contrast₀, Δcontrast/contrast₀[, Δlog σ]),
    R = the half side of the code (px): every entry is about a displacement in px or a relative
    change, so LM's damping and tolerances see commensurate parameters.
    """
    x0, y0, th0, s0, b0, c0, sig0, radius = start
    x = x0 + p[0]
    y = y0 + p[1]
    th = th0 + p[2] / radius
    s = s0 * jnp.exp(p[3] / radius)
    b = b0 + c0 * p[4]
    c = c0 * (1 + p[5])
    sig = sig0 * jnp.exp(p[6]) if cfg.fit_psf else sig0
    return x, y, th, s, b, c, sig


def corners(x, y, th, s, half):
    """Image positions (px) of the code's four corners, (4, 2)."""
    u = jnp.array([-1.0, 1.0, 1.0, -1.0], dtype=jnp.result_type(x)) * half
    v = jnp.array([-1.0, -1.0, 1.0, 1.0], dtype=jnp.result_type(x)) * half
    c, sn = jnp.cos(th), jnp.sin(th)
    return jnp.stack([x + (c * u - sn * v) / s, y + (sn * u + c * v) / s], axis=-1)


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


def _near_pixels(x0, y0, th0, s0, cfg: Config, dtype):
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


def _select(cov0, used, at, cfg: Config, dtype):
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


def _linear_levels(crop, mask, cov0, camera: Camera, dtype):
    """Background and contrast (DN) of the start: linear least squares on the start coverage,
    the camera's values where that fails."""
    m = mask
    sm, sg, sgg = jnp.sum(m), jnp.sum(m * cov0), jnp.sum(m * cov0 * cov0)
    si, sgi = jnp.sum(m * crop), jnp.sum(m * cov0 * crop)
    det = sm * sgg - sg * sg
    b_ls = (sgg * si - sg * sgi) / det
    c_ls = (sm * sgi - sg * si) / det
    good = jnp.isfinite(b_ls) & jnp.isfinite(c_ls) & (c_ls > 0) & (det > 1e-6 * sm * sgg)
    b0 = jnp.where(good, b_ls, jnp.asarray(camera.background, dtype))
    c0 = jnp.where(good, c_ls, jnp.asarray(camera.contrast, dtype))
    return b0, c0


def _noise_weights(mu0, mask, camera: Camera):
    """Fixed 1/std weights from the start model: read² (+ signal/gain when ``camera.gain`` is
    set; + 1/12 DN² when quantised); unit weights when the camera has no noise. Also whether
    the camera is noiseless."""
    if camera.gain is None:
        noiseless = jnp.asarray(camera.read_noise) <= 0
        var = jnp.where(noiseless, 1.0, pixel_variance(mu0, camera, "read"))
    else:  # at least one electron of shot noise where the signal is ≤ 0
        noiseless = jnp.asarray(False)
        var = jnp.maximum(pixel_variance(mu0, camera, "shot"), (1 / camera.gain) ** 2)
    return mask / jnp.sqrt(var), noiseless


def _uncertainty(cost, fisher, dof, noiseless, cfg: Config):
    """Reduced χ² and the Gauss–Newton standard errors of the scaled parameters from the cost
    Σ r² and the Fisher information JᵀJ at the fit (× √χ²_red when the noise is unknown; NaN
    without ``cfg.std``)."""
    chi2 = cost / dof
    if not cfg.std:
        return chi2, jnp.full(cfg.n_par, jnp.nan, fisher.dtype)
    d = jnp.sqrt(jnp.diagonal(fisher))
    cov = jnp.linalg.inv(fisher / (d[:, None] * d[None, :])) / (d[:, None] * d[None, :])
    cov = cov * jnp.where(noiseless, chi2, 1.0)
    return chi2, jnp.sqrt(jnp.diagonal(cov))


SOLVED, MAX_STEPS, FAILED = 0, 1, 2
"""Outcomes of :func:`gauss_newton`."""

FIT_TAIL_SIGMAS = 5.5
"""The fit's model truncates the PSF beyond this many σ of the largest σ it serves (1.2× the
start): erfc(5.5/√2) = 4e-8 of the contrast at most, below the float32 erf sums' own error
(≈ 2e-7); the renderer truncates at ``TAIL_SIGMAS`` = 6.5."""

FROZEN_SD = 0.1
"""The steps with a kept Jacobian stop once every parameter's step is below this fraction of
its standard error (or below the tolerances ``atol + rtol·|p|``, whichever is larger): smaller
steps change the cost by less than the float32 model's rounding in it."""

POLISH_SD = 0.5
"""The fit ends with one Gauss–Newton step from a fresh, exact Jacobian when that step is below
this fraction of every standard error (or below the tolerances): its error is then second
order in the step (measured: 0.002 standard errors left after a step of 0.3)."""

MAX_REFRESH = 6
"""Exact Jacobians one fit may take (each ends a run of frozen-Jacobian steps)."""


def gauss_newton(system, evaluate, predict, n_par: int, dtype, noiseless, cfg: Config):
    """Minimise Σ r(p)² from p = 0: Levenberg–Marquardt (Marquardt's scaling; Madsen, Nielsen &
    Tingleff, *Methods for non-linear least squares problems*, 2004, §3.2) with a Jacobian that
    is kept between steps, each ended by one exact Gauss–Newton step.

    ``system(p, exact)`` gives the cost at p, the gradient Jᵀr, JᵀJ and ``jac`` (what
    ``evaluate`` and ``predict`` need of the Jacobian and the residuals there), from a cheap
    Jacobian (one node per pixel; only at the start) or the exact one; ``evaluate(p, jac)`` the
    cost and gradient at p with the kept Jacobian ``jac``: one model evaluation (several times
    cheaper than a Jacobian); ``predict(step, jac)`` the cost after ``step`` from the point of
    ``jac`` in the linearised model.

    A run of steps with the kept Jacobian converges linearly (to a point a little off the
    optimum, as the Jacobian is not the one there) and ends when a step is below ``FROZEN_SD``
    of the standard errors or the tolerances. The exact Jacobian at that point then gives the
    Gauss–Newton step to the optimum; when it is below ``POLISH_SD`` of the standard errors (or
    the tolerances) it is taken and the fit ends (its error is second order in it), else a new
    run starts with the exact Jacobian kept. A fit from a phase estimate takes one cheap and
    one exact Jacobian and 2–4 model evaluations. Returns p, the cost, JᵀJ at the last exact
    Jacobian (the standard errors), the steps (model evaluations) and :data:`SOLVED`,
    :data:`MAX_STEPS` or :data:`FAILED` (the damping ran away: no step lowered the cost).
    """
    tiny = jnp.finfo(dtype).tiny

    def solve(h, g, lam):
        diag = jnp.maximum(jnp.diagonal(h), tiny)
        return jnp.linalg.solve(h + lam * jnp.diag(diag), -g)

    def std_of(h):
        d = jnp.sqrt(jnp.maximum(jnp.diagonal(h), tiny))
        cov = jnp.linalg.inv(h / (d[:, None] * d[None, :])) / (d[:, None] * d[None, :])
        sd = jnp.sqrt(jnp.abs(jnp.diagonal(cov)))
        return jnp.where(noiseless | ~jnp.isfinite(sd), 0.0, sd)

    def tol(q, sd, frac):
        return jnp.maximum(cfg.atol + cfg.rtol * jnp.abs(q), frac * sd)

    def finite_cost(c):
        return jnp.where(jnp.isfinite(c), c, jnp.inf)

    p0 = jnp.zeros(n_par, dtype)
    cost0, g0, h0, jac0 = system(p0, exact=False)
    lam0 = jnp.asarray(1e-3, dtype)
    sd0 = std_of(h0)
    step0 = solve(h0, g0, lam0)

    def inner(state):
        """Steps with the kept Jacobian until one is small (then taken untested)."""
        def cond(st):
            p, cost, g, lam, step, steps, lam_in = st
            small = jnp.all(jnp.abs(step) <= tol(p + step, sd, FROZEN_SD))
            return ~small & (steps < cfg.max_steps) & (lam < 1e3 * lam_in) & (lam <= 1e12)

        def body(st):
            p, cost, g, lam, step, steps, lam_in = st
            q = p + step
            cq, gq = evaluate(q, jac)
            cq = finite_cost(cq)
            accept = cq <= cost
            p, cost, g = (jnp.where(accept, new, old) for new, old in ((q, p), (cq, cost),
                                                                       (gq, g)))
            lam = jnp.where(accept, jnp.maximum(lam / 4, 1e-9), lam * 8)
            return p, cost, g, lam, solve(h, g, lam), steps + 1, lam_in

        p, cost, g, h, jac, sd, lam, step, steps = state
        p, cost, g, lam, step, steps, _ = jax.lax.while_loop(
            cond, body, (p, cost, g, lam, step, steps, lam))
        small = jnp.all(jnp.abs(step) <= tol(p + step, sd, FROZEN_SD)) & jnp.all(
            jnp.isfinite(step))
        return jnp.where(small, p + step, p), lam, steps

    def cond(state):
        *_, refresh, done = state[9:]
        steps, lam = state[8], state[6]
        return ~done & (steps < cfg.max_steps) & (lam <= 1e12) & (refresh < MAX_REFRESH)

    def body(state):
        p, lam, steps = inner(state[:9])
        cost, g, h, jac = system(p, exact=True)
        sd = std_of(h)
        step = solve(h, g, lam)
        done = jnp.all(jnp.abs(step) <= tol(p + step, sd, POLISH_SD)) & jnp.all(
            jnp.isfinite(step))
        return (p, finite_cost(cost), g, h, jac, sd, lam, step, steps, state[9] + 1, done)

    init = (p0, finite_cost(cost0), g0, h0, jac0, sd0, lam0, step0, jnp.asarray(0, jnp.int32),
            jnp.asarray(0, jnp.int32), jnp.asarray(False))
    p, cost, g, h, jac, sd, lam, step, steps, _, done = jax.lax.while_loop(cond, body, init)
    # the last exact step, taken when small: the cost it predicts (the model is linear there)
    cost_after = predict(step, jac)
    p = jnp.where(done, p + step, p)
    cost = jnp.where(done, cost_after, cost)
    failed = ~done & (lam > 1e12)
    outcome = jnp.where(done, SOLVED, jnp.where(failed, FAILED, MAX_STEPS))
    return p, cost, h, steps, outcome


def _status(result, finite, moved, still, sd, chi2, noiseless, saturated, cfg: Config):
    """The :class:`RefineStatus` of a fit (the first that applies, most serious first)."""
    S = RefineStatus
    status = S.where(result == MAX_STEPS, S.max_steps, S.converged)
    mismatch = ~noiseless & (chi2 > CHI2_MAX)
    status = S.where(mismatch, S.model_mismatch, status)
    status = S.where(still, S.not_moved, status)
    if cfg.std:
        status = S.where(jnp.maximum(sd[0], sd[1]) > NOISE_LIMIT, S.noise_dominated, status)
    status = S.where(saturated, S.saturated, status)
    status = S.where(result == FAILED, S.failed, status)
    status = S.where(moved > MAX_MOVE, S.moved_too_far, status)
    return S.where(finite, status, S.non_finite)


def trip_one(x):
    """A traced 1 from the scalar ``x`` that XLA cannot fold to a constant (x == x is false for
    a NaN, x != x true): the trip count of :func:`hpjax.render._fit_kernel.computed_once`."""
    return (x == x).astype(jnp.int32) + (x != x).astype(jnp.int32)


def fit_one(image, offset, pose0, s0, sign, code, mask, camera: Camera, cfg: Config, one=None):
    """LM fit of one marker (layout ``code``: an :class:`HPCode`, or a :class:`GridCode` with a
    traced grid) on its crop; returns parameters, steps, status code, χ²_red, moved, stds and
    the fraction of modelled pixels at full scale.

    The model is rendered only on the ``cfg.n_near`` crop pixels nearest the code at the start
    pose (:func:`near_count`); the other pixels' model is the background level (their sums
    enter the normal equations in closed form). ``one``: :func:`trip_one` of a value shared by
    a vmapped batch (the image), or None (from the crop).
    """
    dtype = image.dtype
    crop = jax.lax.dynamic_slice(image, (offset[0], offset[1]), cfg.crop).reshape(-1)
    mask = mask.reshape(-1)
    # non-finite pixels (dead, NaN-flagged) get zero weight; fewer than half left: "non-finite"
    usable = jnp.isfinite(crop)
    crop = jnp.where(usable, crop, 0.0)
    enough = jnp.sum(mask * usable) >= 0.5 * jnp.sum(mask)
    mask = mask * usable
    one = trip_one(crop[0]) if one is None else one
    half = cfg.n_modules * cfg.period / 4  # half side (physical units)
    x0 = pose0[0] - offset[1].astype(dtype)
    y0 = pose0[1] - offset[0].astype(dtype)
    th0 = pose0[2]
    sig0 = jnp.asarray(camera.psf_sigma, dtype)
    radius = half / s0
    saturation = None if camera.full_well is None else camera.full_well / camera.gain
    near, at, used, px, py, far = _near_pixels(x0, y0, th0, s0, cfg, dtype)
    pose_start = Pose(x0, y0, th0)

    if cfg.reach is None:  # sizes unknown at trace time: the general kernel on the whole grid
        def coverage_on(pix, x, y, th, s, sig, jacobian, order):
            return coverage_at(code, Pose(x, y, th), s, sig, pix[0], pix[1], order, None,
                               cfg.chunk, low=True, jacobian=jacobian)

        pixels = (px, py)
    else:  # the fit's kernel on a window placed once, at the start
        def coverage_on(pix, x, y, th, s, sig, jacobian, order):
            out = fit_coverage(code, pix, pose_start, s0, Pose(x, y, th), s, sig, order,
                               jacobian, one)
            if not jacobian:
                return out.astype(dtype)
            return out[0].astype(dtype), jnp.stack(out[1], axis=-1).astype(dtype)

        pixels = fit_pixels(code, pose_start, s0, px, py, cfg.reach)

    cov0 = coverage_on(pixels, x0, y0, th0, s0, sig0, False, cfg.quadrature)
    cov0_crop = jnp.zeros(crop.shape, dtype).at[near].set(sign * cov0, mode="drop")
    b0, c0 = _linear_levels(crop, mask, cov0_crop, camera, dtype)
    inv_std, noiseless = _noise_weights(b0 + c0 * cov0_crop, mask, camera)
    start = (x0, y0, th0, s0, b0, c0, sig0, radius)
    in_code = (mask[at] * used > 0) & (jnp.abs(cov0) > 0.5)  # (for the saturation check)
    at_all = at
    n_used = jnp.sum((mask > 0) * far) + jnp.sum((mask[at] > 0) * used)
    if cfg.n_fit:  # only the pixels that carry the information (module edges, a few flat)
        keep, kept = _select(cov0, used, at, cfg, dtype)
        at, used, cov0 = at[keep], used[keep] * kept, cov0[keep]
        pixels = jax.tree.map(lambda a: a[..., keep], pixels)
        n_used = jnp.sum((mask > 0) * far) + jnp.sum((mask[at] > 0) * used)
    img_near, w_near = crop[at], inv_std[at] * used

    def coverage(*args):
        return coverage_on(pixels, *args)

    # the far pixels (model: the background) through three sums, centred on b0
    w2_far = (inv_std * far) ** 2
    dev = crop - b0
    f0, f1, f2 = jnp.sum(w2_far), jnp.sum(w2_far * dev), jnp.sum(w2_far * dev * dev)
    unit_b = jnp.zeros(cfg.n_par, dtype).at[4].set(1.0)

    def residuals(p, cov):
        """Near residuals, and the far pixels' cost and −½ its derivative in the level."""
        x, y, th, s, b, c, sig = unpack(p, start, cfg)
        model = signal_levels(cov, b, c, sign, saturation)
        bg = b if saturation is None else jnp.minimum(b, saturation)
        d = bg - b0
        return w_near * (img_near - model), f2 - 2 * d * f1 + d * d * f0, f1 - d * f0

    def far_slope(p):
        """∂(far residual)/∂p₄ per unit weight: −c₀ where the background is not clipped."""
        if saturation is None:
            return -start[5]
        return -start[5] * (unpack(p, start, cfg)[4] < saturation).astype(dtype)

    def jacobian(p, cov, dcov):
        """The near residuals' Jacobian in the scaled parameters (:func:`unpack`)."""
        x, y, th, s, b, c, sig = unpack(p, start, cfg)
        # d(physical)/d(scaled): x, y, θ, s, σ; the levels' columns are b: c₀, c: c₀·cov
        chain = jnp.stack([jnp.ones_like(x), jnp.ones_like(x), 1 / radius, s / radius,
                           jnp.asarray(sig, dtype)])
        dmodel = sign * c * dcov * chain[None, :]
        cols = [dmodel[:, 0], dmodel[:, 1], dmodel[:, 2], dmodel[:, 3],
                jnp.full_like(cov, start[5]), sign * start[5] * cov] + (
                    [dmodel[:, 4]] if cfg.fit_psf else [])
        free = jnp.ones_like(cov) if saturation is None else (
            b + sign * c * cov < saturation).astype(dtype)
        return jnp.stack(cols, axis=-1) * (-w_near * free)[:, None]

    def system(p, exact):
        x, y, th, s, _, _, sig = unpack(p, start, cfg)
        if exact:
            cov, dcov = coverage(x, y, th, s, sig, True, cfg.quadrature)
        else:  # one node per pixel: a cheap Jacobian for the first steps; the model is exact
            cov, dcov = cov0, coverage(x, y, th, s, sig, True, 1)[1]
        r, far_cost, far_grad = residuals(p, cov)
        jac = jacobian(p, cov, dcov)
        slope = far_slope(p)
        h = jac.T @ jac + (slope * slope * f0) * jnp.outer(unit_b, unit_b)
        g = jac.T @ r + (slope * far_grad) * unit_b
        level = unpack(p, start, cfg)[4]
        d = (level if saturation is None else jnp.minimum(level, saturation)) - b0
        return jnp.sum(r * r) + far_cost, g, h, (jac, slope, r, d)

    def evaluate(q, kept):
        jac, slope = kept[:2]
        x, y, th, s, _, _, sig = unpack(q, start, cfg)
        r, far_cost, far_grad = residuals(q, coverage(x, y, th, s, sig, False, cfg.quadrature))
        return jnp.sum(r * r) + far_cost, jac.T @ r + (slope * far_grad) * unit_b

    def predict(step, kept):
        jac, slope, r, d = kept
        r_new = r + jac @ step
        d = d - slope * step[4]  # the far pixels' level after the step, relative to b0
        return jnp.sum(r_new * r_new) + f2 - 2 * d * f1 + d * d * f0

    p, cost, fisher, n_steps, result = gauss_newton(system, evaluate, predict, cfg.n_par,
                                                    dtype, noiseless, cfg)
    dof = jnp.maximum(n_used - cfg.n_par, 1)
    chi2, sd = _uncertainty(cost, fisher, dof, noiseless, cfg)

    x, y, th, s, b, c, sig = unpack(p, start, cfg)
    moved = jnp.max(jnp.linalg.norm(corners(x, y, th, s, half) - corners(x0, y0, th0, s0, half),
                                    axis=-1))
    if cfg.full_scale is None:
        sat_frac = jnp.zeros((), dtype)
    else:  # pixels on a full-scale plateau (isolated clipped noise peaks do not count)
        top = plateau((crop >= cfg.full_scale - 0.5).reshape(cfg.crop)).reshape(-1)
        sat_frac = jnp.sum(in_code & top[at_all]) / jnp.maximum(jnp.sum(in_code), 1)
    finite = jnp.all(jnp.isfinite(p)) & jnp.isfinite(chi2) & enough
    status = _status(result, finite, moved, jnp.all(p == 0), sd, chi2, noiseless,
                     sat_frac > SATURATED_FRACTION, cfg)
    keep = (status == RefineStatus.converged) | (status == RefineStatus.max_steps)
    out = jnp.stack([x + offset[1].astype(dtype), y + offset[0].astype(dtype), th, s, b, c,
                     jnp.asarray(sig, dtype)])
    out = jnp.where(keep, out, jnp.stack([pose0[0], pose0[1], th0, s0, b0, c0, sig0]))
    std = jnp.stack([sd[0], sd[1], sd[2] / radius, s * sd[3] / radius])
    return (out, n_steps, status._value.astype(jnp.int32), chi2, moved, std,
            sat_frac)


class RefineResult(eqx.Module):
    """Result of :func:`refine_batch`, batch axes first.

    Attributes
    ----------
    pose : refined pose (px, rad; θ wrapped to (−π, π]); the start where the fit is rejected.
    pixel_size : refined pixel size (physical units per px).
    background, contrast : fitted levels (DN). psf_sigma : fitted (or fixed) PSF σ (px).
    status : int, index into :data:`REFINE_STATUS` (:class:`RefineStatus`; 0 "converged",
        1 "max-steps": both keep the fit; the others keep the start); ``.status_name`` reads it.
    steps : model evaluations of the fit's steps. chi2 : reduced χ² (the residual variance in
        DN² for a noiseless camera). moved : largest corner displacement from the start (px).
    std : Gauss–Newton standard errors of (x px, y px, θ rad, pixel size), (*batch, 4).
    saturated : fraction of the code's dot-coloured pixels on a full-scale plateau (0 when the
        full scale is unknown: a camera without ``bits``).
    """

    pose: Pose
    pixel_size: Float[Array, "*batch"]
    background: Float[Array, "*batch"]
    contrast: Float[Array, "*batch"]
    psf_sigma: Float[Array, "*batch"]
    status: Int[Array, "*batch"]
    steps: Int[Array, "*batch"]
    chi2: Float[Array, "*batch"]
    moved: Float[Array, "*batch"]
    std: Float[Array, "*batch 4"]
    saturated: Float[Array, "*batch"]

    @property
    def ok(self):
        """True where the fit is kept ("converged" or "max-steps")."""
        return self.status <= RefineStatus.max_steps._value

    @property
    def status_name(self) -> str | np.ndarray:
        """The status name(s) of :data:`REFINE_STATUS` (an array of names for a batch)."""
        return status_names(self.status, REFINE_STATUS)

    def __repr__(self) -> str:
        if isinstance(self.status, jax.core.Tracer):
            return "RefineResult(traced)"
        names = self.status_name
        status = names if isinstance(names, str) else list(names)
        std = np.asarray(self.std, dtype=np.float64)
        return (f"RefineResult(status={status}, pose={self.pose!r}, "
                f"pixel_size={_fmt(self.pixel_size)} units/px, std_x={_fmt(std[..., 0])} px, "
                f"std_y={_fmt(std[..., 1])} px, std_theta={_fmt(std[..., 2])} rad, "
                f"chi2={_fmt(self.chi2)}, steps={np.asarray(self.steps).tolist()}, "
                f"moved={_fmt(self.moved)} px)")


def _fmt(value) -> str:
    v = np.asarray(value, dtype=np.float64)
    if v.ndim == 0:
        return f"{v.item():.6g}"
    return np.array2string(v, precision=6, threshold=8, separator=", ")


@eqx.filter_jit
def fit_batch(image, offsets, poses0, s0, signs, grids, masks, camera, cfg):
    """:func:`fit_one` of markers with the layouts ``grids`` on crops of one image (vmapped)."""
    _TRACES[0] += 1

    one = trip_one(image.reshape(-1)[0])  # shared by the batch: the kernels' trip count

    def one_marker(o, p, s, sg, g, m):
        return fit_one(image, o, p, s, sg, GridCode(cfg.n_modules, cfg.period, g), m, camera,
                       cfg, one)

    return jax.vmap(one_marker)(offsets, poses0, s0, signs, grids, masks)


@eqx.filter_jit
def fit_images(images, poses0, s0, masks, camera, code, cfg):
    """:func:`fit_one` of one layout on whole images (vmapped) → :class:`RefineResult`."""
    _TRACES[0] += 1
    sign = jnp.asarray(1.0 if camera.polarity == "bright" else -1.0, images.dtype)
    zero = jnp.zeros(2, jnp.int32)

    one = trip_one(images.reshape(-1)[0])  # shared by the batch: the kernels' trip count

    def one_image(img, p, s, m):
        return fit_one(img, zero, p, s, sign, code, m, camera, cfg, one)

    out, steps, status, chi2, moved, std, sat = jax.vmap(one_image)(images, poses0, s0, masks)
    return RefineResult(pose=Pose(out[:, 0], out[:, 1], wrap_angle(out[:, 2])),
                        pixel_size=out[:, 3], background=out[:, 4], contrast=out[:, 5],
                        psf_sigma=out[:, 6], status=status, steps=steps, chi2=chi2,
                        moved=moved, std=std, saturated=sat)
