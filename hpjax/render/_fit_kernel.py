"""The forward model's fast path for fixed pixels: the refinement's float32 kernel and the
renderer's kernel in the pixels' dtype.

The same sums as the general kernel of :mod:`hpjax.render._forward` (a window of module edges
per pixel, Gauss–Legendre nodes over the pixel aperture, erfs of the edges), with each pixel's
window placed once at a pose (:func:`fit_pixels`: a fit's start pose) and the sums written as
vectorised loops over pixel arrays (:func:`fit_coverage`). The fit evaluates them in float32,
tested equal to the general kernel (tests/test_forward.py) to float32 rounding: 5e-7 of a unit
contrast; the renderer (:func:`window_coverage`) in float64, equal to it to float64 rounding
and 3–5 times faster on a CPU (``bench/render.py``).
"""

from __future__ import annotations

import functools
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp

from .._pose import Pose
from ..layout import HPCode
from ._forward import code_coverage, gauss_legendre, window_edges


class FitPixels(NamedTuple):
    """Per-pixel data of :func:`fit_coverage` for a fixed set of pixels, placed once at a
    starting pose (:func:`fit_pixels`): everything of the kernel that does not change while a
    fit moves the code by less than the window's margin.

    ``dxp, dyp`` (P,): the pixel centres minus the starting position (px); ``fa, fb`` (P,): the
    window's first column and row edge minus the pixel centre's module coordinates at the start;
    ``w`` (m, m, P), ``v`` (m, P), ``u`` (m, P), ``k`` (P,): the window's coverage as a bilinear
    form of the edge erfs, Σ w_ij·E_b,i·E_a,j + Σ v_i·E_b,i + Σ u_j·E_a,j + k (row edges i,
    column edges j: the corner, row-edge, column-edge and constant terms of the m + 1 window
    cells per axis). All in the kernel's dtype (float32 for the fit).
    """

    dxp: jax.Array
    dyp: jax.Array
    fa: jax.Array
    fb: jax.Array
    w: jax.Array
    v: jax.Array
    u: jax.Array
    k: jax.Array


def fit_pixels(code: HPCode, pose, pixel_size, px, py, reach: float, modules=None,
               kernel_dtype=jnp.float32) -> FitPixels:
    """:class:`FitPixels` of one code at pixel centres ``px, py`` (flat, px) for a code at
    ``pose``/``pixel_size``; ``reach`` (static, modules) from :func:`_forward.window_reach`
    with the largest move of the fit as its margin; ``modules`` as in
    :func:`_forward.code_coverage` (any grid, separable or not); ``kernel_dtype``: the kernel's."""
    kd = kernel_dtype
    dtype = px.dtype
    n = code.n_modules
    scale = pixel_size / code.module_size
    c, s = jnp.cos(pose.theta), jnp.sin(pose.theta)
    dx, dy = px - pose.x, py - pose.y
    a0 = (c * dx + s * dy) * scale + n / 2
    b0 = (-s * dx + c * dy) * scale + n / 2
    # one value per pixel for the window start and the offsets from it (see _forward._node_setup)
    a0, b0 = jax.lax.optimization_barrier((a0, b0))
    m = window_edges(code, reach)
    pad = m + 1
    col0 = jnp.clip(jnp.ceil(a0 - reach).astype(jnp.int32), -m, n)
    row0 = jnp.clip(jnp.ceil(b0 - reach).astype(jnp.int32), -m, n)
    grid = jnp.pad(jnp.asarray(code.modules if modules is None else modules, kd), pad)
    # the weights of every window position (row0, col0 in −m … N), then one row per pixel
    side = n + m + 1
    block = jnp.stack([jnp.stack([grid[i:i + side, j:j + side] for j in range(m + 1)])
                       for i in range(m + 1)])  # (m+1, m+1, side, side): cell (i, j) of each
    dc = block[:, :-1] - block[:, 1:]  # column-edge weights of each window row (m+1, m, …)
    cc = 0.5 * (block[:, 0] + block[:, -1])  # and its constant (m+1, …)
    w, v = 0.25 * (dc[:-1] - dc[1:]), 0.5 * (cc[:-1] - cc[1:])
    u, k = 0.25 * (dc[0] + dc[m]), 0.5 * (cc[0] + cc[m])
    table = jnp.concatenate([w.reshape(m * m, -1), v.reshape(m, -1), u.reshape(m, -1),
                             k.reshape(1, -1)]).T  # (positions, m² + 2m + 1)
    rows = jnp.take(table, (row0 + m) * side + (col0 + m), axis=0).T  # (m² + 2m + 1, P)
    return FitPixels(dxp=dx.astype(kd), dyp=dy.astype(kd),
                     fa=(col0.astype(dtype) - a0).astype(kd),
                     fb=(row0.astype(dtype) - b0).astype(kd),
                     w=rows[:m * m].reshape(m, m, -1), v=rows[m * m:m * m + m],
                     u=rows[m * m + m:m * m + 2 * m], k=rows[-1])


