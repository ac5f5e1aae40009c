"""Illumination under the symmetric passes' mask: the snapshot's level and ramp removed and its
contrast gradient divided out, without seeing the code's own pattern.

The symmetric passes read the centre c from the phases of the masked snapshot's transform at
the lattice frequencies, which are exact for content point-symmetric about c. An additive
ramp (a·(x − cx)) is odd about c: its transform is imaginary there, e^(−i k·c)·i·a·∂M̂/∂k
(M the mask), and moves the phases (0.013 px for 3000 DN over 512 px at 8 px periods). A
contrast gradient (the code's modulation times 1 + g·(x − cx)) adds the odd part g·(x − cx)·s.
Both are removed here with weights that make the code's own contribution vanish: the mask m
and the code under it are point-symmetric about c, so Σ m·s·(x − cx) = 0 and
Σ m·s²·(x − cx) = 0 for any such content, while a ramp gives Σ m·a·(x − cx)² and a gradient
gives Σ m·s²·2g·(x − cx)². Least squares with these odd moments (and the even ones for the
level) give the ramp and the gradient free of the code's pattern.
"""

from __future__ import annotations

import jax.numpy as jnp


def _moments(weight, dx, dy, order: int = 2):
    """[a, b] = Σ weight·dy^a·dx^b for a, b ≤ ``order`` ((S, S) weight, (S,) offsets)."""
    powers_x = jnp.stack([dx**n for n in range(order + 1)], axis=1)  # (S, order + 1)
    powers_y = jnp.stack([dy**n for n in range(order + 1)])
    return powers_y @ (weight @ powers_x)


def _plane(mom_weight, mom_values):
    """Weighted least-squares plane a + sx·dx + sy·dy from the weight's and the weighted
    values' moments (:func:`_moments`)."""
    w = mom_weight
    normal = jnp.stack([jnp.stack([w[0, 0], w[0, 1], w[1, 0]]),
                        jnp.stack([w[0, 1], w[0, 2], w[1, 1]]),
                        jnp.stack([w[1, 0], w[1, 1], w[2, 0]])])
    rhs = jnp.stack([mom_values[0, 0], mom_values[0, 1], mom_values[1, 0]])
    return jnp.linalg.solve(normal, rhs)


def _gradient(mom_power):
    """Relative contrast slopes g = (g_x, g_y), 1/px, from the moments of m·s² (s the flattened
    snapshot, m the mask; :func:`_moments` to order 4).

    With s = (1 + q)·s₀, q = g·d (d the offset from the centre) and m·s₀² point-symmetric, the
    odd terms vanish: N = Σ m·s²·d = 2 (D − Q) g exactly, D = Σ m·s²·d dᵀ and
    Q = Σ m·s²·q²·d dᵀ (to order g⁴). g from N = 2 D g, then once more with Q at that g (a
    gradient 0.5 → 1 over 512 px: 1e-3 of it left after the first solve)."""
    p = mom_power

    def solve(a_xx, a_xy, a_yy):
        det = a_xx * a_yy - a_xy * a_xy
        det = jnp.where(det > 0, det, 1.0)  # a blank snapshot: no gradient
        return (0.5 * (a_yy * p[0, 1] - a_xy * p[1, 0]) / det,
                0.5 * (a_xx * p[1, 0] - a_xy * p[0, 1]) / det)

    gx, gy = solve(p[0, 2], p[1, 1], p[2, 0])
    gxx, gxy, gyy = gx * gx, 2 * gx * gy, gy * gy
    q_xx = gxx * p[0, 4] + gxy * p[1, 3] + gyy * p[2, 2]
    q_xy = gxx * p[1, 3] + gxy * p[2, 2] + gyy * p[3, 1]
    q_yy = gxx * p[2, 2] + gxy * p[3, 1] + gyy * p[4, 0]
    return solve(p[0, 2] - q_xx, p[1, 1] - q_xy, p[2, 0] - q_yy)


def flatten_background(part, mask, dx, dy):
    """``part`` (an S×S window, DN) times the point-symmetric ``mask``: less its level and ramp,
    divided by its relative contrast gradient, less the level and ramp left, all fitted under
    the mask; ``dx``, ``dy`` (S,) are the window's pixel offsets (px) from the mask's centre.
    (The second plane takes the ramp that the gradient gave the first one beyond the code's
    mean level: without it, 4e-6 px of a 0.5 → 1 gradient over 512 px is left at 8 px
    periods, 1e-7 px with it.)"""
    mom_mask = _moments(mask, dx, dy)
    a, sx, sy = _plane(mom_mask, _moments(mask * part, dx, dy))
    flat = part - (a + sx * dx[None, :] + sy * dy[:, None])
    gx, gy = _gradient(_moments(mask * flat * flat, dx, dy, order=4))
    # (floored: a gradient that would reach zero in the window is no illumination)
    flat = flat / jnp.maximum(1 + gx * dx[None, :] + gy * dy[:, None], 0.1)
    a, sx, sy = _plane(mom_mask, _moments(mask * flat, dx, dy))
    return mask * (flat - (a + sx * dx[None, :] + sy * dy[:, None]))
