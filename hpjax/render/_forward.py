"""The forward model of hpjax: a scene's noise-free image and its pixel noise variance.

:func:`hpjax.render_image` (which adds the noise), :func:`hpjax.crlb` (its Jacobian) and
:func:`hpjax.refine` (the model it fits) all evaluate the image through this module, in chunks
of pixels sized by one memory budget (:data:`CHUNK_BUDGET`).

Continuous image of a code: module squares blurred by a Gaussian PSF, integrated over pixels.

A square module convolved with an isotropic Gaussian separates, in the code axes (u, v), into a
product of erf differences, so the blurred coverage at a point is ``Σ M[r, c]·B_r(v)·A_c(u)``
over the modules near it; for a separable grid (:meth:`HPCode.grid_factors`, a dot
patch) the double sum is a product of two single sums. Each sum is written over module edges,
½ Σ_j (M_{j−1} − M_j)·erf(z_j), so each edge's erf is evaluated once, and only at the edges
within the PSF's reach (beyond, erf = ∓1 to within 1e-10). The derivatives are in closed form
(custom JVPs). The pixel aperture (a 1 px box) is integrated by Gauss–Legendre quadrature of
the smooth blurred field.

The refinement's float32 fast path of these sums is :mod:`hpjax.render._fit_kernel`.

In float64 the erf is evaluated as 1 − exp(−z²)·erfcx(|z|) with erfcx a Chebyshev series in
t = (|z| − 2)/(|z| + 2) (:func:`erf_and_gauss`): branch-free, so it vectorises (≈ 5× faster
than XLA's float64 erf on a CPU), within 1e-15 of the exact erf, and it shares exp(−z²) with the
derivative.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from ..layout import HPCode

TAIL_SIGMAS = 6.5
"""The PSF is truncated beyond this many σ (its erf tail is < 1e-10 there)."""

CHUNK_BUDGET = 1 << 22
"""Elements of the kernel's largest intermediate per chunk of pixels, forward-mode tangents and
batch included: every evaluation of the model is chunked to stay under it (bounds memory)."""


def gauss_legendre(order: int) -> tuple[np.ndarray, np.ndarray]:
    """Nodes in [−½, ½] and weights (summing to 1) of the ``order``-point Gauss–Legendre rule."""
    x, w = np.polynomial.legendre.leggauss(int(order))
    return x / 2, w / 2


_ERFCX_K = 2.0
"""Scale of the map t = (|z| − K)/(|z| + K) of [0, ∞) onto [−1, 1) for the erfcx series."""


def _erfcx_chebyshev(degree: int = 24, nodes: int = 200) -> np.ndarray:
    """Chebyshev coefficients (in t) of erfcx(z) = exp(z²)·erfc(z) on z ≥ 0, by interpolation
    at ``nodes`` Chebyshev points: the series of degree 24 is within 7e-16 of erf (measured on
    a 1e-5 grid of [−8, 8])."""
    from scipy.special import erfcx

    t = np.cos(np.pi * (np.arange(nodes) + 0.5) / nodes)
    return np.polynomial.chebyshev.chebfit(t, erfcx(_ERFCX_K * (1 + t) / (1 - t)), degree)


_ERFCX = _erfcx_chebyshev()


def erf_and_gauss(z):
    """erf(z) and exp(−z²) (elementwise).

    float64: sign(z)·(1 − exp(−z²)·erfcx(|z|)), erfcx by Clenshaw's recurrence on its
    Chebyshev series (:func:`_erfcx_chebyshev`) read at min(|z|, 30) (beyond, exp(−z²) = 0 and
    erf = ±1 exactly, infinite arguments included); absolute error ≤ 7e-16. Other dtypes: XLA's
    erf.
    """
    gauss = jnp.exp(-z * z)
    if z.dtype != jnp.float64:
        return jax.scipy.special.erf(z), gauss
    a = jnp.minimum(jnp.abs(z), 30.0)
    t = (a - _ERFCX_K) / (a + _ERFCX_K)
    t2 = 2 * t
    b1 = jnp.zeros_like(t)
    b2 = jnp.zeros_like(t)
    for ck in _ERFCX[:0:-1]:
        b1, b2 = t2 * b1 - b2 + ck, b1
    erfcx = t * b1 - b2 + _ERFCX[0]
    return jnp.sign(z) * (1 - gauss * erfcx), gauss


QUADRATURE_TOL = 1e-5
"""Largest quadrature error (of the contrast) :func:`quadrature_order` allows."""


@functools.lru_cache(maxsize=64)
def aperture_error(order: int, psf_sigma: float) -> float:
    """Largest error (of the contrast) of the ``order``-point Gauss–Legendre rule for the 1 px
    aperture integral of a straight edge blurred by a Gaussian PSF of ``psf_sigma`` (px), over
    edge offsets −4…4 px against the closed form (∫ erf = z·erf z + exp(−z²)/√π), doubled for
    the two axes of the product rule. 3 points: 2.2e-6 at σ = 1 px, 7e-6 at 0.83 px."""
    from scipy.special import erf

    s = float(psf_sigma)
    t = np.linspace(-4.0, 4.0, 8001)

    def antiderivative(x):  # of ½ erfc(x/(√2 σ))
        z = x / (math.sqrt(2) * s)
        return 0.5 * x - 0.5 * (x * erf(z) + s * math.sqrt(2 / math.pi) * np.exp(-z * z))

    exact = antiderivative(t + 0.5) - antiderivative(t - 0.5)
    nodes, weights = gauss_legendre(order)
    rule = sum(w * 0.5 * (1 - erf((t + x) / (math.sqrt(2) * s)))
               for x, w in zip(nodes, weights, strict=True))
    return 2 * float(np.max(np.abs(rule - exact)))


def quadrature_order(psf_sigma: float, max_order: int, tol: float = QUADRATURE_TOL) -> int:
    """The smallest Gauss–Legendre order ≤ ``max_order`` whose :func:`aperture_error` at PSF σ
    ``psf_sigma`` (px, the smallest σ the model will see) is ≤ ``tol``; ``max_order`` if none."""
    for order in range(1, int(max_order)):
        if aperture_error(order, round(float(psf_sigma), 3)) <= tol:
            return order
    return int(max_order)


def window_reach(code: HPCode, pixel_size, psf_sigma, margin_px: float = 0.0,
                 tail_sigmas: float = TAIL_SIGMAS) -> float | None:
    """Reach R (modules) of the PSF around a pixel centre, or None for the whole grid.

    A quadrature node lies within 0.75 px of its pixel centre (√2·½ px at most), so every module
    edge that one of its nodes sees before the erf saturates (``tail_sigmas``·σ, by default
    ``TAIL_SIGMAS``) lies within R = (``tail_sigmas``·σ + 0.75 px + ``margin_px``)/module of the
    centre, rounded up to a quarter module (``margin_px``: how far the code may move from the
    pose the window is placed at; :func:`hpjax.render._fit_kernel.fit_pixels`). None when the
    pixel size or σ are traced (unknown at trace time) or when the window of
    :func:`window_edges` edges would span the grid anyway: the whole grid is used then.
    """
    try:
        s = float(np.asarray(pixel_size))
        sigma = float(np.asarray(psf_sigma))
    except Exception:
        return None
    # rounded up to a quarter module: the reach is a static (compile-time) value, so nearby
    # pixel sizes and σ (a refined pixel size per frame) share one compilation
    reach = math.ceil(4 * (float(tail_sigmas) * sigma + 0.75 + float(margin_px))
                      / (code.module_size / s)) / 4
    return None if math.floor(2 * reach) + 1 >= code.n_modules + 1 else reach


def code_window(code: HPCode, pixel_size, reach: float | None) -> int | None:
    """Side (px, static) of the square window around a code's centre outside which its coverage
    is exactly 0 (the code's circumscribed circle plus the PSF's ``reach`` and the pixel
    aperture: every module edge a pixel there sees borders two empty cells), or None when the
    reach or the pixel size is unknown (traced)."""
    if reach is None:
        return None
    try:
        module_px = code.module_size / float(np.asarray(pixel_size))
    except Exception:
        return None
    radius = (code.n_modules / 2 * math.sqrt(2) + reach) * module_px + 1.0
    return int(math.ceil(2 * radius)) + 2


def window_edges(code: HPCode, reach: float | None) -> int:
    """Module edges per axis the kernel evaluates at each pixel: ⌊2R⌋ + 1 (all edges within
    R of the pixel centre), or the grid's N + 1 for ``reach`` None."""
    return code.n_modules + 1 if reach is None else math.floor(2 * reach) + 1


