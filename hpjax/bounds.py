"""Cramér–Rao lower bound of the pose of HP codes for the imaging model of :mod:`hpjax.render`.

The noise-free image μ(φ) is the renderer's signal before noise and quantisation; the parameters φ
are the pose (x, y, θ) of the code whose bound is wanted, the pixel size s, the nuisance parameters
(background, contrast, optionally the PSF σ) and, in a scene of several codes, the other codes'
poses. For independent Gaussian pixel noise of variance v_i(φ) the Fisher information is (Kay,
*Fundamentals of Statistical Signal Processing, Vol. 1: Estimation Theory*, 1993, §3.9,
the general Gaussian case)

    F_jk = Σ_i ∂_j μ_i ∂_k μ_i / v_i  +  ½ Σ_i ∂_j v_i ∂_k v_i / v_i²,

and the bound on the std of φ_j is √[(F⁻¹)_jj]. The Jacobian ∂μ/∂φ is forward-mode autodiff
(``jax.linearize``, as ``jax.jacfwd``) through the renderer, so the bound is that of exactly the
model hpjax renders and fits.

The forward model (noise-free image, pixel variance, chunking) is that of
:mod:`hpjax.render._forward`, which :func:`hpjax.refine` fits as well.
"""

from __future__ import annotations

from collections.abc import Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from ._pose import Pose
from .layout import HPCode
from .render._camera import Camera
from .render._forward import (
    chunk_size,
    code_window,
    coverage_at,
    noise_free_image,
    pixel_variance,
    saturation_level,
    signal_levels,
    window_reach,
)
from .render._render import scene_batch
from .render._validate import concrete

POSE_NAMES = ("x", "y", "theta")
NUISANCE = ("background", "contrast", "psf_sigma")
NOISE_MODELS = ("auto", "read", "shot", "gaussian")


def _concrete(x) -> float | None:
    try:
        return float(np.asarray(x))
    except Exception:  # a tracer
        return None


_TINY = 1e-300
"""Smallest noise variance (DN²) the Fisher information is computed with."""


def resolve_noise(camera: Camera, noise: str = "auto") -> str:
    """The noise model ("read", "shot" or "gaussian") used for ``camera``; ValueError if none.

    "auto" is "read" without ``gain``, else "gaussian" for ``shot_noise="gaussian"`` (the
    renderer then draws exactly Gaussian noise of variance read² + signal/gain) and "shot" for
    ``shot_noise="poisson"``.
    """
    if noise not in NOISE_MODELS:
        raise ValueError(f"noise must be one of {NOISE_MODELS}, got {noise!r}")
    if noise == "auto":
        if camera.gain is None:
            noise = "read"
        else:
            noise = "gaussian" if camera.shot_noise == "gaussian" else "shot"
    read = _concrete(camera.read_noise)
    if read is not None and 0 < read and read * read < _TINY:
        raise ValueError(f"read_noise = {read:g} DN is too small: its variance underflows "
                         "float64 (the bound would be 0); use read_noise ≥ 1e-150 DN or 0 with "
                         "shot noise")
    if noise == "read":
        if read is not None and read <= 0:
            raise ValueError(
                "the camera has no noise (read_noise = 0 and no gain): the Fisher information "
                "is infinite and there is no Cramér–Rao bound; set Camera.read_noise (DN) "
                "and/or Camera.gain (electrons/DN)"
            )
        return noise
    if camera.gain is None:
        raise ValueError(f"noise={noise!r} needs shot noise: set Camera.gain (electrons/DN)")
    if read is not None and read <= 0:
        b, c = _concrete(camera.background), _concrete(camera.contrast)
        if b is not None and c is not None:
            lowest = b - c if camera.polarity == "dark" else b
            if lowest <= 0:
                raise ValueError(
                    "with read_noise = 0 the shot-noise variance vanishes where the signal is "
                    f"≤ 0 (lowest signal {lowest} DN): infinite Fisher information; set "
                    "Camera.read_noise or a positive background"
                )
    return noise


