"""The compiled core of the ML refinement: one marker's Levenberg–Marquardt fit on its crop.

Residuals ``(image − model)/std`` with the model of :mod:`hpjax.render._forward` (the forward
model :func:`hpjax.render_image` and :func:`hpjax.crlb` use; here its float32 fast path,
:mod:`hpjax.render._fit_kernel`) on the pixels the code can reach
(:mod:`hpjax.estimate._refine_pixels`); elsewhere the model is the background. Solved by
:mod:`hpjax.estimate._refine_solver`; statuses and result in
:mod:`hpjax.estimate._refine_result`. For Gaussian noise this is the maximum-likelihood
estimate, which reaches the Cramér–Rao bound (Kay, *Fundamentals of Statistical Signal
Processing, Vol. 1*, 1993, ch. 7: the MLE is asymptotically efficient).
"""

from __future__ import annotations

import functools

import equinox as eqx
import jax
import jax.numpy as jnp

from .._batch import over_batch
from .._pose import Pose, wrap_angle
from ..layout import HPCode
from ..render._camera import Camera
from ..render._fit_kernel import fit_coverage, fit_pixels
from ..render._forward import coverage_at, pixel_variance, saturation_level, signal_levels
from ._refine_config import Config
from ._refine_pixels import near_pixels, select_pixels
from ._refine_result import RefineResult, RefineStatus, fit_status
from ._refine_solver import fit_uncertainty, gauss_newton
from ._saturation import SATURATED_FRACTION, plateau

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


def trip_one(x):
    """A traced 1 from the scalar ``x`` that XLA cannot fold to a constant (x == x is false for
    a NaN, x != x true): the trip count of :func:`hpjax.render._fit_kernel.computed_once`."""
    return (x == x).astype(jnp.int32) + (x != x).astype(jnp.int32)


def _usable_crop(image, offset, mask, cfg: Config):
    """The marker's crop of ``image`` at ``offset`` (row, col) and its mask, both flat, with
    the non-finite pixels (dead, NaN-flagged) set to 0 and given zero weight, and whether at
    least half of the mask's weight is left (else the fit is "non-finite")."""
    crop = jax.lax.dynamic_slice(image, (offset[0], offset[1]), cfg.crop).reshape(-1)
    mask = mask.reshape(-1)
    usable = jnp.isfinite(crop)
    crop = jnp.where(usable, crop, 0.0)
    enough = jnp.sum(mask * usable) >= 0.5 * jnp.sum(mask)
    return crop, mask * usable, enough


def _coverage_model(code, pose_start, s0, px, py, cfg: Config, dtype, one):
    """The code's coverage model on the modelled pixel centres ``px, py`` (px): a function
    ``coverage_on(pixels, x, y, θ, s, σ, jacobian, order)`` → the coverage (P,) and with
    ``jacobian`` its (P, 5) derivatives in x, y, θ, s and σ, in ``dtype``; and its ``pixels``.

    The fit kernel (:mod:`hpjax.render._fit_kernel`) on windows placed once at ``pose_start``
    (px, rad) and pixel size ``s0``; the general kernel on the whole grid when the sizes are
    unknown at trace time (``cfg.reach`` None). ``one``: the kernel's trip count.
    """
    if cfg.reach is None:  # sizes unknown at trace time: the general kernel on the whole grid
        def coverage_on(pix, x, y, th, s, sig, jacobian, order):
            return coverage_at(code, Pose(x, y, th), s, sig, pix[0], pix[1], order, None,
                               cfg.chunk, low=True, jacobian=jacobian)

        return coverage_on, (px, py)

    def coverage_on(pix, x, y, th, s, sig, jacobian, order):  # windows placed at the start
        out = fit_coverage(code, pix, pose_start, s0, Pose(x, y, th), s, sig, order,
                           jacobian, one)
        if not jacobian:
            return out.astype(dtype)
        return out[0].astype(dtype), jnp.stack(out[1], axis=-1).astype(dtype)

    return coverage_on, fit_pixels(code, pose_start, s0, px, py, cfg.reach)