def elements_per_pixel(codes, reaches, order: int, n_tangents: int = 0) -> int:
    """Size (array elements) of the kernel's largest intermediates per pixel, with
    ``n_tangents`` forward-mode tangents: what chunked evaluation budgets memory by."""
    m = max(window_edges(c, r) for c, r in zip(codes, reaches, strict=True))
    q = order * order
    return (m + 1) ** 2 + 6 * q * (m + 1) + 4 * q * n_tangents


def _edges(low: bool, a, lo, m: int, sigma_m):
    """erf and its derivatives at the m module edges lo + j of each pixel's window, for nodes
    ``a`` (modules): three (..., m) arrays.

    E_j = erf(z_j), z_j = (lo + j − a)/(√2 σ); ∂E_j/∂a = −2 g_j/(√2 σ) and ∂E_j/∂σ = −2 z_j g_j/σ
    with g = exp(−z²)/√π (σ in modules). ``low``: z is formed in the nodes' dtype, the rest in
    float32 (see :func:`code_coverage`).
    """
    dtype = a.dtype
    root2s = jnp.sqrt(jnp.asarray(2.0, dtype)) * sigma_m
    edges = lo.astype(dtype)[:, None] + jnp.arange(m, dtype=dtype)[None, :]
    z = (edges[:, None, :] - a[..., None]) / root2s
    if low:
        z, root2s, sigma_m = (jnp.asarray(v, jnp.float32) for v in (z, root2s, sigma_m))
        dtype = jnp.float32
    e, gauss = erf_and_gauss(z)
    g = gauss * jnp.asarray(2 / math.sqrt(math.pi), dtype)
    return e, -g / root2s, -(z * g) / sigma_m