# ------------------------------------------------------------------------------------------
# result
# ------------------------------------------------------------------------------------------
class CRLB(eqx.Module):
    """Cramér–Rao lower bound of a code's pose and of the other model parameters.

    Attributes
    ----------
    std : bound on the std of each parameter, in the order of ``names``: x (px), y (px),
        θ (rad), pixel_size (physical units per px), then the nuisance parameters —
        background (DN), contrast (DN), psf_sigma (px) — and, in a scene, the other codes'
        x[k], y[k] (px), theta[k] (rad). Batch axes first for a batch of poses.
    fisher : the Fisher information matrix (parameters × parameters, the same order and units).
    names : the parameter names (static).
    noise : the noise model used, "read", "shot" or "gaussian" (static).
    """

    std: Float[Array, "*batch p"]
    fisher: Float[Array, "*batch p p"]
    names: tuple[str, ...] = eqx.field(static=True)
    noise: str = eqx.field(static=True)

    @property
    def covariance(self) -> Float[Array, "*batch p p"]:
        """F⁻¹ (the bound on the covariance), inverted with diagonal scaling."""
        return _inverse(self.fisher)

    @property
    def x(self):
        return self.std[..., 0]

    @property
    def y(self):
        return self.std[..., 1]

    @property
    def theta(self):
        return self.std[..., 2]

    @property
    def pixel_size(self):
        return self.std[..., 3]

    def __getitem__(self, name: str):
        """Bound on the std of the parameter called ``name``."""
        return self.std[..., self.names.index(name)]

    def __repr__(self) -> str:
        if isinstance(self.std, jax.core.Tracer):
            return f"CRLB(traced, names={self.names})"
        std = np.asarray(self.std)
        parts = [f"{n}={_format(std[..., i])} {_unit(n)}".rstrip()
                 for i, n in enumerate(self.names)]
        batch = f", batch={std.shape[:-1]}" if std.ndim > 1 else ""
        return f"CRLB(std: {', '.join(parts)}; noise={self.noise!r}{batch})"


def _inverse(fisher):
    """Inverse of symmetric positive definite matrices, equilibrated by their diagonal.

    A parameter without information (zero or non-finite diagonal: e.g. a code outside the
    image, or every pixel saturated) gets an infinite variance and no covariance; the others
    are inverted as if it were fixed.
    """
    d = jnp.sqrt(jnp.diagonal(fisher, axis1=-2, axis2=-1))
    bad = ~(d > 0) | ~jnp.isfinite(d)
    d = jnp.where(bad, 1.0, d)
    outer = d[..., :, None] * d[..., None, :]
    eye = jnp.eye(fisher.shape[-1], dtype=bool)
    pair = bad[..., :, None] | bad[..., None, :]
    inv = jnp.linalg.inv(jnp.where(pair, eye, fisher / outer)) / outer
    return jnp.where(pair, jnp.where(eye, jnp.inf, 0.0), inv)


def _unit(name: str) -> str:
    base = name.split("[")[0]
    return {"x": "px", "y": "px", "theta": "rad", "psf_sigma": "px", "background": "DN",
            "contrast": "DN", "pixel_size": "units/px"}.get(base, "")


def _format(value) -> str:
    v = np.asarray(value, dtype=np.float64)
    if v.ndim == 0:
        return f"{v.item():.4g}"
    return np.array2string(v, precision=4, threshold=6, separator=", ")


# ------------------------------------------------------------------------------------------
# crlb
# ------------------------------------------------------------------------------------------
def _as_scene(code, pose):
    codes = list(code) if isinstance(code, (list, tuple)) else [code]
    poses = list(pose) if isinstance(pose, (list, tuple)) else [pose]
    if len(codes) != len(poses):
        raise ValueError(f"crlb got {len(codes)} codes but {len(poses)} poses")
    if not codes:
        raise ValueError("crlb needs at least one code")
    for c in codes:
        if not isinstance(c, HPCode):
            raise ValueError(f"crlb expects HPCode objects, got {type(c).__name__}")
    for p in poses:
        if not isinstance(p, Pose):
            raise ValueError(f"crlb expects Pose objects, got {type(p).__name__}")
    return tuple(codes), poses


def _code_window(code: HPCode, camera: Camera, reach: float | None) -> int | None:
    """Side (px, static) of the code's :func:`code_window`, or None when it would not be
    smaller than the image (or is unknown)."""
    side = code_window(code, camera.pixel_size, reach)
    return side if side is not None and side * side < camera.shape[0] * camera.shape[1] else None


def _window_pixels(pose, side: int, shape, dtype):
    """Pixel centres (px) of the ``side``² window around ``pose`` plus one pixel far outside
    every code, and their counts: 1 for window pixels inside the image, 0 outside it, and the
    number of image pixels outside the window for the far one (they all share its value)."""
    rows, cols = shape
    r0 = jnp.floor(pose.y - side / 2).astype(jnp.int32)
    c0 = jnp.floor(pose.x - side / 2).astype(jnp.int32)
    r = r0 + jnp.arange(side)
    c = c0 + jnp.arange(side)
    in_r = ((r >= 0) & (r < rows)).astype(dtype)
    in_c = ((c >= 0) & (c < cols)).astype(dtype)
    inside = (in_r[:, None] * in_c[None, :]).reshape(-1)
    far = jnp.asarray(rows * cols, dtype) - jnp.sum(inside)
    py = jnp.broadcast_to(r[:, None], (side, side)).reshape(-1).astype(dtype)
    px = jnp.broadcast_to(c[None, :], (side, side)).reshape(-1).astype(dtype)
    away = jnp.asarray(-4.0 * side, dtype)  # beyond the window: coverage exactly 0
    return (jnp.concatenate([px, (c0 + away)[None]]),
            jnp.concatenate([py, (r0 + away)[None]]),
            jnp.concatenate([inside, far[None]]))


