"""Continuous image of a code: module squares blurred by a Gaussian PSF, integrated over pixels.

A square module convolved with an isotropic Gaussian separates, in the code axes (u, v), into a
product of erf differences, so the blurred coverage at a point is ``Σ M[r, c]·B_r(v)·A_c(u)``
over the few modules near it (DESIGN §4). The pixel aperture (a 1 px box) is integrated by
Gauss–Legendre quadrature of the smooth blurred field.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

from ..layout import HPCode

TAIL_SIGMAS = 6.5
"""The PSF is truncated beyond this many σ (its erf tail is < 1e-10 there)."""


def gauss_legendre(order: int) -> tuple[np.ndarray, np.ndarray]:
    """Nodes in [−½, ½] and weights (summing to 1) of the ``order``-point Gauss–Legendre rule."""
    x, w = np.polynomial.legendre.leggauss(int(order))
    return x / 2, w / 2


def window_half_width(code: HPCode, pixel_size, psf_sigma) -> int | None:
    """Half width h (modules) of the window of modules that can reach a pixel, or None.

    A quadrature node lies within 0.75 px of its pixel centre (√2·½ px at most) and the cell
    of a pixel centre's module is in the window, so h modules on either side of it reach
    ``TAIL_SIGMAS``·σ + 0.75 px beyond any node. None when pixel size or σ are traced (unknown
    at trace time): the whole grid is used then.
    """
    try:
        s = float(np.asarray(pixel_size))
        sigma = float(np.asarray(psf_sigma))
    except Exception:
        return None
    m_px = code.module_size / s
    h = math.ceil((TAIL_SIGMAS * sigma + 0.75) / m_px)
    return None if 2 * h + 1 >= code.n_modules + 2 else h


def _axis_weights(a, edges, sigma_m):
    """Blurred 1-D coverage of unit cells [e_k, e_k+1] at positions a: (..., K)."""
    e = jax.scipy.special.erf((edges - a[..., None]) / (jnp.sqrt(2.0).astype(a.dtype) * sigma_m))
    return 0.5 * (e[..., 1:] - e[..., :-1])


def code_coverage(code: HPCode, pose, pixel_size, psf_sigma, px, py, order: int, h: int | None):
    """Pixel-integrated, PSF-blurred coverage (0…1) of one code at pixel centres (px, py).

    ``px, py`` are flat arrays (px) of the same shape; ``pose`` a scalar :class:`Pose`;
    ``pixel_size`` in the code's units per px; ``psf_sigma`` in px.
    """
    dtype = px.dtype
    n = code.n_modules
    grid = jnp.asarray(code.modules, dtype)
    scale = pixel_size / code.module_size  # modules per px
    sigma_m = psf_sigma * scale
    c, s = jnp.cos(pose.theta), jnp.sin(pose.theta)
    dx, dy = px - pose.x, py - pose.y
    # module coordinates: cell [k, k+1] is column/row k
    a0 = (c * dx + s * dy) * scale + n / 2
    b0 = (-s * dx + c * dy) * scale + n / 2
    t, w = gauss_legendre(order)
    tx = np.repeat(t, order)  # node offsets inside the pixel (px), x fastest within y
    ty = np.tile(t, order)
    wq = jnp.asarray(np.repeat(w, order) * np.tile(w, order), dtype)
    tx = jnp.asarray(tx, dtype)
    ty = jnp.asarray(ty, dtype)
    da = (c * tx + s * ty) * scale
    db = (-s * tx + c * ty) * scale
    a = a0[:, None] + da[None, :]
    b = b0[:, None] + db[None, :]
    if h is None:  # whole grid
        k = n
        col0 = jnp.zeros(px.shape, jnp.int32)
        row0 = col0
        local = jnp.broadcast_to(grid, (px.shape[0], n, n))
    else:
        k = 2 * h + 1
        pad = k + 1
        padded = jnp.pad(grid, pad)
        col0 = jnp.clip(jnp.floor(a0).astype(jnp.int32) - h, -pad, n + pad - k)
        row0 = jnp.clip(jnp.floor(b0).astype(jnp.int32) - h, -pad, n + pad - k)
        offs = jnp.arange(k)
        local = padded[(row0 + pad)[:, None, None] + offs[None, :, None],
                       (col0 + pad)[:, None, None] + offs[None, None, :]]
    edges = jnp.arange(k + 1, dtype=dtype)
    wa = _axis_weights(a, (col0.astype(dtype)[:, None] + edges[None, :])[:, None, :], sigma_m)
    wb = _axis_weights(b, (row0.astype(dtype)[:, None] + edges[None, :])[:, None, :], sigma_m)
    rows = jnp.einsum("prc,psc->psr", local, wa)
    per_node = jnp.sum(rows * wb, axis=-1)
    return per_node @ wq


def scene_coverage(codes, poses, pixel_size, psf_sigma, shape, order, hs, chunk: int):
    """Sum of the coverages of several codes over an image of ``shape``, in row chunks."""
    rows, cols = shape
    dtype = jnp.result_type(pixel_size, psf_sigma, *[p.x for p in poses])
    n_pix = rows * cols
    n_chunks = -(-n_pix // chunk)
    idx = jnp.arange(n_chunks * chunk).reshape(n_chunks, chunk)
    py = (idx // cols).astype(dtype)
    px = (idx % cols).astype(dtype)

    def one_chunk(xy):
        x, y = xy
        total = jnp.zeros(x.shape, dtype)
        for code, pose, h in zip(codes, poses, hs, strict=True):
            total = total + code_coverage(code, pose, pixel_size, psf_sigma, x, y, order, h)
        return total

    out = jax.lax.map(one_chunk, (px, py))
    return out.reshape(-1)[:n_pix].reshape(rows, cols)
