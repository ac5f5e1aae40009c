"""``refine``: maximum-likelihood refinement of measured markers against the renderer.

Each marker's pose (x, y, θ) and pixel size are fitted, with the background, contrast and PSF σ
as nuisance parameters, by Levenberg–Marquardt with a kept Jacobian (a cheap one at the start,
an exact closed-form one at the end, model evaluations between; the model's erf sums in
float32; :func:`hpjax.estimate._refine_solver.gauss_newton`) on a square crop of the image around
the marker — for modules of 8 px and more, on the crop's pixels near the module edges and a
sample of the rest (≥ 98 % of the Fisher information) — against the forward model of
:mod:`hpjax.render._forward` — the model
:func:`hpjax.render_image` draws and :func:`hpjax.crlb` bounds (the compiled fit:
:mod:`hpjax.estimate._refine_core`). For Gaussian noise this is the maximum-likelihood estimate,
which reaches the Cramér–Rao bound of :func:`hpjax.crlb` (Kay, *Fundamentals of Statistical
Signal Processing, Vol. 1*, 1993, ch. 7).

:func:`refine` is the host-side interface (markers from :func:`hpjax.detect`, crops, masks of
other markers, per-marker layouts); :func:`refine_batch` is its jit/vmap-able core for a batch of
images of one layout (:class:`hpjax.HPCode` or a finder-less :class:`hpjax.DotPatch`) from
starting poses, for studies and scripts. Both run the same per-marker fit.
"""

from __future__ import annotations

import dataclasses
import math
import warnings
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from .._pose import Pose, wrap_angle
from ..layout import HPCode
from ..render._camera import Camera
from ..render._forward import chunk_size, quadrature_order, window_reach
from ..render._validate import check_int, check_number, concrete
from ._marker import STATUS_OK, Marker
from ._refine_config import FIT_TAIL_SIGMAS, MAX_MOVE, SIGMA_HEADROOM, Config
from ._refine_core import corners, fit_batch, fit_images
from ._refine_pixels import fit_count, near_count, near_margin
from ._refine_result import KEPT, REFINE_STATUS, RefineResult, RefineStatus
from ._saturation import full_scale_level

__all__ = ["REFINE_STATUS", "RefineResult", "RefineStatus", "refine", "refine_batch"]


def _fit_dtype(dtype):
    """float64 when x64 is on (the pose's resolution; the model's erf sums are float32 either
    way), else float32 throughout."""
    if not jnp.issubdtype(dtype, jnp.floating) or jax.config.jax_enable_x64:
        return jnp.result_type(float)
    return dtype


def _tolerances(dtype, rtol, atol) -> tuple[float, float]:
    rtol = check_number(rtol, "rtol", positive=True)
    atol = check_number(atol, "atol", positive=True)
    floor = 10 * math.sqrt(float(jnp.finfo(dtype).eps))  # 1.5e-7 (float64), 3.5e-3 (float32)
    return max(rtol, floor), max(atol, floor)