def _jacobian_one(codes, poses, geometry, shape, sign, quadrature, nuisance, reaches, window):
    """Noise-free image μ (flat), its Jacobian and each entry's pixel count, for one scalar
    scene.

    The Jacobian is (pixels × parameters) with the parameters (x, y, θ of code 0, pixel_size,
    *nuisance*, x, y, θ of codes 1, 2, …); :func:`crlb` permutes them for ``which``. With a
    ``window`` side (one code: :func:`_code_window`) only the pixels near the code are
    evaluated: every pixel outside the window has the background's value and derivatives,
    which one far pixel carries with their count (the same Fisher information, ≈ 6× fewer
    pixels for a code filling a third of the frame). Without it every pixel counts once.

    ``geometry`` holds the arrays pixel_size, psf_sigma, background, contrast and saturation
    (or None); everything that only weights the pixels (noise model, gain, bits) stays out of
    this compiled function, so changing it does not recompile.
    """
    dtype = jnp.result_type(float, geometry["pixel_size"], *[p.x for p in poses])

    head = [poses[0].x, poses[0].y, poses[0].theta, geometry["pixel_size"]]
    head += [geometry[name] for name in nuisance]
    for p in poses[1:]:
        head += [p.x, p.y, p.theta]
    phi0 = jnp.stack([jnp.asarray(v, dtype) for v in head])
    n_tan = phi0.shape[0]
    if window is None:
        n_pix, counts = shape[0] * shape[1], jnp.ones(shape[0] * shape[1], dtype)
    else:
        px, py, counts = _window_pixels(poses[0], window, shape, dtype)
        n_pix = px.shape[0]
    chunk = chunk_size(n_pix, quadrature, codes, reaches, n_tan)

    def mean(phi):
        values = dict(geometry)
        values.update(zip(nuisance, phi[4:4 + len(nuisance)], strict=True))
        new = [Pose(phi[0], phi[1], phi[2])]
        for j in range(1, len(poses)):
            i = 4 + len(nuisance) + 3 * (j - 1)
            new.append(Pose(phi[i], phi[i + 1], phi[i + 2]))
        if window is not None:
            cov = coverage_at(codes[0], new[0], phi[3], values["psf_sigma"], px, py,
                              quadrature, reaches[0], chunk)
            return signal_levels(cov, values["background"], values["contrast"], sign,
                                 values["saturation"])
        img = noise_free_image(
            codes, new, shape, pixel_size=phi[3], psf_sigma=values["psf_sigma"],
            background=values["background"], contrast=values["contrast"], sign=sign,
            quadrature=quadrature, reaches=reaches, chunk=chunk, saturation=values["saturation"])
        return img.reshape(-1)

    mu, jvp_fn = jax.linearize(mean, phi0)
    jac = jax.vmap(jvp_fn, out_axes=1)(jnp.eye(n_tan, dtype=dtype))  # (pixels, params)
    return mu, jac, counts


_jacobian_jit = eqx.filter_jit(_jacobian_one)


def _weighted_fisher(mu, jac, counts, camera: Camera, noise: str, quantization: bool):
    """Σ_i counts_i·(Jᵀ W J)_i for the diagonal Gaussian noise of ``camera`` (batch axes
    first): ``counts`` is each entry's pixel count (window path) times its ``pixel_weights``."""
    var = pixel_variance(mu, camera, noise, quantization)
    weight = 1.0 / var
    if noise == "gaussian":
        # ½ tr(Σ⁻¹ ∂_j Σ Σ⁻¹ ∂_k Σ) with ∂v = ∂μ/gain where the signal is positive
        dv = jnp.where(mu > 0, 1.0 / camera.gain, 0.0)
        weight = weight + 0.5 * (dv / var) ** 2
    fisher = jnp.einsum("...np,...n,...nq->...pq", jac, weight * counts, jac)
    return 0.5 * (fisher + jnp.swapaxes(fisher, -1, -2))