def _edge_weights(cells):
    """Cells lo − 1 … lo + m − 1 along the last axis (..., m + 1) → the edge weights
    d_j = f_{j−1} − f_j of edges lo … lo + m − 1 (..., m) and the constant ½(first + last cell)
    (...,): the cells beyond the window, whose edges beyond reach have erf = ∓1."""
    return cells[..., :-1] - cells[..., 1:], 0.5 * (cells[..., 0] + cells[..., -1])


def _edge_sum(e, d, const):
    """½ Σ_j d_j·e_j + const over the last axis of ``e`` (P, Q, m); d (P, m), const (P,)
    (in the dtype of ``e``)."""
    return 0.5 * jnp.einsum("psj,pj->ps", e, d.astype(e.dtype)) + const.astype(e.dtype)[:, None]


@functools.partial(jax.custom_jvp, nondiff_argnums=(0,))
def _separable_nodes(low, a, b, sigma_m, lo_a, lo_b, da, db, ca, cb):
    """Σ M[r, c]·B_r(b)·A_c(a) at nodes a, b (P, Q) (modules) for M = outer(f_b, f_a), as
    (Σ_c f_a,c·A_c)(Σ_r f_b,r·B_r). Each 1-D sum is ½ Σ_j d_j·erf(z_j) + c over the m edges
    from ``lo`` (P,) within reach, with d_j = f_{j−1} − f_j (P, m) and c (P,) = ½(the cell
    before the first edge + the cell after the last): the edges beyond reach have erf = ∓1."""
    m = da.shape[-1]
    sa = _edge_sum(_edges(low, a, lo_a, m, sigma_m)[0], da, ca)
    sb = _edge_sum(_edges(low, b, lo_b, m, sigma_m)[0], db, cb)
    return (sa * sb).astype(a.dtype)