def _check_common(images, camera, max_steps, fit_psf, what: str):
    """Argument checks shared by :func:`refine` and :func:`refine_batch`: the image array."""
    if not isinstance(camera, Camera):
        raise TypeError(f"{what} expects a Camera, got {type(camera).__name__}")
    check_int(max_steps, "max_steps", minimum=1)
    if not isinstance(fit_psf, (bool, np.bool_)):
        raise TypeError(f"fit_psf must be True or False, got {fit_psf!r}")
    img = jnp.asarray(images)
    if not (jnp.issubdtype(img.dtype, jnp.floating) or jnp.issubdtype(img.dtype, jnp.integer)):
        raise TypeError(f"{what} expects a real image, got dtype {img.dtype}")
    if img.size == 0:
        raise ValueError(f"{what} got an empty image of shape {img.shape}")
    return img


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
    ``camera.polarity``; Levenberg–Marquardt fits x, y (px), θ (rad), the pixel
    size, the background and contrast (DN) and, when ``fit_psf``, the PSF σ (px) on the whole
    image, from the start ``pose``/``pixel_size``, minimising Σ ((image − model)/std)² (the
    Gaussian ML estimate; Kay 1993, ch. 7), exactly as :func:`refine` does on its crops: same
    model, weights (read noise, shot noise with ``camera.gain``, +1/12 DN² when quantised),
    parameter scaling, tolerances and status codes (:class:`RefineStatus`; the fraction of
    the code's pixels at ``camera.full_scale`` is checked when the camera quantises).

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
    if not isinstance(pose, Pose):
        raise TypeError(f"refine_batch expects a Pose, got {type(pose).__name__}")
    images = _check_common(images, camera, max_steps, fit_psf, "refine_batch")
    single = images.ndim == 2
    if images.ndim not in (2, 3):
        raise ValueError(f"images must be (rows, cols) or (batch, rows, cols), got {images.shape}")
    if tuple(images.shape[-2:]) != tuple(camera.shape):
        raise ValueError(f"image shape {images.shape[-2:]} differs from camera.shape "
                         f"{camera.shape}")
    for name, value in (("pose.x", pose.x), ("pose.y", pose.y), ("pose.theta", pose.theta)):
        if concrete(value) is not None and not np.all(np.isfinite(concrete(value))):
            raise ValueError(f"refine_batch: {name} must be finite")
    size = concrete(pixel_size)
    if size is not None and not (np.all(np.isfinite(size)) and np.all(size > 0)):
        raise ValueError(f"refine_batch: pixel_size must be finite and positive, got {size}")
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
    sig = concrete(camera.psf_sigma)
    sigma0 = (None if sig is None else float(sig)) if psf_sigma_hint is None else float(
        psf_sigma_hint)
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
        reach, n_near, margin, n_fit = None, rows * cols, 0.0, 0
    else:
        sigma_cap = SIGMA_HEADROOM * sigma0 if fit_psf else sigma0
        reach = fit_reach(code, 1.05 * s_hi, sigma_cap)
        n_near = near_count(code.size, s_lo / 1.05, sigma_cap, (rows, cols))
        margin = near_margin(sigma_cap)
        n_fit = 0 if reach is None else fit_count(code, s_lo / 1.05, sigma_cap, n_near)
    n_par = 7 if fit_psf else 6
    order = _model_order(camera, sigma0, fit_psf)
    cfg = Config(n_modules=code.n_modules, period=code.period, crop=(rows, cols), reach=reach,
                 chunk=chunk_size(n_near, order, (code,), (reach,), n_par + 1, batch),
                 quadrature=order, fit_psf=bool(fit_psf),
                 max_steps=int(max_steps), rtol=rtol, atol=atol, n_near=n_near,
                 near_margin=margin, n_fit=n_fit, std=bool(std),
                 full_scale=camera.full_scale)
    res = fit_images(images, poses0, s0, masks, camera, code, cfg)
    return jax.tree.map(lambda a: a[0], res) if single else res


def fit_reach(code: HPCode, pixel_size: float, sigma_cap: float) -> float | None:
    """The module reach of the fit's window (:func:`hpjax.render._fit_kernel.fit_pixels`): the PSF
    to ``FIT_TAIL_SIGMAS`` of the largest σ fitted, plus the largest move of an accepted fit
    (``MAX_MOVE``: the window is placed once, at the start)."""
    return window_reach(code, pixel_size, sigma_cap, margin_px=MAX_MOVE,
                        tail_sigmas=FIT_TAIL_SIGMAS)


def _model_order(camera: Camera, sigma0: float | None, fit_psf: bool) -> int:
    """Gauss–Legendre order of the fit's pixel-aperture integral: the smallest ≤
    ``camera.quadrature`` within 1e-5 of the contrast (:func:`quadrature_order`) at the
    smallest PSF σ the fit may reach (σ₀/1.2 when σ is fitted); ``camera.quadrature`` when σ₀
    is unknown (traced)."""
    if sigma0 is None:
        return camera.quadrature
    return quadrature_order(sigma0 / SIGMA_HEADROOM if fit_psf else sigma0, camera.quadrature)


def _finite_pose(mk: Marker) -> bool:
    vals = [float(np.asarray(v)) for v in (mk.pose.x, mk.pose.y, mk.pose.theta, mk.pixel_size)]
    return bool(np.all(np.isfinite(vals))) and vals[3] > 0


def _crop_code_coords(rows, cols, r0, c0, mk: Marker) -> tuple[np.ndarray, np.ndarray]:
    """Code-frame coordinates (u, v) (physical units) of the pixel centres of a rows×cols crop
    at offset (r0, c0): ``R(−θ)·(p − p₀)·s`` on the host, in float64."""
    yy, xx = np.mgrid[r0:r0 + rows, c0:c0 + cols].astype(float)
    s = float(mk.pixel_size)
    th = float(np.asarray(mk.pose.theta))
    dx, dy = xx - float(np.asarray(mk.pose.x)), yy - float(np.asarray(mk.pose.y))
    return (np.cos(th) * dx + np.sin(th) * dy) * s, (-np.sin(th) * dx + np.cos(th) * dy) * s


def _footprint_mask(rows, cols, r0, c0, mk: Marker, margin_px: float) -> np.ndarray:
    """Crop pixels (rows×cols at offset r0, c0) within ``margin_px`` of marker ``mk``'s code
    (its N·λ/2 square, whatever the layout)."""
    u, v = _crop_code_coords(rows, cols, r0, c0, mk)
    s = float(mk.pixel_size)
    half = mk.n_modules * mk.period / 4 + margin_px * s
    return (np.abs(u) <= half) & (np.abs(v) <= half)


def _id_mask(rows, cols, r0, c0, mk: Marker, margin_px: float) -> np.ndarray:
    """Crop pixels near the ID-bit modules (used when the ID is unknown, ``id < 0``)."""
    code = HPCode(mk.n_modules, mk.period, 0)
    u, v = _crop_code_coords(rows, cols, r0, c0, mk)
    s = float(mk.pixel_size)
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

    For each marker with ``status == "ok"``, Levenberg–Marquardt
    fits x, y (px), θ (rad) and the pixel size (physical units per px), with the background,
    contrast (DN) and — when ``fit_psf`` — the PSF σ (px) as nuisance parameters, minimising
    Σ ((image − model)/std)² over a square crop around the marker (the code's diagonal
    + a PSF margin, the same static size for every marker of a batch and at any angle). The model is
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
        ``quadrature`` bounds the model's pixel-integration order (the smallest order within
        1e-5 of the contrast at the PSF σ is used); ``full_well`` clips the model.
    fit_psf : fit the PSF σ (else it stays at ``camera.psf_sigma``).
    max_steps : the limit of the fit's steps (model evaluations).
    rtol, atol : the fit stops when the Gauss–Newton step of an exact Jacobian changes every
        scaled parameter (px-like) by less than atol + rtol·|value| or half its standard error
        (that last step is taken: its error is second order), the steps between exact
        Jacobians when they are below atol + rtol·|value| or 0.1 standard errors; both floored
        at 10·√ε of the image dtype (1.5e-7 in float64, 3.5e-3 in float32). With the default
        1e-5 a fit from a phase estimate (0.05 px off) takes 4 model evaluations on a
        noise-free image and 2–3 on a noisy one (bench/refine.py), with one cheap and one exact
        Jacobian.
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

    - ``refine_status`` (:data:`REFINE_STATUS`): "converged"; "max-steps" (the last LM
      iterate is kept); the start pose is kept for "non-finite", "failed", "moved-too-far" (a
      corner moved more than 1 px), "not-moved" (the fit never left the start),
      "noise-dominated" (x or y standard error > 0.25 px, e.g. a camera noise far above the
      image's), "model-mismatch" (reduced χ² > 2 with a noise model: wrong N, illumination,
      an understated noise; a χ² below 1 only means an overstated noise, the pose is kept)
      and "saturated" (> 1 % of the code's dot pixels on a full-scale plateau:
      ``camera.full_scale``, or 2**b − 1 of an integer image); "border" (the code is
      not fully inside the image) and "overlap" (another marker covers half of it): not
      fitted, pose unchanged;
    - ``refine_steps`` (model evaluations), ``refine_chi2`` (reduced χ²; the residual variance
      in DN² when the camera has no noise), ``refine_moved`` (px, largest corner
      displacement);
    - ``background``, ``contrast`` (DN), ``psf_sigma`` (px): the fitted nuisance parameters;
    - ``refine_std_x``, ``refine_std_y`` (px), ``refine_std_theta`` (rad),
      ``refine_std_pixel_size``: Gauss–Newton standard errors (NaN when the start is kept);
    - ``saturated_fraction``: the code's pixels at full scale (0 when it cannot be told).

    Raises ``TypeError``/``ValueError`` (one line) for a complex or empty image, a shape that
    is not ``camera.shape``, non-Marker items, ``max_steps`` < 1 and non-finite tolerances.

    ``Marker.status`` is not changed; markers whose status is not "ok" pass through unchanged.
    """
    img = _check_common(image, camera, max_steps, fit_psf, "refine")
    if img.ndim != 2:
        raise ValueError(f"refine expects a 2-D image, got shape {img.shape}")
    if tuple(img.shape) != tuple(camera.shape):
        raise ValueError(f"image shape {img.shape} differs from camera.shape {camera.shape}")
    full_scale = camera.full_scale if camera.bits is not None else full_scale_level(img)
    img = img.astype(_fit_dtype(img.dtype))
    markers = list(markers)
    for mk in markers:
        if not isinstance(mk, Marker):
            raise ValueError(f"refine expects Marker objects, got {type(mk).__name__}")
    layouts = _layouts(markers, codes)
    rtol, atol = _tolerances(img.dtype, rtol, atol)
    opts = dict(fit_psf=bool(fit_psf), max_steps=int(max_steps), rtol=rtol, atol=atol,
                full_scale=full_scale)

    out: list[Marker] = list(markers)
    todo = [i for i, mk in enumerate(markers) if mk.status == STATUS_OK]
    for i in todo:
        if markers[i].polarity not in ("bright", "dark"):
            raise ValueError(f"marker {markers[i].id}: polarity must be 'bright' or 'dark'")
        if not _finite_pose(markers[i]):
            out[i] = _with_status(markers[i], "non-finite")
    groups: dict[tuple, list[int]] = {}
    for i in todo:
        if _finite_pose(markers[i]):
            groups.setdefault((int(markers[i].n_modules), float(markers[i].period)), []).append(i)
    failures = []
    for idx in groups.values():
        failures += _refine_group(img, markers, layouts, idx, camera, codes, out, opts)
    if throw and failures:
        raise RuntimeError("refine: " + "; ".join(failures))
    return out


def _group_window(img_shape, markers, code: HPCode, idx, sigma_cap):
    """Crop size (px) of a group (the largest code's diagonal + a PSF margin, a multiple of
    16: any angle, and pixel sizes within a few %, share one compilation), the module reach,
    the number of modelled pixels and the smallest pixel size they are sized for."""
    rows, cols = img_shape
    margin = math.ceil(3 * sigma_cap + 1.5)  # px around the code's bounding box
    width = max(code.size / float(markers[i].pixel_size) for i in idx) * math.sqrt(2)
    size = 16 * math.ceil((width + 2 * margin) / 16)
    crop = (min(size, rows), min(size, cols))
    s_max = 1.05 * max(float(markers[i].pixel_size) for i in idx)
    s_min = min(float(markers[i].pixel_size) for i in idx) / 1.05
    n_near = near_count(code.size, s_min, sigma_cap, crop)
    return crop, fit_reach(code, s_max, sigma_cap), n_near, s_min


def _place(img_shape, crop, mk: Marker, code: HPCode, fp_margin):
    """Top-left (row, col) of the marker's crop, or None when its code is not inside it."""
    rows, cols = img_shape
    x, y = float(np.asarray(mk.pose.x)), float(np.asarray(mk.pose.y))
    r0 = int(np.clip(round(y - crop[0] / 2), 0, rows - crop[0]))
    c0 = int(np.clip(round(x - crop[1] / 2), 0, cols - crop[1]))
    pts = np.asarray(corners(x, y, float(np.asarray(mk.pose.theta)), float(mk.pixel_size),
                             code.size / 2))
    lo, hi = pts.min(axis=0) - fp_margin, pts.max(axis=0) + fp_margin
    inside = (lo[0] >= c0 - 0.5 and hi[0] <= c0 + crop[1] - 0.5
              and lo[1] >= r0 - 0.5 and hi[1] <= r0 + crop[0] - 0.5)
    return (r0, c0) if inside else None