def _bound(mu, jac, counts, weights, perm: tuple[int, ...], camera: Camera, noise: str,
           quantization: bool):
    """The Fisher matrix of the parameters in the order ``perm`` and the bound on their std
    (``weights``: the pixel weights on the whole-image path, whose counts are ones)."""
    if weights is not None:
        counts = counts * weights
    fisher = _weighted_fisher(mu, jac[..., perm], counts, camera, noise, quantization)
    return fisher, jnp.sqrt(jnp.diagonal(_inverse(fisher), axis1=-2, axis2=-1))


# one compiled program for the post-processing instead of a dozen op-by-op dispatches (and
# their compilations, per shape)
_bound_jit = eqx.filter_jit(_bound)


def crlb(
    code: HPCode | Sequence[HPCode],
    pose: Pose | Sequence[Pose],
    camera: Camera,
    *,
    nuisance: Sequence[str] = ("background", "contrast"),
    noise: str = "auto",
    which: int = 0,
    quantization: bool = True,
    pixel_weights=None,
) -> CRLB:
    """Cramér–Rao lower bound of the std of a code's pose (x, y, θ) for an imaging model.

    The Fisher information of the parameters (x, y, θ, pixel_size, *nuisance*, other codes'
    poses) is ``Jᵀ Σ⁻¹ J`` (+ the variance-derivative term for ``noise="gaussian"``), with J the
    forward-mode Jacobian of the renderer's noise-free image (before quantisation) and Σ the
    diagonal pixel-noise covariance (Kay, *Fundamentals of Statistical Signal Processing,
    Vol. 1*, 1993, §3.9, the general Gaussian case). The bound on std φ_j is √[(F⁻¹)_jj]: no
    unbiased estimator that also estimates the nuisance parameters can do better.

    Parameters
    ----------
    code, pose : an :class:`HPCode` and its :class:`Pose` (px, rad), or lists of them (a scene).
        Pose fields may be 1-D arrays (a batch of poses, one compiled ``vmap``); ``crlb`` is also
        usable under ``jax.vmap``/``jax.jit`` over poses.
    camera : the imaging model; its ``pixel_size``, ``psf_sigma``, ``background``,
        ``contrast`` are the true values the bound is evaluated at, its ``read_noise`` (DN),
        ``gain`` (electrons/DN) and ``bits`` give the noise.
    nuisance : which of "background", "contrast", "psf_sigma" are unknown and estimated
        jointly (the pixel size always is; in a scene the other codes' poses too). Fewer
        nuisance parameters can only lower the bound.
    noise : "read" — Gaussian read noise, variance read_noise²; "shot" — read + shot noise,
        variance read² + signal/gain, mean-only Fisher term Jᵀ Σ⁻¹ J (exact for Poisson shot
        noise, where the information is Σ (∂μ)²/var, and the standard approximation for
        Poisson + Gaussian read noise); "gaussian" — the same variance with the Gaussian
        variance-derivative term ½ tr(Σ⁻¹∂Σ Σ⁻¹∂Σ) added (exact for the renderer's
        reparameterised Gaussian shot noise; it adds a relative 1/(2·electrons) per pixel);
        "auto" — "read" without gain, else "gaussian" or "shot" by ``camera.shot_noise``.
    which : index of the code whose pose comes first (in a scene).
    quantization : add the rounding variance 1/12 DN² when ``camera.bits`` is set (an additive
        uniform-noise model, valid when the other noise std is ≳ 0.5 DN).
    pixel_weights : None (every pixel), or weights w_i ≥ 0 of the pixels, shape
        ``camera.shape`` (H, W) or, for a batch of poses, (*batch, H, W): pixel i's
        information is multiplied by w_i, F = Σ_i w_i (its term above). 0/1 weights give the
        bound of an estimator that sees only the pixels of weight 1 (e.g. a code's periodic
        area, finders and background left out). The parameters stay those of the whole model.

    Returns
    -------
    :class:`CRLB` with ``.std`` (x px, y px, θ rad, pixel_size units/px, …), ``.fisher``,
    ``.names``.

    Raises
    ------
    ValueError
        For a pose without information (see Notes), when the camera has no noise
        (``read_noise = 0`` and no ``gain``: infinite information), for unknown nuisance
        names or noise models, or a bad scene.

    Notes
    -----
    Saturation at the full well is modelled by clipping the mean (saturated pixels carry no
    information); clipping at 0 and 2**bits − 1 by the quantiser is not modelled.

    A parameter that no pixel informs (a code outside the image, every pixel saturated) has an
    infinite bound: one scene then raises ``ValueError``; in a batch of poses its entries are
    ``inf``. Concrete poses must be finite; a read noise whose variance underflows float64
    (< 1e-150 DN) is rejected.
    """
    codes, poses = _as_scene(code, pose)
    if not isinstance(camera, Camera):
        raise TypeError(f"crlb expects a Camera, got {type(camera).__name__}")
    batch = scene_batch(poses, "crlb")
    nuisance = tuple(nuisance)
    for name in nuisance:
        if name not in NUISANCE:
            raise ValueError(f"nuisance parameters must be among {NUISANCE}, got {name!r}")
    if len(set(nuisance)) != len(nuisance):
        raise ValueError(f"nuisance parameters repeated: {nuisance}")
    which = int(which)
    if not 0 <= which < len(codes):
        raise ValueError(f"which = {which} is not a code index of a {len(codes)}-code scene")
    noise = resolve_noise(camera, noise)
    reaches = tuple(window_reach(c, camera.pixel_size, camera.psf_sigma) for c in codes)
    def scene_names(first):
        out = tuple(f"{n}[{first}]" for n in POSE_NAMES) + ("pixel_size",) + nuisance
        for k in [k for k in range(len(codes)) if k != first]:
            out += tuple(f"{n}[{k}]" for n in POSE_NAMES)
        return out

    canonical, wanted = scene_names(0), scene_names(which)
    perm = np.array([canonical.index(n) for n in wanted])
    names = POSE_NAMES + wanted[3:]

    geometry = dict(
        pixel_size=camera.pixel_size, psf_sigma=camera.psf_sigma, background=camera.background,
        contrast=camera.contrast, saturation=saturation_level(camera))
    # one code: its window (pixel weights: every pixel, each with its own weight)
    window = (_code_window(codes[0], camera, reaches[0])
              if len(codes) == 1 and pixel_weights is None else None)
    static = (tuple(camera.shape), camera.sign, camera.quadrature, nuisance, reaches, window)
    if batch == ():
        # arrays, not Python floats: filter_jit would make floats static (a compile per pose)
        poses = [Pose(*(jnp.asarray(f) for f in (p.x, p.y, p.theta))) for p in poses]
        mu, jac, counts = _jacobian_jit(codes, poses, geometry, *static)
    else:
        batched = [Pose(*(jnp.broadcast_to(jnp.asarray(f), batch) for f in (p.x, p.y, p.theta)))
                   for p in poses]
        # the same compiled function as under a user's jax.vmap over poses
        mu, jac, counts = jax.vmap(
            lambda ps: _jacobian_jit(codes, ps, geometry, *static))(batched)
    weights = _pixel_weights(pixel_weights, tuple(camera.shape), batch)
    # the camera's numbers as arrays: filter_jit would compile once per float value
    fisher, std = _bound_jit(mu, jac, counts, weights, tuple(int(i) for i in perm),
                             jax.tree.map(jnp.asarray, camera), noise, quantization)
    if batch == ():
        _check_bound(std, names, camera)
    return CRLB(std=std, fisher=fisher, names=names, noise=noise)