def _separable_parts(low, a, b, sigma_m, lo_a, lo_b, da, db, ca, cb):
    """:func:`_separable_nodes` and its derivatives in a, b and σ (modules), each (P, Q)."""
    m = da.shape[-1]
    ea, ea_a, ea_s = _edges(low, a, lo_a, m, sigma_m)
    eb, eb_b, eb_s = _edges(low, b, lo_b, m, sigma_m)
    zero = jnp.zeros_like(ca)
    sa, sa_a, sa_s = _edge_sum(ea, da, ca), _edge_sum(ea_a, da, zero), _edge_sum(ea_s, da, zero)
    sb, sb_b, sb_s = _edge_sum(eb, db, cb), _edge_sum(eb_b, db, zero), _edge_sum(eb_s, db, zero)
    dt = a.dtype
    return tuple(v.astype(dt) for v in (sa * sb, sa_a * sb, sa * sb_b, sa_s * sb + sa * sb_s))


@_separable_nodes.defjvp
def _separable_nodes_jvp(low, primals, tangents):
    ta, tb, tsigma = tangents[:3]  # the grid is not a differentiable input
    out, g_a, g_b, g_s = _separable_parts(low, *primals)
    return out, g_a * ta + g_b * tb + g_s * tsigma


def _row_sums(ea, dc, cc):
    """Per node and window row r: ½ Σ_j dc[r, j]·ea_j + cc[r] → (P, Q, m + 1) (in the dtype
    of ``ea``)."""
    return (0.5 * jnp.einsum("prj,psj->psr", dc.astype(ea.dtype), ea)
            + cc.astype(ea.dtype)[:, None, :])


def _over_rows(rows, eb):
    """½ Σ_i (rows_i − rows_{i+1})·eb_i + ½(rows_0 + rows_m): the sum over the window rows."""
    return (0.5 * jnp.sum((rows[..., :-1] - rows[..., 1:]) * eb, axis=-1)
            + 0.5 * (rows[..., 0] + rows[..., -1]))


@functools.partial(jax.custom_jvp, nondiff_argnums=(0,))
def _grid_nodes(low, a, b, sigma_m, lo_a, lo_b, dc, cc):
    """Σ M[r, c]·B_r(b)·A_c(a) at nodes a, b (P, Q) (modules) over each pixel's window: the
    m edges from ``lo_a``/``lo_b`` (P,) along each axis; ``dc`` (P, m + 1, m) and ``cc``
    (P, m + 1) are the column-edge weights and constants (as in :func:`_separable_nodes`) of
    the m + 1 window rows lo_b − 1 … lo_b + m − 1."""
    m = dc.shape[-1]
    rows = _row_sums(_edges(low, a, lo_a, m, sigma_m)[0], dc, cc)
    return _over_rows(rows, _edges(low, b, lo_b, m, sigma_m)[0]).astype(a.dtype)


def _grid_parts(low, a, b, sigma_m, lo_a, lo_b, dc, cc):
    """:func:`_grid_nodes` and its derivatives in a, b and σ (modules), each (P, Q)."""
    m = dc.shape[-1]
    ea, ea_a, ea_s = _edges(low, a, lo_a, m, sigma_m)
    eb, eb_b, eb_s = _edges(low, b, lo_b, m, sigma_m)
    zero = jnp.zeros_like(cc)
    rows, rows_a, rows_s = _row_sums(ea, dc, cc), _row_sums(ea_a, dc, zero), _row_sums(ea_s, dc,
                                                                                      zero)
    diff = rows[..., :-1] - rows[..., 1:]
    out = _over_rows(rows, eb)
    g_a = _over_rows(rows_a, eb)
    g_b = 0.5 * jnp.sum(diff * eb_b, axis=-1)
    g_s = _over_rows(rows_s, eb) + 0.5 * jnp.sum(diff * eb_s, axis=-1)
    return tuple(v.astype(a.dtype) for v in (out, g_a, g_b, g_s))


