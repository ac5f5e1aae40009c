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
    side = size / pixel_size_min + 2 * (TAIL_SIGMAS * sigma + 0.75 + MAX_MOVE)
    return int(min(shape[0] * shape[1], 1024 * math.ceil((side + 2) ** 2 / 1024)))


def _near_pixels(x0, y0, th0, s0, cfg: Config, dtype):
    """The ``cfg.n_near`` crop pixels nearest the code (Chebyshev distance in the code frame):
    their flat indices and centres (px), and a 0/1 weight of the other (far) pixels."""
    rows, cols = cfg.crop
    idx = jnp.arange(rows * cols)
    if cfg.n_near < rows * cols:
        u, v = Pose(x0, y0, th0).to_code((idx % cols).astype(dtype),
                                         (idx // cols).astype(dtype), s0)
        _, near = jax.lax.top_k(-jnp.maximum(jnp.abs(u), jnp.abs(v)), cfg.n_near)
    else:
        near = idx
    px, py = (near % cols).astype(dtype), (near // cols).astype(dtype)
    far = jnp.ones(rows * cols, dtype).at[near].set(0.0)
    return near, px, py, far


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


def _uncertainty(r, jac, dof, noiseless, cfg: Config):
    """Reduced χ² and the Gauss–Newton standard errors of the scaled parameters from the
    residuals ``r`` and Jacobian ``jac`` at the fit (× √χ²_red when the noise is unknown; NaN
    without ``cfg.std``)."""
    chi2 = jnp.sum(r * r) / dof
    if not cfg.std:
        return chi2, jnp.full(cfg.n_par, jnp.nan, r.dtype)
    fisher = jac.T @ jac
    d = jnp.sqrt(jnp.diagonal(fisher))
    cov = jnp.linalg.inv(fisher / (d[:, None] * d[None, :])) / (d[:, None] * d[None, :])
    cov = cov * jnp.where(noiseless, chi2, 1.0)
    return chi2, jnp.sqrt(jnp.diagonal(cov))


SOLVED, MAX_STEPS, FAILED = 0, 1, 2
"""Outcomes of :func:`levenberg_marquardt`."""


def levenberg_marquardt(linearise, n_par: int, dtype, cfg: Config):
    """Minimise Σ r(p)² from p = 0 by Levenberg–Marquardt with Marquardt's scaling (Madsen,
    Nielsen & Tingleff, *Methods for non-linear least squares problems*, 2004, §3.2);
    ``linearise(p)`` gives r(p) and its Jacobian (R, n_par).

    Every trial point is linearised once (the model's closed-form Jacobian,
    :func:`hpjax.render._forward.coverage_jacobian`), so an accepted trial brings its Jacobian
    for the next step and the last one serves the standard errors: a fit costs one Jacobian
    per step, no separate model evaluation. The fit stops when a step changes every scaled
    parameter by less than atol + rtol·|p| (``cfg``) — the step it would take next is then
    (Gauss–Newton being quadratically convergent near a good fit) far below that. Returns p,
    its residuals and Jacobian, the steps taken and :data:`SOLVED`, :data:`MAX_STEPS` or
    :data:`FAILED` (the damping ran away: no step lowered the cost).
    """
    def cost_of(r):
        c = jnp.sum(r * r)
        return jnp.where(jnp.isfinite(c), c, jnp.inf)

    p0 = jnp.zeros(n_par, dtype)
    r0, j0 = linearise(p0)
    init = (p0, r0, j0, cost_of(r0), jnp.asarray(1e-3, dtype), jnp.asarray(0, jnp.int32),
            jnp.asarray(False), jnp.asarray(False))

    def cond(state):
        *_, steps, done, failed = state
        return (steps < cfg.max_steps) & ~done & ~failed

    def body(state):
        p, r, jac, cost, lam, steps, _, _ = state
        h = jac.T @ jac
        g = jac.T @ r
        diag = jnp.maximum(jnp.diagonal(h), jnp.finfo(dtype).tiny)
        step = jnp.linalg.solve(h + lam * jnp.diag(diag), -g)
        q = p + step
        rq, jq = linearise(q)
        cq = cost_of(rq)
        small = jnp.all(jnp.abs(step) <= cfg.atol + cfg.rtol * jnp.abs(q)) & jnp.isfinite(cq)
        accept = (cq <= cost) | small
        keep = lambda new, old: jnp.where(accept, new, old)
        lam = jnp.where(accept, jnp.maximum(lam / 4, 1e-9), lam * 8)
        return (keep(q, p), keep(rq, r), keep(jq, jac), keep(cq, cost), lam, steps + 1,
                accept & small, lam > 1e12)

    p, r, jac, _, _, steps, done, failed = jax.lax.while_loop(cond, body, init)
    outcome = jnp.where(done, SOLVED, jnp.where(failed, FAILED, MAX_STEPS))
    return p, r, jac, steps, outcome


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


def fit_one(image, offset, pose0, s0, sign, code, mask, camera: Camera, cfg: Config):
    """LM fit of one marker (layout ``code``: an :class:`HPCode`, or a :class:`GridCode` with a
    traced grid) on its crop; returns parameters, steps, status code, χ²_red, moved, stds and
    the fraction of modelled pixels at full scale.

    The model is rendered only on the ``cfg.n_near`` crop pixels nearest the code at the start
    pose (:func:`near_count`); the other pixels' model is the background level.
    """
    dtype = image.dtype
    crop = jax.lax.dynamic_slice(image, (offset[0], offset[1]), cfg.crop).reshape(-1)
    mask = mask.reshape(-1)
    # non-finite pixels (dead, NaN-flagged) get zero weight; fewer than half left: "non-finite"
    usable = jnp.isfinite(crop)
    crop = jnp.where(usable, crop, 0.0)
    enough = jnp.sum(mask * usable) >= 0.5 * jnp.sum(mask)
    mask = mask * usable
    half = cfg.n_modules * cfg.period / 4  # half side (physical units)
    x0 = pose0[0] - offset[1].astype(dtype)
    y0 = pose0[1] - offset[0].astype(dtype)
    th0 = pose0[2]
    sig0 = jnp.asarray(camera.psf_sigma, dtype)
    radius = half / s0
    saturation = None if camera.full_well is None else camera.full_well / camera.gain
    near, px, py, far = _near_pixels(x0, y0, th0, s0, cfg, dtype)

    def coverage(x, y, th, s, sig, jacobian=False):
        return coverage_at(code, Pose(x, y, th), s, sig, px, py, cfg.quadrature, cfg.reach,
                           cfg.chunk, low=True, jacobian=jacobian)

    cov0 = jnp.zeros(crop.shape, dtype).at[near].set(sign * coverage(x0, y0, th0, s0, sig0))
    b0, c0 = _linear_levels(crop, mask, cov0, camera, dtype)
    inv_std, noiseless = _noise_weights(b0 + c0 * cov0, mask, camera)
    start = (x0, y0, th0, s0, b0, c0, sig0, radius)
    data = (crop[near], inv_std[near], crop, inv_std * far)

    def linearise(p):
        """Residuals and their Jacobian in the scaled parameters (:func:`unpack`)."""
        img_near, w_near, img, w_far = data
        x, y, th, s, b, c, sig = unpack(p, start, cfg)
        cov, dcov = coverage(x, y, th, s, sig, jacobian=True)
        model = signal_levels(cov, b, c, sign, saturation)
        bg = b if saturation is None else jnp.minimum(b, saturation)
        c0 = start[5]
        # d(physical)/d(scaled): x, y, θ, s, σ; the levels' columns are b: c₀, c: c₀·cov
        chain = jnp.stack([jnp.ones_like(x), jnp.ones_like(x), 1 / radius, s / radius,
                           jnp.asarray(sig, dtype)])
        dmodel = sign * c * dcov * chain[None, :]
        dmodel = [dmodel[:, 0], dmodel[:, 1], dmodel[:, 2], dmodel[:, 3],
                  jnp.full_like(cov, c0), sign * c0 * cov] + (
                      [dmodel[:, 4]] if cfg.fit_psf else [])
        free = jnp.ones_like(cov) if saturation is None else (
            b + sign * c * cov < saturation).astype(dtype)
        free_bg = jnp.ones((), dtype) if saturation is None else (b < saturation).astype(dtype)
        zero_far = jnp.zeros_like(w_far)
        jac_near = jnp.stack(dmodel, axis=-1) * (-w_near * free)[:, None]
        jac_far = jnp.stack([zero_far] * 4 + [-w_far * c0 * free_bg] + [zero_far] * (
            cfg.n_par - 5), axis=-1)
        r = jnp.concatenate([w_near * (img_near - model), w_far * (img - bg)])
        return r, jnp.concatenate([jac_near, jac_far])

    p, r, jac, n_steps, result = levenberg_marquardt(linearise, cfg.n_par, dtype, cfg)
    dof = jnp.maximum(jnp.sum(mask > 0) - cfg.n_par, 1)
    chi2, sd = _uncertainty(r, jac, dof, noiseless, cfg)

    x, y, th, s, b, c, sig = unpack(p, start, cfg)
    moved = jnp.max(jnp.linalg.norm(corners(x, y, th, s, half) - corners(x0, y0, th0, s0, half),
                                    axis=-1))
    in_code = (mask[near] > 0) & (jnp.abs(cov0[near]) > 0.5)
    if cfg.full_scale is None:
        sat_frac = jnp.zeros((), dtype)
    else:  # pixels on a full-scale plateau (isolated clipped noise peaks do not count)
        top = plateau((crop >= cfg.full_scale - 0.5).reshape(cfg.crop)).reshape(-1)
        sat_frac = jnp.sum(in_code & top[near]) / jnp.maximum(jnp.sum(in_code), 1)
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
    steps : LM steps taken. chi2 : reduced χ² (the residual variance in DN² for a noiseless
        camera). moved : largest corner displacement from the start (px).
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

    def one(o, p, s, sg, g, m):
        return fit_one(image, o, p, s, sg, GridCode(cfg.n_modules, cfg.period, g), m, camera,
                       cfg)

    return jax.vmap(one)(offsets, poses0, s0, signs, grids, masks)


@eqx.filter_jit
def fit_images(images, poses0, s0, masks, camera, code, cfg):
    """:func:`fit_one` of one layout on whole images (vmapped) → :class:`RefineResult`."""
    _TRACES[0] += 1
    sign = jnp.asarray(1.0 if camera.polarity == "bright" else -1.0, images.dtype)
    zero = jnp.zeros(2, jnp.int32)

    def one(img, p, s, m):
        return fit_one(img, zero, p, s, sign, code, m, camera, cfg)

    out, steps, status, chi2, moved, std, sat = jax.vmap(one)(images, poses0, s0, masks)
    return RefineResult(pose=Pose(out[:, 0], out[:, 1], wrap_angle(out[:, 2])),
                        pixel_size=out[:, 3], background=out[:, 4], contrast=out[:, 5],
                        psf_sigma=out[:, 6], status=status, steps=steps, chi2=chi2,
                        moved=moved, std=std, saturated=sat)