def _weight_mask(markers, i, crop, r0, c0, codes, fp_margin):
    """The crop's pixel weights for marker ``i`` (other markers and unknown ID bits masked),
    or None when other markers cover half of it."""
    mk = markers[i]
    m = np.ones(crop, bool)
    for k, other in enumerate(markers):
        if k != i and _finite_pose(other):
            m &= ~_footprint_mask(crop[0], crop[1], r0, c0, other, fp_margin)
    if mk.id < 0 and not _given(codes, i):
        m &= ~_id_mask(crop[0], crop[1], r0, c0, mk, fp_margin)
    own = _footprint_mask(crop[0], crop[1], r0, c0, mk, 0.0)
    return None if np.sum(m & own) < 0.5 * np.sum(own) else m


def _refine_group(img, markers, layouts, idx, camera, codes, out, opts) -> list[str]:
    """Fit the markers ``idx`` (one N and period) in one compiled, vmapped solve; writes the
    refined markers into ``out`` and returns the failure notes."""
    code = layouts[idx[0]]  # N and period: the same for every layout of the group
    sigma0 = float(np.asarray(camera.psf_sigma))
    sigma_cap = SIGMA_HEADROOM * sigma0 if opts["fit_psf"] else sigma0
    fp_margin = 3 * sigma0 + 1  # px: blurred code edge
    crop, reach, n_near, s_min = _group_window(img.shape, markers, code, idx, sigma_cap)
    fit, offsets, masks = [], [], []
    for i in idx:
        offset = _place(img.shape, crop, markers[i], code, fp_margin)
        mask = None if offset is None else _weight_mask(markers, i, crop, *offset, codes,
                                                        fp_margin)
        if offset is None or mask is None:
            out[i] = _with_status(markers[i], "border" if offset is None else "overlap")
            continue
        fit.append(i)
        offsets.append(offset)
        masks.append(mask)
    if not fit:
        return []
    pad = list(range(len(fit))) + [0] * (_next_pow2(len(fit)) - len(fit))
    n_par = 7 if opts["fit_psf"] else 6
    order = _model_order(camera, sigma0, opts["fit_psf"])
    cfg = Config(n_modules=code.n_modules, period=code.period, crop=crop, reach=reach,
                 chunk=chunk_size(n_near, order, (code,), (reach,), n_par + 1, len(pad)),
                 quadrature=order, n_near=n_near, near_margin=near_margin(sigma_cap),
                 n_fit=0 if reach is None else max(
                     fit_count(layouts[i], s_min, sigma_cap, n_near) for i in fit), **opts)
    mks = [markers[fit[j]] for j in pad]
    dtype = img.dtype
    poses0 = jnp.asarray([[float(np.asarray(v)) for v in (m.pose.x, m.pose.y, m.pose.theta)]
                          for m in mks], dtype)
    s0 = jnp.asarray([float(m.pixel_size) for m in mks], dtype)
    signs = jnp.asarray([1.0 if m.polarity == "bright" else -1.0 for m in mks], dtype)
    res = fit_batch(img, jnp.asarray([offsets[j] for j in pad], jnp.int32), poses0, s0, signs,
                    jnp.asarray(np.stack([layouts[fit[j]].modules for j in pad]), dtype),
                    jnp.asarray(np.stack([masks[j] for j in pad]), dtype), camera, cfg)
    res = [np.asarray(a) for a in res]
    failures = []
    for j, i in enumerate(fit):
        out[i] = _refined_marker(markers[i], *(a[j] for a in res))
        if out[i].quality["refine_status"] != "converged":
            failures.append(f"marker {markers[i].id}: {out[i].quality['refine_status']}")
    return failures


def _refined_marker(mk: Marker, values, steps, status, chi2, moved, std, sat) -> Marker:
    """``mk`` with the fit's pose (when kept) and its quality entries."""
    name = REFINE_STATUS[int(status)]
    x, y, th, s, bg, ct, sig = (float(v) for v in values)
    kept = name in KEPT
    sd = [float(v) if kept else math.nan for v in std]
    quality = dict(mk.quality)
    quality.update(
        refine_status=name, refine_steps=int(steps), refine_chi2=float(chi2),
        refine_moved=float(moved), background=bg, contrast=ct, psf_sigma=sig,
        refine_std_x=sd[0], refine_std_y=sd[1], refine_std_theta=sd[2],
        refine_std_pixel_size=sd[3], saturated_fraction=float(sat))
    pose = Pose(x, y, float(wrap_angle(th))) if kept else mk.pose
    size_px = s if kept else mk.pixel_size
    return dataclasses.replace(mk, pose=pose, pixel_size=size_px, quality=quality)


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