@_grid_nodes.defjvp
def _grid_nodes_jvp(low, primals, tangents):
    ta, tb, tsigma = tangents[:3]  # the grid is not a differentiable input
    out, g_a, g_b, g_s = _grid_parts(low, *primals)
    return out, g_a * ta + g_b * tb + g_s * tsigma


def code_coverage(code: HPCode, pose, pixel_size, psf_sigma, px, py, order: int,
                  reach: float | None, low: bool = False, modules=None):
    """Pixel-integrated, PSF-blurred coverage (0…1) of one code at pixel centres (px, py).

    ``px, py`` are flat arrays (px) of the same shape; ``pose`` a scalar :class:`Pose`;
    ``pixel_size`` in the code's units per px; ``psf_sigma`` in px; ``reach`` from
    :func:`window_reach` (static). Differentiable in pose, pixel size, σ and the pixel centres,
    with the erf sums' derivatives in closed form (a forward-mode tangent costs a few
    multiplies per node, not a pass over the module edges); not in the module grid.

    ``low``: the erf arguments z are formed in the pixels' dtype (the pose's resolution is
    kept), the erf, exp and edge sums in float32: each node's value and derivatives are then
    within ≈ 5e-7 (absolute, of a unit contrast) of the float64 ones, several times faster
    (the fit's model, :func:`hpjax.refine`).

    ``modules``: the code's N×N module grid as an array (a traced input: codes that differ
    only in their ID then share one compilation) instead of the constant ``code.modules``;
    for codes without :meth:`~hpjax.HPCode.grid_factors` only.
    """
    kernel, args, _ = _node_setup(code, pose, pixel_size, psf_sigma, px, py, order, reach, low,
                                  modules)
    return kernel(*args[:-1]) @ args[-1]


def _node_setup(code: HPCode, pose, pixel_size, psf_sigma, px, py, order: int,
                reach: float | None, low: bool, modules=None):
    """The node kernel (:func:`_separable_nodes` or :func:`_grid_nodes`) of one code at pixel
    centres (px, py), its arguments (nodes a, b (P, Q) in modules, σ in modules, window
    starts and edge weights; the last, the quadrature weights (Q,), is not a kernel argument
    but travels with them) and the geometry (cos θ, sin θ, modules per px) for the chain rule."""
    dtype = px.dtype
    n = code.n_modules
    scale = pixel_size / code.module_size  # modules per px
    sigma_m = psf_sigma * scale
    c, s = jnp.cos(pose.theta), jnp.sin(pose.theta)
    dx, dy = px - pose.x, py - pose.y
    # module coordinates: cell [k, k+1] is column/row k, edge k is at k
    a0 = (c * dx + s * dy) * scale + n / 2
    b0 = (-s * dx + c * dy) * scale + n / 2
    # one value per pixel for every use: XLA may recompute a0 inside several fusions, rounded
    # differently (fused multiply-adds), and the window start ⌈a0 − R⌉ — often at an integer
    # for a pixel-aligned pose — would then differ between the weights' gather and the edges
    a0, b0 = jax.lax.optimization_barrier((a0, b0))
    t, w = gauss_legendre(order)
    tx = jnp.asarray(np.repeat(t, order), dtype)  # node offsets in the pixel (px), x fastest
    ty = jnp.asarray(np.tile(t, order), dtype)
    wq = jnp.asarray(np.repeat(w, order) * np.tile(w, order), dtype)
    a = a0[:, None] + ((c * tx + s * ty) * scale)[None, :]
    b = b0[:, None] + ((-s * tx + c * ty) * scale)[None, :]
    m = window_edges(code, reach)
    pad = m + 1  # cell i of the grid is entry i + pad of a padded axis
    if reach is None:  # whole grid: edges 0 … N
        col0 = row0 = jnp.zeros(px.shape, jnp.int32)
    else:  # the first edge within reach, clipped where the code is out of reach anyway
        col0 = jnp.clip(jnp.ceil(a0 - reach).astype(jnp.int32), -m, n)
        row0 = jnp.clip(jnp.ceil(b0 - reach).astype(jnp.int32), -m, n)
    geometry = (c, s, scale)
    factors = code.grid_factors()
    if factors is not None:  # M = outer(f_r, f_c): Σ M[r, c]·B_r·A_c = (Σ f_r·B_r)(Σ f_c·A_c)

        def weights(f, lo):
            fp = jnp.pad(jnp.asarray(f, dtype), pad)
            return _edge_weights(fp[(lo + pad - 1)[:, None] + jnp.arange(m + 1)[None, :]])

        (da, ca), (db, cb) = weights(factors[1], col0), weights(factors[0], row0)
        return (functools.partial(_separable_nodes, low),
                (a, b, sigma_m, col0, row0, da, db, ca, cb, wq), geometry)
    grid = jnp.pad(jnp.asarray(code.modules if modules is None else modules, dtype), pad)
    span = jnp.arange(m + 1)
    block = grid[(row0 + pad - 1)[:, None, None] + span[None, :, None],
                 (col0 + pad - 1)[:, None, None] + span[None, None, :]]  # (P, m+1, m+1)
    dc, cc = _edge_weights(block)
    return functools.partial(_grid_nodes, low), (a, b, sigma_m, col0, row0, dc, cc, wq), geometry