def computed_once(fn, args, one):
    """``fn(*args)`` (pytrees of arrays) evaluated inside a while loop of ``one`` trip (a traced
    1 that XLA cannot see is 1), ``args`` passed through a select on the trip counter so that
    the work stays inside the loop: a computation boundary, so that XLA neither fuses (and
    recomputes) the result into each of its consumers nor merges the erfs of several such
    sums into arrays kept in memory (an optimisation barrier does neither on a CPU)."""
    shapes = jax.eval_shape(fn, *args)
    init = (jnp.zeros((), jnp.int32), jax.tree.map(lambda a: jnp.zeros(a.shape, a.dtype), shapes))

    def body(state):
        i = state[0]
        live = jax.tree.map(lambda a: jnp.where(i >= 0, a, jnp.zeros_like(a)), args)
        return i + 1, fn(*live)

    return jax.lax.while_loop(lambda state: state[0] < one, body, init)[1]


def fit_coverage(code: HPCode, fp: FitPixels, pose0, pixel_size0, pose, pixel_size, psf_sigma,
                 order: int, jacobian: bool = False, one=None, unroll: int | None = None):
    """The coverage of :func:`_forward.code_coverage` (``low=True``) at the pixels of ``fp``
    (placed at ``pose0``/``pixel_size0``) for the code at ``pose``/``pixel_size``/``psf_sigma``,
    and with ``jacobian`` its derivatives in x, y, θ, the pixel size and σ (a tuple of five
    (P,)), as :func:`_forward.coverage_jacobian`: the refinement's fast path, in the dtype of
    ``fp`` throughout (float32 for the fit).

    The same sums as :func:`_forward._grid_nodes` (a window of m edges per axis, ``order``²
    Gauss–Legendre nodes per pixel), written for a CPU: the window is the
    one placed at the start (its margin covers the move), the node coordinates are the start's
    plus the change of the pose (small, so float32 keeps the pose's resolution), and the sums
    over the edges are unrolled into elementwise operations on pixel arrays, one pass over the
    nodes per sum (the value, and five for the derivatives; vectorised loops: the batched small
    contractions of the general kernel are several times slower). ``one``: a traced 1 (see
    :func:`computed_once`); given, each sum is computed once whatever uses it. ``unroll``: nodes
    per iteration of the loop over the nodes (None: ``order``).
    """
    kd = fp.dxp.dtype
    m = fp.w.shape[0]
    k0 = pixel_size0 / code.module_size
    k = pixel_size / code.module_size
    c0, s0 = jnp.cos(pose0.theta), jnp.sin(pose0.theta)
    c, s = jnp.cos(pose.theta), jnp.sin(pose.theta)
    ex, ey = pose.x - pose0.x, pose.y - pose0.y
    # a(p) − a(p₀) = α·dxp + β·dyp + γ_a, b(p) − b(p₀) = −β·dxp + α·dyp + γ_b (small)
    alpha = jnp.asarray(k * c - k0 * c0, kd)
    beta = jnp.asarray(k * s - k0 * s0, kd)
    gam_a = jnp.asarray(-k * (c * ex + s * ey), kd)
    gam_b = jnp.asarray(-k * (-s * ex + c * ey), kd)
    fa = fp.fa - (alpha * fp.dxp + beta * fp.dyp + gam_a)
    fb = fp.fb - (alpha * fp.dyp - beta * fp.dxp + gam_b)
    sigma_m = jnp.asarray(psf_sigma * k, kd)
    inv = 1 / (math.sqrt(2) * sigma_m)
    cf, sf, kf = (jnp.asarray(v, kd) for v in (c, s, k))
    t, wt = gauss_legendre(order)
    nodes = [(float(tx), float(ty), float(wx * wy)) for tx, wx in zip(t, wt, strict=True)
             for ty, wy in zip(t, wt, strict=True)]

    def node_term(kind, fa, fb, inv, tx, ty):
        """One node's term of a sum (P,) (see ``node_sum``), the node at (tx, ty) px from the
        pixel centre."""
        w = [[fp.w[i, j] for j in range(m)] for i in range(m)]
        need_a = kind != "pa"  # erf of the column edges (for the row sums)
        need_b = kind != "pb"
        da = (cf * tx + sf * ty) * kf  # the node's offset from the pixel centre (modules)
        db = (cf * ty - sf * tx) * kf
        za = [(fa + (j - da)) * inv for j in range(m)]
        zb = [(fb + (i - db)) * inv for i in range(m)]
        if need_a:
            ea = [jax.scipy.special.erf(z) for z in za]
            rows = [sum(w[i][j] * ea[j] for j in range(m)) + fp.v[i] for i in range(m)]
        if need_b:
            eb = [jax.scipy.special.erf(z) for z in zb]
        if kind == "value":
            return (sum(rows[i] * eb[i] for i in range(m))
                    + sum(fp.u[j] * ea[j] for j in range(m)) + fp.k)
        if need_b:
            cols = [sum(w[i][j] * eb[i] for i in range(m)) + fp.u[j] for j in range(m)]
            ga = [jnp.exp(-z * z) for z in za]
        if need_a:
            gb = [jnp.exp(-z * z) for z in zb]
        if kind == "ps":
            return (sum(cols[j] * za[j] * ga[j] for j in range(m))
                    + sum(rows[i] * zb[i] * gb[i] for i in range(m)))
        pa = sum(cols[j] * ga[j] for j in range(m)) if need_b else 0.0
        pb = sum(rows[i] * gb[i] for i in range(m)) if need_a else 0.0
        return {"pa": pa, "pb": pb, "mt": db * pa - da * pb, "ms": da * pa + db * pb}[kind]

    def node_sum(kind, fa, fb, inv):
        """One of the kernel's sums over the nodes (P,): "value"; or, of the node's ∂/∂a, ∂/∂b
        and σ·∂/∂σ (up to constant factors), "pa", "pb", "ps", and the moments "mt" (θ) and
        "ms" (scale) of ∂/∂a, ∂/∂b over the nodes' offsets within the pixel. A loop over the
        nodes, ``order`` of them per iteration (each iteration one vectorised loop over the
        pixels; unrolling all nodes compiles several times longer for ≈ 15 % less time)."""
        if len(nodes) == 1:
            return node_term(kind, fa, fb, inv, *nodes[0][:2])
        table = jnp.asarray(nodes, kd)

        def add(q, total):
            tx, ty, wq = table[q]
            return total + wq * node_term(kind, fa, fb, inv, tx, ty)

        return jax.lax.fori_loop(0, len(nodes), add, jnp.zeros_like(fa),
                                 unroll=order if unroll is None else unroll)

    def one_sum(kind):
        args = (fa, fb, inv)
        fn = functools.partial(node_sum, kind)
        return fn(*args) if one is None else computed_once(fn, args, one)

    val = one_sum("value")
    if not jacobian:
        return val
    # one pass per sum: XLA's CPU compiler does not fuse several outputs into one loop, and
    # sums that share their erfs would keep every node's erfs in memory (several times slower)
    acc = {kind: one_sum(kind) for kind in ("pa", "pb", "ps", "mt", "ms")}
    # ∂E/∂a = −(2/√π)·exp(−z²)/(√2 σ), ∂E/∂σ = −(2/√π)·z·exp(−z²)/σ (σ in modules)
    g = -2 / math.sqrt(math.pi)
    g_a, g_b, m_t, m_s = (g * inv * acc[kind] for kind in ("pa", "pb", "mt", "ms"))
    g_s = (g / sigma_m) * acc["ps"]
    # the pixel centre's module coordinates at the pose, less N/2 (the chain rule's lever arms)
    dx, dy = fp.dxp - jnp.asarray(ex, kd), fp.dyp - jnp.asarray(ey, kd)
    a_c = (cf * dx + sf * dy) * kf
    b_c = (cf * dy - sf * dx) * kf
    d_theta = g_a * b_c - g_b * a_c + m_t
    d_scale = g_a * a_c + g_b * b_c + m_s + sigma_m * g_s
    return val, (-kf * (cf * g_a - sf * g_b), -kf * (sf * g_a + cf * g_b), d_theta,
                 d_scale / jnp.asarray(pixel_size, kd), kf * g_s)