def _pixel_weights(weights, shape: tuple[int, int], batch: tuple[int, ...]):
    """``pixel_weights`` as a flat (*batch, H·W) or (H·W,) array; ValueError for a wrong shape
    or (concrete) negative or non-finite weights."""
    if weights is None:
        return None
    w = jnp.asarray(weights)
    if not jnp.issubdtype(w.dtype, jnp.floating):
        w = w.astype(float)
    if w.shape[-2:] != shape or w.shape[:-2] not in ((), batch):
        want = f"{shape}" + (f" or {batch + shape}" if batch else "")
        raise ValueError(f"pixel_weights has shape {w.shape}; expected {want} (camera.shape, "
                         "batch axes first)")
    v = concrete(w)
    if v is not None and not (np.all(np.isfinite(v)) and np.all(v >= 0)):
        raise ValueError("pixel_weights must be finite and ≥ 0")
    return jnp.broadcast_to(w, batch + shape).reshape(*batch, -1)


def _check_bound(std, names, camera: Camera) -> None:
    """ValueError when the concrete bound of one scene has no finite pose entry."""
    v = concrete(std)
    if v is None or np.all(np.isfinite(v[:3])):
        return
    bad = [n for n, value in zip(names, v, strict=True) if not np.isfinite(value)]
    sat = saturation_level(camera)
    hint = "" if sat is None else f" or saturated (full_well/gain = {float(sat):g} DN)"
    raise ValueError(f"crlb: no information on {', '.join(bad)}: the code lies outside the "
                     f"image{hint}, or the contrast is 0")