def coverage_jacobian(code: HPCode, pose, pixel_size, psf_sigma, px, py, order: int,
                      reach: float | None, low: bool = False, modules=None):
    """:func:`code_coverage` (P,) and its derivatives (P, 5) in x, y (px), θ (rad), the pixel
    size and σ (px), in closed form: one pass over the nodes, the chain rule through the node
    coordinates done per pixel (∂a/∂x = −cos θ·k, ∂a/∂θ = b − N/2, ∂a/∂s = (a − N/2)/s, …,
    k = modules per px), instead of one forward-mode tangent per parameter."""
    kernel, args, (c, s, scale) = _node_setup(code, pose, pixel_size, psf_sigma, px, py, order,
                                              reach, low, modules)
    parts = _separable_parts if kernel.func is _separable_nodes else _grid_parts
    out, g_a, g_b, g_s = parts(low, *args[:-1])
    a, b, sigma_m, wq = args[0], args[1], args[2], args[-1]
    half = code.n_modules / 2
    ga, gb, gs = g_a @ wq, g_b @ wq, g_s @ wq
    d_theta = (g_a * (b - half) - g_b * (a - half)) @ wq
    d_scale = (g_a * (a - half) + g_b * (b - half)) @ wq + sigma_m * gs
    jac = jnp.stack([-scale * (c * ga - s * gb), -scale * (s * ga + c * gb), d_theta,
                     d_scale / pixel_size, scale * gs], axis=-1)
    return out @ wq, jac


def image_windows(codes, pixel_size, reaches, shape) -> tuple[tuple[int, int] | None, ...]:
    """Per code, the (rows, cols) of its :func:`code_window` clipped to the image ``shape``, or
    None where it is unknown or would not be smaller than the image (static)."""
    rows, cols = int(shape[0]), int(shape[1])
    out = []
    for code, reach in zip(codes, reaches, strict=True):
        side = code_window(code, pixel_size, reach)
        win = None if side is None else (min(side, rows), min(side, cols))
        out.append(win if win is not None and win[0] * win[1] < rows * cols else None)
    return tuple(out)


def _window_coverage(code, pose, pixel_size, psf_sigma, shape, window, order, reach, chunk,
                     dtype, modules=None):
    """A code's coverage on its ``window`` (rows, cols) of the image, placed about its centre
    and clipped into the image (the part of the code inside the image stays inside it), and
    the window's top-left (row, col)."""
    wr, wc = window
    r0 = jnp.clip(jnp.floor(pose.y - wr / 2), 0, shape[0] - wr).astype(jnp.int32)
    c0 = jnp.clip(jnp.floor(pose.x - wc / 2), 0, shape[1] - wc).astype(jnp.int32)
    py = jnp.broadcast_to((r0 + jnp.arange(wr))[:, None], window).reshape(-1).astype(dtype)
    px = jnp.broadcast_to((c0 + jnp.arange(wc))[None, :], window).reshape(-1).astype(dtype)
    cov = _in_chunks(functools.partial(_scene_kernel, code, pose, pixel_size, psf_sigma,
                                       order=order, reach=reach, modules=modules),
                     px, py, int(chunk))
    return cov.reshape(window), (r0, c0)