def window_coverage(code: HPCode, pose, pixel_size, psf_sigma, px, py, order: int, reach: float,
                    modules=None):
    """:func:`_forward.code_coverage` (P,) at pixel centres ``px, py`` (flat, px) by this
    module's kernel in their dtype, the windows placed at the pose itself: the renderer's
    kernel where the window is static (``reach`` from :func:`_forward.window_reach`).

    Differentiable as :func:`_forward.code_coverage`, whose closed-form derivatives it uses (a
    custom JVP): in the pose, pixel size, σ and the pixel centres, not in the module grid;
    differentiated, the values are the general kernel's too (the same to rounding).
    """
    dtype = px.dtype
    geometry = tuple(jnp.asarray(v, dtype) for v in (pose.x, pose.y, pose.theta, pixel_size,
                                                     psf_sigma))
    return _window_coverage(code, int(order), float(reach), *geometry, px, py, modules)


@functools.partial(jax.custom_jvp, nondiff_argnums=(0, 1, 2))
def _window_coverage(code, order, reach, x, y, theta, pixel_size, psf_sigma, px, py, modules):
    pose = Pose(x, y, theta)
    fp = fit_pixels(code, pose, pixel_size, px, py, reach, modules, kernel_dtype=px.dtype)
    # one node per loop iteration: as fast here as several, and a shorter compilation
    return fit_coverage(code, fp, pose, pixel_size, pose, pixel_size, psf_sigma, order,
                        unroll=1)


@_window_coverage.defjvp
def _window_coverage_jvp(code, order, reach, primals, tangents):
    """The general kernel's value and closed-form tangent (several derivative sums from one
    pass over the nodes: cheaper than this kernel's five passes)."""
    modules = primals[-1]

    def general(x, y, theta, pixel_size, psf_sigma, px, py):
        return code_coverage(code, Pose(x, y, theta), pixel_size, psf_sigma, px, py, order,
                             reach, modules=modules)

    return jax.jvp(general, primals[:-1], tangents[:-1])