def _least_squares_problem(coverage, cov0, modelled, whole, start, sign, saturation,
                           cfg: Config, dtype):
    """``system``, ``evaluate`` and ``predict`` of :func:`gauss_newton` for one marker's cost.

    ``modelled`` = (image (DN), 1/std weight (1/DN)) of the fitted pixels, whose model is the
    code at ``coverage(x, y, θ, s, σ, jacobian, order)`` (``cov0``: at the start); ``whole`` =
    (crop, 1/std, 0/1 weight of the far pixels) over the crop: the far pixels' model is the
    background, so they enter through three sums, centred on the start's level. ``start``:
    see :func:`unpack`; ``saturation``: the full-well level (DN) or None.
    """
    img_near, w_near = modelled
    crop, inv_std, far = whole
    b0, radius = start[4], start[7]
    w2_far = (inv_std * far) ** 2
    dev = crop - b0
    f0, f1, f2 = jnp.sum(w2_far), jnp.sum(w2_far * dev), jnp.sum(w2_far * dev * dev)
    unit_b = jnp.zeros(cfg.n_par, dtype).at[4].set(1.0)

    def residuals(p, cov):
        """Near residuals, the far pixels' cost and −½ its derivative in the level, and the
        (clipped) level less the start's."""
        x, y, th, s, b, c, sig = unpack(p, start, cfg)
        model = signal_levels(cov, b, c, sign, saturation)
        bg = b if saturation is None else jnp.minimum(b, saturation)
        d = bg - b0
        return w_near * (img_near - model), f2 - 2 * d * f1 + d * d * f0, f1 - d * f0, d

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
        r, far_cost, far_grad, d = residuals(p, cov)
        jac = jacobian(p, cov, dcov)
        slope = far_slope(p)
        h = jac.T @ jac + (slope * slope * f0) * jnp.outer(unit_b, unit_b)
        g = jac.T @ r + (slope * far_grad) * unit_b
        return jnp.sum(r * r) + far_cost, g, h, (jac, slope, r, d)

    def evaluate(q, kept):
        jac, slope = kept[:2]
        x, y, th, s, _, _, sig = unpack(q, start, cfg)
        r, far_cost, far_grad, _ = residuals(q, coverage(x, y, th, s, sig, False,
                                                           cfg.quadrature))
        return jnp.sum(r * r) + far_cost, jac.T @ r + (slope * far_grad) * unit_b

    def predict(step, kept):
        jac, slope, r, d = kept
        r_new = r + jac @ step
        d = d - slope * step[4]  # the far pixels' level after the step, relative to b0
        return jnp.sum(r_new * r_new) + f2 - 2 * d * f1 + d * d * f0

    return system, evaluate, predict


def _saturated_fraction(crop, in_code, at, cfg: Config, dtype):
    """Fraction of the code's modelled dot pixels (``in_code`` at crop indices ``at``) on a
    full-scale plateau (isolated clipped noise peaks do not count); 0 without a full scale."""
    if cfg.full_scale is None:
        return jnp.zeros((), dtype)
    top = plateau((crop >= cfg.full_scale - 0.5).reshape(cfg.crop)).reshape(-1)
    return jnp.sum(in_code & top[at]) / jnp.maximum(jnp.sum(in_code), 1)