def _scene_kernel(code, pose, pixel_size, psf_sigma, px, py, order, reach, modules):
    """The renderer's coverage of one code at flat pixel centres: the unrolled kernel of
    :func:`hpjax.render._fit_kernel.window_coverage` in the pixels' dtype where the window is
    static, else :func:`code_coverage` on the whole grid."""
    if reach is None:
        return code_coverage(code, pose, pixel_size, psf_sigma, px, py, order, None,
                             modules=modules)
    from ._fit_kernel import window_coverage  # (that module builds on this one)

    return window_coverage(code, pose, pixel_size, psf_sigma, px, py, order, reach, modules)


def _in_chunks(fn, px, py, chunk: int):
    """``fn(px, py)`` over flat pixel centres, ``chunk`` pixels at a time (``lax.map``)."""
    n = px.shape[0]
    ch = min(int(chunk), n)
    n_chunks = -(-n // ch)
    if n_chunks == 1:
        return fn(px, py)
    pad = n_chunks * ch - n
    xy = (jnp.pad(px, (0, pad)).reshape(n_chunks, ch), jnp.pad(py, (0, pad)).reshape(n_chunks, ch))
    out = jax.lax.map(lambda a: fn(a[0], a[1]), xy)
    return jax.tree.map(lambda v: v.reshape(-1, *v.shape[2:])[:n], out)


def scene_coverage(codes, poses, pixel_size, psf_sigma, shape, order, reaches, chunk: int,
                   windows=None, grids=None):
    """Sum of the coverages of several codes over an image of ``shape``: in row chunks over
    the whole image, or, for a code with a window (``windows``, from :func:`image_windows`),
    only on the window around it (its coverage is exactly 0 outside: the same image, at the
    cost of the window's pixels). ``grids``: per code, its module grid as an array or None
    (``code.modules``; see :func:`code_coverage`)."""
    rows, cols = shape
    dtype = jnp.result_type(pixel_size, psf_sigma, *[p.x for p in poses])
    windows = (None,) * len(codes) if windows is None else tuple(windows)
    grids = (None,) * len(codes) if grids is None else tuple(grids)
    whole = [i for i, w in enumerate(windows) if w is None]
    total = jnp.zeros(shape, dtype)
    if whole:
        n_pix = rows * cols
        n_chunks = -(-n_pix // chunk)
        idx = jnp.arange(n_chunks * chunk).reshape(n_chunks, chunk)
        py = (idx // cols).astype(dtype)
        px = (idx % cols).astype(dtype)

        def one_chunk(xy):
            x, y = xy
            part = jnp.zeros(x.shape, dtype)
            for i in whole:
                part = part + _scene_kernel(codes[i], poses[i], pixel_size, psf_sigma, x, y,
                                            order, reaches[i], grids[i])
            return part

        total = jax.lax.map(one_chunk, (px, py)).reshape(-1)[:n_pix].reshape(rows, cols)
    for i, window in enumerate(windows):
        if window is not None:
            cov, start = _window_coverage(codes[i], poses[i], pixel_size, psf_sigma, shape,
                                          window, order, reaches[i], chunk, dtype, grids[i])
            part = jax.lax.dynamic_slice(total, start, window)
            total = jax.lax.dynamic_update_slice(total, part + cov, start)
    return total


def chunk_size(n_pix: int, order: int, codes, reaches, n_tangents: int = 0,
               batch: int = 1) -> int:
    """Pixels per chunk so that one chunk stays under :data:`CHUNK_BUDGET`.

    ``n_tangents`` is the number of forward-mode tangents carried along (``jacfwd``,
    ``linearize``); ``batch`` the number of images evaluated at once (``vmap``), which
    multiplies every intermediate.
    """
    per_pixel = elements_per_pixel(codes, reaches, order, n_tangents) * batch
    n_chunks = max(1, math.ceil(n_pix * per_pixel / CHUNK_BUDGET))
    return int(max(1, math.ceil(n_pix / n_chunks)))


def coverage_at(code: HPCode, pose, pixel_size, psf_sigma, px, py, order: int,
                reach: float | None, chunk: int, low: bool = False, jacobian: bool = False,
                modules=None):
    """:func:`code_coverage` at flat pixel centres ``px, py`` (px), ``chunk`` pixels at a time;
    with ``jacobian``, :func:`coverage_jacobian` (the coverage and its (P, 5) derivatives);
    ``modules`` as in :func:`code_coverage`."""
    fn = coverage_jacobian if jacobian else code_coverage
    return _in_chunks(lambda x, y: fn(code, pose, pixel_size, psf_sigma, x, y, order, reach,
                                      low, modules), px, py, chunk)


def signal_levels(coverage, background, contrast, sign, saturation=None):
    """``background + sign·contrast·coverage`` (DN), clipped at ``saturation`` (DN) when given."""
    signal = background + sign * contrast * coverage
    return signal if saturation is None else jnp.minimum(signal, saturation)


def saturation_level(camera):
    """The full-well level (DN), ``full_well/gain``, or None when the camera does not clip."""
    return None if camera.full_well is None else camera.full_well / camera.gain


def noise_free_image(codes: Sequence[HPCode], poses, shape, *, pixel_size, psf_sigma,
                     background, contrast, sign, quadrature: int, reaches,
                     chunk: int | None = None, saturation=None, windows=None, grids=None):
    """Noise-free signal (DN) of a scene of codes on a ``shape`` image.

    ``background + sign·contrast·coverage``, clipped at ``saturation`` (DN, the full well) when
    given: the image :func:`hpjax.render_image` draws its noise around, before quantisation.

    Parameters
    ----------
    codes, poses : sequences of :class:`HPCode` and scalar :class:`Pose` (px, rad).
    shape : (rows, cols) (px), static.
    pixel_size : physical units per px. psf_sigma : px. background, contrast : DN.
    sign : +1 (bright dots) or −1 (dark dots).
    quadrature : Gauss–Legendre order of the pixel-aperture integral, static.
    reaches : per code, the PSF's reach in modules (static float) or None (whole grid); see
        :func:`window_reach`.
    chunk : pixels per chunk (static); None: :func:`chunk_size` without tangents.
    windows : per code, its window (rows, cols) or None (static; :func:`image_windows`): a
        code with a window is evaluated on it only (the same image). None: the whole image
        for every code.
    grids : per code, its module grid as an array (traced: codes that differ only in their
        ID share one compilation) or None (``code.modules``, a constant); None: all constant.
    """
    shape = (int(shape[0]), int(shape[1]))
    if chunk is None:
        chunk = chunk_size(shape[0] * shape[1], quadrature, codes, reaches)
    cov = scene_coverage(tuple(codes), list(poses), pixel_size, psf_sigma, shape, quadrature,
                         tuple(reaches), int(chunk), windows, grids)
    return signal_levels(cov, background, contrast, sign, saturation)


def pixel_variance(mean, camera, noise: str, quantization: bool = True):
    """Per-pixel noise variance (DN²) of the noise-free ``mean`` image for model ``noise``.

    read² (+ max(mean, 0)/gain for "shot"/"gaussian") (+ 1/12 when ``quantization`` and the
    camera quantises: the uniform-rounding-error model, valid when the other noise is ≳ 0.5 DN).
    """
    var = jnp.broadcast_to(jnp.asarray(camera.read_noise, mean.dtype) ** 2, mean.shape)
    if noise in ("shot", "gaussian"):
        var = var + jnp.maximum(mean, 0) / camera.gain
    if quantization and camera.bits is not None:
        var = var + 1.0 / 12.0
    return var
