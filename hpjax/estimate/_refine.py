"""``refine``: maximum-likelihood refinement of measured markers against the renderer.

Each marker's pose (x, y, θ) and pixel size are fitted, with the background, contrast and PSF σ
as nuisance parameters, by Levenberg–Marquardt (optimistix) on a square crop of the image around
the marker: residuals ``(image − model)/std`` with the model rendered by the same forward model as
:func:`hpjax.render_image` (its kernel :func:`hpjax.render._optics.code_coverage`, evaluated only on
the pixels the code can reach; elsewhere the model is the background). For Gaussian noise this is
the maximum-likelihood estimate, which reaches the Cramér–Rao bound of :func:`hpjax.crlb` (Kay,
*Fundamentals of Statistical Signal Processing, Vol. 1*, 1993, ch. 7: the MLE is asymptotically
efficient).

:func:`refine` is the host-side interface (markers from :func:`hpjax.detect`, crops, masks of
other markers, per-marker layouts); :func:`refine_batch` is its jit/vmap-able core for a batch of
images of one layout (:class:`hpjax.HPCode` or a finder-less :class:`hpjax.DotPatch`) from
starting poses, for studies and scripts. Both run the same per-marker fit.

Refinement needs the forward model, so — like the bound — this module imports the renderer
(DESIGN §3: the only other place that does is :mod:`hpjax.bounds`).
"""

from __future__ import annotations

import dataclasses
import math
import warnings
from collections.abc import Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
from jaxtyping import Array, Float, Int

from .._pose import Pose, wrap_angle
from ..bounds import chunk_size, pixel_variance
from ..layout import HPCode
from ..render._camera import Camera
from ..render._optics import TAIL_SIGMAS, code_coverage, window_reach
from ._marker import STATUS_OK, Marker

REFINE_STATUS = ("converged", "max-steps", "non-finite", "moved-too-far", "border", "failed",
                 "overlap")
"""Values of ``quality["refine_status"]``; the integer codes of the compiled core index this."""

MAX_MOVE = 1.0
"""px: a fit that moves any corner of the code farther than this from the start is rejected."""

SIGMA_HEADROOM = 1.2
"""The model's module window is sized for a PSF σ up to this × the starting σ (beyond, the
truncation at 6.5·1.2 = 7.8 starting σ still leaves an erf tail far below 1e-8 of the contrast
for a σ 50 % larger)."""

_CONVERGED, _MAX_STEPS, _NON_FINITE, _MOVED, _BORDER, _FAILED = range(6)

_TRACES = [0]
"""Number of times the compiled core was traced (tests check one compilation per batch)."""


class _GridCode(HPCode):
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


class _Config(eqx.Module):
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


def _unpack(p, start, cfg: _Config):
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


def _corners(x, y, th, s, half):
    """Image positions (px) of the code's four corners, (4, 2)."""
    u = jnp.array([-1.0, 1.0, 1.0, -1.0], dtype=jnp.result_type(x)) * half
    v = jnp.array([-1.0, -1.0, 1.0, 1.0], dtype=jnp.result_type(x)) * half
    c, sn = jnp.cos(th), jnp.sin(th)
    return jnp.stack([x + (c * u - sn * v) / s, y + (sn * u + c * v) / s], axis=-1)


def _near_count(size: float, pixel_size_min: float, sigma: float, shape) -> int:
    """Static number of pixels the model is rendered on: every pixel centre within
    6.5σ + 0.75 + ``MAX_MOVE`` px of the code's N·λ/2 square (``size``, physical units) at the
    smallest pixel size, at any angle (a convex set of side L holds ≤ (L + 2)² pixel centres);
    beyond, the renderer's coverage is < 1e-10 and the model is the background. Rounded up to
    a multiple of 1024: it is a compile-time size, and refining a stream of images, whose
    pixel sizes all differ a little, must not compile anew for each (one compilation per image
    crashed XLA after ≈ 100 in the 200-image acceptance sweep)."""
    side = size / pixel_size_min + 2 * (TAIL_SIGMAS * sigma + 0.75 + MAX_MOVE)
    return int(min(shape[0] * shape[1], 1024 * math.ceil((side + 2) ** 2 / 1024)))