def fit_one(image, offset, pose0, s0, sign, code, mask, camera: Camera, cfg: Config, one=None):
    """LM fit of one marker (layout ``code``: an :class:`HPCode`, or a :class:`GridCode` with a
    traced grid) on its crop; returns parameters, steps, status code, χ²_red, moved, stds and
    the fraction of modelled pixels at full scale.

    The model is rendered only on the ``cfg.n_near`` crop pixels nearest the code at the start
    pose (:func:`hpjax.estimate._refine_pixels.near_count`); the other pixels' model is the
    background level (their sums enter the normal equations in closed form). ``one``:
    :func:`trip_one` of a value shared by a vmapped batch (the image), or None (from the crop).
    """
    dtype = image.dtype
    crop, mask, enough = _usable_crop(image, offset, mask, cfg)
    one = trip_one(crop[0]) if one is None else one
    half = cfg.n_modules * cfg.period / 4  # half side (physical units)
    x0 = pose0[0] - offset[1].astype(dtype)
    y0 = pose0[1] - offset[0].astype(dtype)
    th0 = pose0[2]
    sig0 = jnp.asarray(camera.psf_sigma, dtype)
    radius = half / s0
    saturation = saturation_level(camera)
    near, at, used, px, py, far = near_pixels(x0, y0, th0, s0, cfg, dtype)
    coverage_on, pixels = _coverage_model(code, Pose(x0, y0, th0), s0, px, py, cfg, dtype, one)

    cov0 = coverage_on(pixels, x0, y0, th0, s0, sig0, False, cfg.quadrature)
    cov0_crop = jnp.zeros(crop.shape, dtype).at[near].set(sign * cov0, mode="drop")
    b0, c0 = _linear_levels(crop, mask, cov0_crop, camera, dtype)
    inv_std, noiseless = _noise_weights(b0 + c0 * cov0_crop, mask, camera)
    start = (x0, y0, th0, s0, b0, c0, sig0, radius)
    in_code = (mask[at] * used > 0) & (jnp.abs(cov0) > 0.5)  # (for the saturation check)
    at_all = at
    n_used = jnp.sum((mask > 0) * far) + jnp.sum((mask[at] > 0) * used)
    if cfg.n_fit:  # only the pixels that carry the information (module edges, a few flat)
        keep, kept = select_pixels(cov0, used, at, cfg, dtype)
        at, used, cov0 = at[keep], used[keep] * kept, cov0[keep]
        pixels = jax.tree.map(lambda a: a[..., keep], pixels)
        n_used = jnp.sum((mask > 0) * far) + jnp.sum((mask[at] > 0) * used)
    system, evaluate, predict = _least_squares_problem(
        functools.partial(coverage_on, pixels), cov0, (crop[at], inv_std[at] * used),
        (crop, inv_std, far), start, sign, saturation, cfg, dtype)

    p, cost, fisher, n_steps, result = gauss_newton(system, evaluate, predict, cfg.n_par,
                                                    dtype, noiseless, cfg)
    dof = jnp.maximum(n_used - cfg.n_par, 1)
    chi2, sd = fit_uncertainty(cost, fisher, dof, noiseless, cfg)

    x, y, th, s, b, c, sig = unpack(p, start, cfg)
    moved = jnp.max(jnp.linalg.norm(corners(x, y, th, s, half) - corners(x0, y0, th0, s0, half),
                                    axis=-1))
    sat_frac = _saturated_fraction(crop, in_code, at_all, cfg, dtype)
    finite = jnp.all(jnp.isfinite(p)) & jnp.isfinite(chi2) & enough
    status = fit_status(result, finite, moved, jnp.all(p == 0), sd, chi2, noiseless,
                        sat_frac > SATURATED_FRACTION, cfg)
    keep = (status == RefineStatus.converged) | (status == RefineStatus.max_steps)
    out = jnp.stack([x + offset[1].astype(dtype), y + offset[0].astype(dtype), th, s, b, c,
                     jnp.asarray(sig, dtype)])
    out = jnp.where(keep, out, jnp.stack([pose0[0], pose0[1], th0, s0, b0, c0, sig0]))
    std = jnp.stack([sd[0], sd[1], sd[2] / radius, s * sd[3] / radius])
    return (out, n_steps, status._value.astype(jnp.int32), chi2, moved, std,
            sat_frac)


def _vmapped(fn, *args):
    """``jax.vmap(fn)(*args)``, a batch of one unbatched (:func:`hpjax._batch.over_batch`)."""
    return over_batch(lambda a: fn(*a), args, lambda f, a: jax.vmap(f)(a))


@eqx.filter_jit
def fit_batch(image, offsets, poses0, s0, signs, grids, masks, camera, cfg):
    """:func:`fit_one` of markers with the layouts ``grids`` on crops of one image (vmapped)."""
    _TRACES[0] += 1

    one = trip_one(image.reshape(-1)[0])  # shared by the batch: the kernels' trip count

    def one_marker(o, p, s, sg, g, m):
        return fit_one(image, o, p, s, sg, GridCode(cfg.n_modules, cfg.period, g), m, camera,
                       cfg, one)

    return _vmapped(one_marker, offsets, poses0, s0, signs, grids, masks)


@eqx.filter_jit
def fit_images(images, poses0, s0, masks, camera, code, cfg):
    """:func:`fit_one` of one layout on whole images (vmapped) → :class:`RefineResult`."""
    _TRACES[0] += 1
    sign = jnp.asarray(1.0 if camera.polarity == "bright" else -1.0, images.dtype)
    zero = jnp.zeros(2, jnp.int32)

    one = trip_one(images.reshape(-1)[0])  # shared by the batch: the kernels' trip count

    def one_image(img, p, s, m):
        return fit_one(img, zero, p, s, sign, code, m, camera, cfg, one)

    out, steps, status, chi2, moved, std, sat = _vmapped(one_image, images, poses0, s0, masks)
    return RefineResult(pose=Pose(out[:, 0], out[:, 1], wrap_angle(out[:, 2])),
                        pixel_size=out[:, 3], background=out[:, 4], contrast=out[:, 5],
                        psf_sigma=out[:, 6], status=status, steps=steps, chi2=chi2,
                        moved=moved, std=std, saturated=sat)