def _coverage_at(code, pose, pixel_size, psf_sigma, px, py, cfg: _Config):
    """The renderer's coverage (:func:`hpjax.render._optics.code_coverage`, the kernel of
    :func:`hpjax.render_image`) at flat pixel centres ``px, py`` (px), ``cfg.chunk`` pixels at a
    time."""
    n = px.shape[0]
    ch = min(cfg.chunk, n)
    n_chunks = -(-n // ch)
    if n_chunks == 1:
        return code_coverage(code, pose, pixel_size, psf_sigma, px, py, cfg.quadrature,
                             cfg.reach)
    pad = n_chunks * ch - n
    xy = (jnp.pad(px, (0, pad)).reshape(n_chunks, ch), jnp.pad(py, (0, pad)).reshape(n_chunks, ch))
    out = jax.lax.map(lambda a: code_coverage(code, pose, pixel_size, psf_sigma, a[0], a[1],
                                              cfg.quadrature, cfg.reach), xy)
    return out.reshape(-1)[:n]


def _fit_one(image, offset, pose0, s0, sign, code, mask, camera: Camera, cfg: _Config):
    """LM fit of one marker (layout ``code``: an :class:`HPCode`, or a :class:`_GridCode` with a
    traced grid) on its crop; returns parameters, steps, status, χ²_red, moved, stds.

    The model is rendered only on the ``cfg.n_near`` crop pixels nearest the code at the start
    pose (:func:`_near_count`); the other pixels' model is the background level.
    """
    dtype = image.dtype
    rows, cols = cfg.crop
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

    # the pixels the code can reach: the n_near nearest (Chebyshev distance in the code frame)
    idx = jnp.arange(rows * cols)
    if cfg.n_near < rows * cols:
        u, v = Pose(x0, y0, th0).to_code((idx % cols).astype(dtype),
                                         (idx // cols).astype(dtype), s0)
        _, near = jax.lax.top_k(-jnp.maximum(jnp.abs(u), jnp.abs(v)), cfg.n_near)
    else:
        near = idx
    px, py = (near % cols).astype(dtype), (near // cols).astype(dtype)
    far = jnp.ones(rows * cols, dtype).at[near].set(0.0)

    def levels(x, y, th, s, sig, b, c):
        """Model on the near pixels, and the background level elsewhere (DN)."""
        model = b + sign * c * _coverage_at(code, Pose(x, y, th), s, sig, px, py, cfg)
        if saturation is not None:
            return jnp.minimum(model, saturation), jnp.minimum(b, saturation)
        return model, b

    # start of background and contrast: linear least squares on the start coverage
    cov0 = jnp.zeros(rows * cols, dtype).at[near].set(
        sign * _coverage_at(code, Pose(x0, y0, th0), s0, sig0, px, py, cfg))
    m = mask
    sm, sg, sgg = jnp.sum(m), jnp.sum(m * cov0), jnp.sum(m * cov0 * cov0)
    si, sgi = jnp.sum(m * crop), jnp.sum(m * cov0 * crop)
    det = sm * sgg - sg * sg
    b_ls = (sgg * si - sg * sgi) / det
    c_ls = (sm * sgi - sg * si) / det
    good = jnp.isfinite(b_ls) & jnp.isfinite(c_ls) & (c_ls > 0) & (det > 1e-6 * sm * sgg)
    b0 = jnp.where(good, b_ls, jnp.asarray(camera.background, dtype))
    c0 = jnp.where(good, c_ls, jnp.asarray(camera.contrast, dtype))

    # fixed noise weights from the start model: read² (+ signal/gain when camera.gain is set;
    # + 1/12 DN² when quantised); unit weights when the camera has no noise
    mu0 = b0 + c0 * cov0
    if camera.gain is None:
        noiseless = jnp.asarray(camera.read_noise) <= 0
        var = jnp.where(noiseless, 1.0, pixel_variance(mu0, camera, "read"))
    else:  # at least one electron of shot noise where the signal is ≤ 0
        noiseless = jnp.asarray(False)
        var = jnp.maximum(pixel_variance(mu0, camera, "shot"), (1 / camera.gain) ** 2)
    inv_std = m / jnp.sqrt(var)

    start = (x0, y0, th0, s0, b0, c0, sig0, radius)
    data = (crop[near], inv_std[near], crop, inv_std * far)

    def residuals(p, args):
        img_near, w_near, img, w_far = args
        x, y, th, s, b, c, sig = _unpack(p, start, cfg)
        model, bg = levels(x, y, th, s, sig, b, c)
        return jnp.concatenate([w_near * (img_near - model), w_far * (img - bg)])

    n_par = 7 if cfg.fit_psf else 6
    p0 = jnp.zeros(n_par, dtype)
    solver = optx.LevenbergMarquardt(rtol=cfg.rtol, atol=cfg.atol)
    sol = optx.least_squares(residuals, solver, p0, args=data, max_steps=cfg.max_steps,
                             throw=False)
    p = sol.value
    steps = sol.stats["num_steps"]

    dof = jnp.maximum(jnp.sum(m > 0) - n_par, 1)
    if cfg.std:
        r, lin = jax.linearize(lambda q: residuals(q, data), p)
        chi2 = jnp.sum(r * r) / dof
        # Gauss–Newton covariance at the solution (× χ²_red when the noise is unknown)
        jac = jax.vmap(lin, out_axes=1)(jnp.eye(n_par, dtype=dtype))
        fisher = jac.T @ jac
        d = jnp.sqrt(jnp.diagonal(fisher))
        cov = jnp.linalg.inv(fisher / (d[:, None] * d[None, :])) / (d[:, None] * d[None, :])
        cov = cov * jnp.where(noiseless, chi2, 1.0)
        sd = jnp.sqrt(jnp.diagonal(cov))
    else:
        r = residuals(p, data)
        chi2 = jnp.sum(r * r) / dof
        sd = jnp.full(n_par, jnp.nan, dtype)

    x, y, th, s, b, c, sig = _unpack(p, start, cfg)
    moved = jnp.max(jnp.linalg.norm(_corners(x, y, th, s, half) - _corners(x0, y0, th0, s0, half),
                                    axis=-1))
    finite = jnp.all(jnp.isfinite(p)) & jnp.isfinite(chi2) & enough
    status = jnp.where(
        sol.result == optx.RESULTS.successful, _CONVERGED,
        jnp.where(sol.result == optx.RESULTS.nonlinear_max_steps_reached, _MAX_STEPS, _FAILED))
    status = jnp.where(finite, status, _NON_FINITE)
    status = jnp.where(finite & (moved > MAX_MOVE), _MOVED, status)
    keep = (status == _CONVERGED) | (status == _MAX_STEPS)
    out = jnp.stack([x + offset[1].astype(dtype), y + offset[0].astype(dtype), th, s, b, c,
                     jnp.asarray(sig, dtype)])
    start_out = jnp.stack([pose0[0], pose0[1], th0, s0, b0, c0, sig0])
    out = jnp.where(keep, out, start_out)
    std = jnp.stack([sd[0], sd[1], sd[2] / radius, s * sd[3] / radius])
    return out, steps, status, chi2, moved, std


@eqx.filter_jit
def _fit_batch(image, offsets, poses0, s0, signs, grids, masks, camera, cfg):
    _TRACES[0] += 1
    def one(o, p, s, sg, g, m):
        return _fit_one(image, o, p, s, sg, _GridCode(cfg.n_modules, cfg.period, g), m, camera,
                        cfg)

    return jax.vmap(one)(offsets, poses0, s0, signs, grids, masks)


class RefineResult(eqx.Module):
    """Result of :func:`refine_batch`, batch axes first.

    Attributes
    ----------
    pose : refined pose (px, rad; θ wrapped to (−π, π]); the start where the fit is rejected.
    pixel_size : refined pixel size (physical units per px).
    background, contrast : fitted levels (DN). psf_sigma : fitted (or fixed) PSF σ (px).
    status : int, index into :data:`REFINE_STATUS` (0 "converged", 1 "max-steps": both keep
        the fit; 2 "non-finite", 3 "moved-too-far", 5 "failed": the start is kept).
    steps : LM steps taken. chi2 : reduced χ² (the residual variance in DN² for a noiseless
        camera). moved : largest corner displacement from the start (px).
    std : Gauss–Newton standard errors of (x px, y px, θ rad, pixel size), (*batch, 4).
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

    @property
    def ok(self):
        """True where the fit is kept ("converged" or "max-steps")."""
        return self.status <= _MAX_STEPS


def _concrete(x) -> float | None:
    try:
        return float(np.asarray(x))
    except Exception:  # a tracer
        return None


def _fit_dtype(dtype):
    """float64 when x64 is on (optimistix mixes its float64 damping into a float32 problem),
    else float32 throughout."""
    if not jnp.issubdtype(dtype, jnp.floating) or jax.config.jax_enable_x64:
        return jnp.result_type(float)
    return dtype


def _tolerances(dtype, rtol, atol) -> tuple[float, float]:
    floor = 10 * math.sqrt(float(jnp.finfo(dtype).eps))  # 1.5e-7 (float64), 3.5e-3 (float32)
    return max(float(rtol), floor), max(float(atol), floor)


@eqx.filter_jit
def _core(images, poses0, s0, masks, camera, code, cfg):
    _TRACES[0] += 1
    sign = jnp.asarray(1.0 if camera.polarity == "bright" else -1.0, images.dtype)
    zero = jnp.zeros(2, jnp.int32)

    def one(img, p, s, m):
        return _fit_one(img, zero, p, s, sign, code, m, camera, cfg)

    out, steps, status, chi2, moved, std = jax.vmap(one)(images, poses0, s0, masks)
    return RefineResult(pose=Pose(out[:, 0], out[:, 1], wrap_angle(out[:, 2])),
                        pixel_size=out[:, 3], background=out[:, 4], contrast=out[:, 5],
                        psf_sigma=out[:, 6], status=status, steps=steps, chi2=chi2,
                        moved=moved, std=std)


def refine_batch(
    images,
    code: HPCode,
    pose: Pose,
    pixel_size,
    camera: Camera,
    *,
    mask=None,
    fit_psf: bool = True,
    max_steps: int = 50,
    rtol: float = 1e-5,
    atol: float = 1e-5,
    pixel_size_hint: float | None = None,
    psf_sigma_hint: float | None = None,
    std: bool = True,
) -> RefineResult:
    """Maximum-likelihood refinement of one layout in a batch of images: the core of
    :func:`refine`, jit-compiled, usable inside ``jit``/``vmap``/``lax.map``.

    Each image shows ``code`` (any :class:`hpjax.HPCode`, :class:`hpjax.DotPatch` included) with
    ``camera.polarity``; Levenberg–Marquardt (optimistix) fits x, y (px), θ (rad), the pixel
    size, the background and contrast (DN) and, when ``fit_psf``, the PSF σ (px) on the whole
    image, from the start ``pose``/``pixel_size``, minimising Σ ((image − model)/std)² (the
    Gaussian ML estimate; Kay 1993, ch. 7), exactly as :func:`refine` does on its crops: same
    model, weights (read noise, shot noise with ``camera.gain``, +1/12 DN² when quantised),
    parameter scaling, tolerances and status codes.

    Parameters
    ----------
    images : (rows, cols) or (batch, rows, cols), ``camera.shape`` per image (DN).
    code : the layout (static: a new layout compiles anew).
    pose : start poses (px, rad), fields of shape () or (batch,).
    pixel_size : start pixel size(s) (physical units per px), () or (batch,).
    camera : noise model, polarity and starting PSF σ as for :func:`refine`.
    mask : optional (rows, cols) or (batch, rows, cols) pixel weights (0 excludes a pixel).
    fit_psf, max_steps, rtol, atol : as for :func:`refine`.
    pixel_size_hint : the pixel size (static) the compiled model is sized for: it serves
        pixel sizes within ±5 % of it (module window, set of rendered pixels). None: the start
        ``pixel_size`` when it is concrete (its extremes), else ``camera.pixel_size``; when
        neither is concrete the model sums the whole grid at every pixel (correct, much slower
        and larger; a warning says so). A Camera built inside ``jit`` has traced fields: build
        it outside, or give both hints.
    psf_sigma_hint : the starting PSF σ (px, static) the model is sized for; None:
        ``camera.psf_sigma`` when it is concrete.
    std : compute the Gauss–Newton standard errors (one more Jacobian); else ``std`` is NaN.

    Returns
    -------
    :class:`RefineResult` with the batch shape of ``images`` (no batch axis for one image).
    """
    if not isinstance(code, HPCode):
        raise ValueError(f"refine_batch expects an HPCode layout, got {type(code).__name__}")
    images = jnp.asarray(images)
    single = images.ndim == 2
    if images.ndim not in (2, 3):
        raise ValueError(f"images must be (rows, cols) or (batch, rows, cols), got {images.shape}")
    if tuple(images.shape[-2:]) != tuple(camera.shape):
        raise ValueError(f"image shape {images.shape[-2:]} differs from camera.shape "
                         f"{camera.shape}")
    if int(max_steps) < 1:
        raise ValueError(f"max_steps must be ≥ 1, got {max_steps}")
    dtype = _fit_dtype(images.dtype)
    images = images.astype(dtype)
    if single:
        images = images[None]
    batch = images.shape[0]
    poses0 = jnp.stack([jnp.broadcast_to(jnp.asarray(v, dtype), (batch,))
                        for v in (pose.x, pose.y, pose.theta)], axis=-1)
    s0 = jnp.broadcast_to(jnp.asarray(pixel_size, dtype), (batch,))
    if mask is None:
        masks = jnp.ones((batch, *camera.shape), dtype)
    else:
        masks = jnp.broadcast_to(jnp.asarray(mask, dtype), (batch, *camera.shape))
    rtol, atol = _tolerances(dtype, rtol, atol)
    rows, cols = camera.shape
    sigma0 = _concrete(camera.psf_sigma) if psf_sigma_hint is None else float(psf_sigma_hint)
    if pixel_size_hint is not None:
        s_lo = s_hi = float(pixel_size_hint)
    else:
        s_lo = s_hi = None
        for ref in (pixel_size, camera.pixel_size):
            try:
                s_lo, s_hi = float(np.min(np.asarray(ref))), float(np.max(np.asarray(ref)))
                break
            except Exception:  # a tracer
                continue
    if s_lo is None or sigma0 is None:
        warnings.warn("refine_batch: the pixel size or camera.psf_sigma is traced, so the model "
                      "sums the whole module grid at every pixel (slow, memory-hungry); build "
                      "the Camera outside jit or pass pixel_size_hint= and psf_sigma_hint=",
                      stacklevel=2)
        reach, n_near = None, rows * cols
    else:
        sigma_cap = SIGMA_HEADROOM * sigma0 if fit_psf else sigma0
        reach = window_reach(code, 1.05 * s_hi, sigma_cap)
        n_near = _near_count(code.size, s_lo / 1.05, sigma_cap, (rows, cols))
    n_par = 7 if fit_psf else 6
    cfg = _Config(n_modules=code.n_modules, period=code.period, crop=(rows, cols), reach=reach,
                  chunk=chunk_size(n_near, camera.quadrature, (code,), (reach,), n_par + 1,
                                   batch),
                  quadrature=camera.quadrature, fit_psf=bool(fit_psf),
                  max_steps=int(max_steps), rtol=rtol, atol=atol, n_near=n_near, std=bool(std))
    res = _core(images, poses0, s0, masks, camera, code, cfg)
    return jax.tree.map(lambda a: a[0], res) if single else res


# ------------------------------------------------------------------------------------------
# host side
# ------------------------------------------------------------------------------------------
def _finite_pose(mk: Marker) -> bool:
    vals = [float(np.asarray(v)) for v in (mk.pose.x, mk.pose.y, mk.pose.theta, mk.pixel_size)]
    return bool(np.all(np.isfinite(vals))) and vals[3] > 0


def _footprint_mask(rows, cols, r0, c0, mk: Marker, margin_px: float) -> np.ndarray:
    """Crop pixels (rows×cols at offset r0, c0) within ``margin_px`` of marker ``mk``'s code
    (its N·λ/2 square, whatever the layout)."""
    yy, xx = np.mgrid[r0:r0 + rows, c0:c0 + cols].astype(float)
    s = float(mk.pixel_size)
    th = float(np.asarray(mk.pose.theta))
    dx, dy = xx - float(np.asarray(mk.pose.x)), yy - float(np.asarray(mk.pose.y))
    u = (np.cos(th) * dx + np.sin(th) * dy) * s
    v = (-np.sin(th) * dx + np.cos(th) * dy) * s
    half = mk.n_modules * mk.period / 4 + margin_px * s
    return (np.abs(u) <= half) & (np.abs(v) <= half)


def _id_mask(rows, cols, r0, c0, mk: Marker, margin_px: float) -> np.ndarray:
    """Crop pixels near the ID-bit modules (used when the ID is unknown, ``id < 0``)."""
    code = HPCode(mk.n_modules, mk.period, 0)
    yy, xx = np.mgrid[r0:r0 + rows, c0:c0 + cols].astype(float)
    s = float(mk.pixel_size)
    th = float(np.asarray(mk.pose.theta))
    dx, dy = xx - float(np.asarray(mk.pose.x)), yy - float(np.asarray(mk.pose.y))
    u = (np.cos(th) * dx + np.sin(th) * dy) * s
    v = (-np.sin(th) * dx + np.cos(th) * dy) * s
    reach = code.module_size / 2 + margin_px * s
    out = np.zeros((rows, cols), bool)
    for bu, bv in code.id_bit_centres():
        out |= (np.abs(u - bu) <= reach) & (np.abs(v - bv) <= reach)
    return out


def _next_pow2(n: int) -> int:
    return 1 << max(0, (int(n) - 1).bit_length())


def refine(
    image,
    markers: Sequence[Marker],
    camera: Camera,
    *,
    fit_psf: bool = True,
    max_steps: int = 50,
    rtol: float = 1e-5,
    atol: float = 1e-5,
    throw: bool = False,
    codes: HPCode | Sequence[HPCode | None] | None = None,
) -> list[Marker]:
    """Maximum-likelihood refinement of markers' poses against the differentiable renderer.

    For each marker with ``status == "ok"``, Levenberg–Marquardt (``optx.LevenbergMarquardt``)
    fits x, y (px), θ (rad) and the pixel size (physical units per px), with the background,
    contrast (DN) and — when ``fit_psf`` — the PSF σ (px) as nuisance parameters, minimising
    Σ ((image − model)/std)² over a square crop around the marker (the code's bounding size at
    its angle + a PSF margin, the same static size for every marker of a batch). The model is
    rendered only on the crop pixels the code can reach (the background elsewhere). Pixels of
    other markers' codes inside the crop get zero weight; so do the ID-bit modules of a marker
    whose ID is unknown (``id = −1``). All markers with the
    same N and period (any ID or polarity) are fitted in one compiled, vmapped solve (batch
    padded to a power of two, so the compilation is reused for other images).

    Parameters
    ----------
    image : 2-D image (DN), ``camera.shape``. Fitted in float64 when ``jax_enable_x64`` is on
        (whatever the image dtype), else in float32.
    markers : measured markers (e.g. from :func:`hpjax.detect`); their pose, pixel size, N,
        period, ID and polarity give the model and the starting point.
    camera : the noise model — ``read_noise`` (DN), and shot noise when ``gain`` (electrons/DN)
        is set: std² = read² + signal/gain (+1/12 DN² when ``bits`` is set), with the signal of
        the start model (fixed weights); unit weights when the camera has no noise — and the
        starting values of the nuisance parameters: ``psf_sigma`` (px); ``background`` and
        ``contrast`` (DN) are used only if the linear least-squares start from the crop fails.
        ``quadrature`` is the model's pixel-integration order; ``full_well`` clips the model.
    fit_psf : fit the PSF σ (else it stays at ``camera.psf_sigma``).
    max_steps : LM step limit.
    rtol, atol : optimistix's Cauchy termination tolerances, on the scaled parameters
        (px-like) and on each normalised residual, floored at 10·√ε of the image dtype
        (1.5e-7 in float64, 3.5e-3 in float32). The default 1e-5 stops about one Gauss–Newton
        step after the pose is fixed to ≈ 1e-9 px; much smaller values (1e-10) ask for changes
        below the float64 resolution of χ² on a noisy image, where LM's trust-region test only
        sees rounding, so a converged fit then idles for 10–30 more steps (measured) before it
        is allowed to terminate, without changing the result by more than 1e-9 px.
    throw : raise ``RuntimeError`` (host side, after the whole batch ran) when a fit ended
        with "max-steps", "non-finite", "failed" or "moved-too-far".
    codes : the layout of each marker (one per marker, None for "from the marker"), or one
        layout for all: any :class:`HPCode`, e.g. a :class:`hpjax.DotPatch` (finder-less, any
        odd N ≥ 3). Its ``n_modules`` and ``period`` must be the marker's; its grid replaces
        the marker's ``HPCode(n_modules, period, id)`` and no ID bits are masked. Default:
        from the markers.

    Returns
    -------
    New :class:`Marker` objects, in the input order (``dataclasses.replace``): refined ``pose``
    and ``pixel_size``, and ``quality`` entries

    - ``refine_status``: "converged"; "max-steps" (the last LM iterate is kept); "non-finite",
      "failed", "moved-too-far" (a corner moved more than 1 px): the start pose is kept;
      "border" (the code is not fully inside the image) and "overlap" (another marker covers
      half of it): not fitted, pose unchanged;
    - ``refine_steps``, ``refine_chi2`` (reduced χ²; the residual variance in DN² when the
      camera has no noise), ``refine_moved`` (px, largest corner displacement);
    - ``background``, ``contrast`` (DN), ``psf_sigma`` (px): the fitted nuisance parameters;
    - ``refine_std_x``, ``refine_std_y`` (px), ``refine_std_theta`` (rad),
      ``refine_std_pixel_size``: Gauss–Newton standard errors (NaN when the start is kept).

    ``Marker.status`` is not changed; markers whose status is not "ok" pass through unchanged.
    """
    img = jnp.asarray(image)
    if img.ndim != 2:
        raise ValueError(f"refine expects a 2-D image, got shape {img.shape}")
    img = img.astype(_fit_dtype(img.dtype))
    if tuple(img.shape) != tuple(camera.shape):
        raise ValueError(f"image shape {img.shape} differs from camera.shape {camera.shape}")
    if int(max_steps) < 1:
        raise ValueError(f"max_steps must be ≥ 1, got {max_steps}")
    markers = list(markers)
    for mk in markers:
        if not isinstance(mk, Marker):
            raise ValueError(f"refine expects Marker objects, got {type(mk).__name__}")
    layouts = _layouts(markers, codes)
    rows, cols = img.shape
    dtype = img.dtype
    rtol, atol = _tolerances(dtype, rtol, atol)
    sigma0 = float(np.asarray(camera.psf_sigma))
    sigma_cap = SIGMA_HEADROOM * sigma0 if fit_psf else sigma0
    margin = math.ceil(3 * sigma_cap + 1.5)  # px around the code's bounding box
    fp_margin = 3 * sigma0 + 1  # px: blurred code edge

    out: list[Marker] = list(markers)
    todo = [i for i, mk in enumerate(markers) if mk.status == STATUS_OK]
    for i in todo:
        mk = markers[i]
        if mk.polarity not in ("bright", "dark"):
            raise ValueError(f"marker {mk.id}: polarity must be 'bright' or 'dark'")
        if not _finite_pose(mk):
            out[i] = _with_status(mk, "non-finite")
    todo = [i for i in todo if _finite_pose(markers[i])]

    groups: dict[tuple, list[int]] = {}
    for i in todo:
        mk = markers[i]
        groups.setdefault((int(mk.n_modules), float(mk.period)), []).append(i)

    failures = []
    for (n_modules, period), idx in groups.items():
        code = layouts[idx[0]]  # N and period: the same for every layout of the group
        width = 0.0
        for i in idx:
            mk = markers[i]
            th = float(np.asarray(mk.pose.theta))
            side = code.size / float(mk.pixel_size)
            width = max(width, side * (abs(math.cos(th)) + abs(math.sin(th))))
        size = 4 * math.ceil((width + 2 * margin) / 4)
        crop = (min(size, rows), min(size, cols))
        s_max = 1.05 * max(float(markers[i].pixel_size) for i in idx)
        s_min = min(float(markers[i].pixel_size) for i in idx) / 1.05
        reach = window_reach(code, s_max, sigma_cap)
        n_near = _near_count(code.size, s_min, sigma_cap, crop)

        fit, offsets = [], []
        for i in idx:
            mk = markers[i]
            x, y = float(np.asarray(mk.pose.x)), float(np.asarray(mk.pose.y))
            r0 = int(np.clip(round(y - crop[0] / 2), 0, rows - crop[0]))
            c0 = int(np.clip(round(x - crop[1] / 2), 0, cols - crop[1]))
            corners = np.asarray(_corners(x, y, float(np.asarray(mk.pose.theta)),
                                          float(mk.pixel_size), code.size / 2))
            lo, hi = corners.min(axis=0) - fp_margin, corners.max(axis=0) + fp_margin
            inside = (lo[0] >= c0 - 0.5 and hi[0] <= c0 + crop[1] - 0.5
                      and lo[1] >= r0 - 0.5 and hi[1] <= r0 + crop[0] - 0.5)
            if not inside:
                out[i] = _with_status(mk, "border")
                continue
            fit.append(i)
            offsets.append((r0, c0))
        if not fit:
            continue

        masks, grids, kept_fit, kept_offsets = [], [], [], []
        for j, i in enumerate(fit):
            mk = markers[i]
            r0, c0 = offsets[j]
            m = np.ones(crop, bool)
            for k, other in enumerate(markers):
                if k != i and _finite_pose(other):
                    m &= ~_footprint_mask(crop[0], crop[1], r0, c0, other, fp_margin)
            if mk.id < 0 and not _given(codes, i):
                m &= ~_id_mask(crop[0], crop[1], r0, c0, mk, fp_margin)
            own = _footprint_mask(crop[0], crop[1], r0, c0, mk, 0.0)
            if np.sum(m & own) < 0.5 * np.sum(own):  # another marker covers half of this one
                out[i] = _with_status(mk, "overlap")
                continue
            masks.append(m)
            grids.append(layouts[i].modules)
            kept_fit.append(i)
            kept_offsets.append((r0, c0))
        fit, offsets = kept_fit, kept_offsets
        if not fit:
            continue
        n = len(fit)
        b = _next_pow2(n)
        pad = list(range(n)) + [0] * (b - n)
        n_par = 7 if fit_psf else 6
        cfg = _Config(
            n_modules=n_modules, period=period, crop=crop, reach=reach,
            chunk=chunk_size(n_near, camera.quadrature, (code,), (reach,), n_par + 1, b),
            quadrature=camera.quadrature, fit_psf=bool(fit_psf),
            max_steps=int(max_steps), rtol=rtol, atol=atol, n_near=n_near)
        mks = [markers[fit[j]] for j in pad]
        poses0 = jnp.asarray([[float(np.asarray(v)) for v in (m.pose.x, m.pose.y, m.pose.theta)]
                              for m in mks], dtype)
        s0 = jnp.asarray([float(m.pixel_size) for m in mks], dtype)
        signs = jnp.asarray([1.0 if m.polarity == "bright" else -1.0 for m in mks], dtype)
        res = _fit_batch(img, jnp.asarray([offsets[j] for j in pad], jnp.int32), poses0, s0, signs,
                         jnp.asarray(np.stack([grids[j] for j in pad]), dtype),
                         jnp.asarray(np.stack([masks[j] for j in pad]), dtype), camera, cfg)
        values, steps, status, chi2, moved, std = (np.asarray(a) for a in res)
        for j, i in enumerate(fit):
            mk = markers[i]
            name = REFINE_STATUS[int(status[j])]
            x, y, th, s, bg, ct, sig = (float(v) for v in values[j])
            quality = dict(mk.quality)
            kept = name in ("converged", "max-steps")
            sd = [float(v) if kept else math.nan for v in std[j]]
            quality.update(
                refine_status=name, refine_steps=int(steps[j]), refine_chi2=float(chi2[j]),
                refine_moved=float(moved[j]), background=bg, contrast=ct, psf_sigma=sig,
                refine_std_x=sd[0], refine_std_y=sd[1], refine_std_theta=sd[2],
                refine_std_pixel_size=sd[3])
            pose = Pose(x, y, float(wrap_angle(th))) if kept else mk.pose
            size_px = s if kept else mk.pixel_size
            out[i] = dataclasses.replace(mk, pose=pose, pixel_size=size_px, quality=quality)
            if name != "converged":
                failures.append(f"marker {mk.id}: {name}")
    if throw and failures:
        raise RuntimeError("refine: " + "; ".join(failures))
    return out


def _given(codes, i: int) -> bool:
    """Whether the caller gave marker ``i``'s layout."""
    if codes is None:
        return False
    return isinstance(codes, HPCode) or codes[i] is not None


def _layouts(markers: list[Marker], codes) -> list[HPCode | None]:
    """Each marker's layout: ``codes`` (checked against the marker) or its HPCode(N, λ, id);
    None for a marker that is not fitted anyway (status not "ok") and has no valid HP code."""
    if codes is not None and not isinstance(codes, HPCode):
        codes = list(codes)
        if len(codes) != len(markers):
            raise ValueError(f"codes has {len(codes)} layouts for {len(markers)} markers")
    out = []
    for i, mk in enumerate(markers):
        code = codes if isinstance(codes, HPCode) or codes is None else codes[i]
        if code is None:
            if mk.status != STATUS_OK:
                out.append(None)
                continue
            out.append(HPCode(mk.n_modules, mk.period, max(mk.id, 0)))
            continue
        if not isinstance(code, HPCode):
            raise ValueError(f"codes[{i}] must be an HPCode layout, got {type(code).__name__}")
        if code.n_modules != mk.n_modules or not math.isclose(code.period, mk.period,
                                                              rel_tol=1e-12):
            raise ValueError(
                f"marker {i} (id {mk.id}): its layout has N = {code.n_modules}, period "
                f"{code.period:g}, the marker N = {mk.n_modules}, period {mk.period:g}")
        out.append(code)
    return out


def _with_status(mk: Marker, name: str) -> Marker:
    quality = dict(mk.quality)
    quality["refine_status"] = name
    quality["refine_steps"] = 0
    return dataclasses.replace(mk, quality=quality)
