"""Soft masks of an HP code's periodic area (code frame, modules) and the snapshot windows of the
phase estimator.

Two masks: the frequency passes' (the code square less its border, the ID row's extra margin
and the three finder corners) weights their phase-plane fits; the symmetric passes' is
point-symmetric about the code centre and covers only point-symmetric content (the code square
less the ID row and its mirror, less all four 8×8 corners), with C³ edges so that its pixel
samples keep that symmetry.
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
import numpy as np

from ..layout import FINDER_SIZE

_STEP_REACH = 1.13  # the septic step is 0 below t = −1.13 and 1 above +1.13
_SMALLEST_MODULE = 1.5  # px: periods below 3 px get status "period-range"
LAYOUTS = ("hp", "patch")


class MaskMargins(eqx.Module):
    """Margins (modules unless stated) of the estimator's masks of the periodic area.

    Attributes
    ----------
    border : excluded along the code border (the ID row and its mirror), frequency passes.
    blur : pixels (px) added to the border margins (the PSF spreads the ID row by a few px).
    id_row : extra margin on the ID-row side only, frequency passes.
    corner : excluded around the 8×8 finder corners, frequency passes.
    taper : width of the frequency passes' soft edges.
    symmetric_border, symmetric_corner, symmetric_taper : the same for the symmetric passes'
        mask (its border, with ``blur``, keeps the ID row and its mirror out).
    symmetric_corner_blur : pixels (px) added to the symmetric mask's corner margins (the PSF
        spreads the finders' edges into the mask's taper: without it, 2e-5 px std of the centre
        at 4 px periods and σ_PSF = 1 px; with 1 px, 4e-6 px).
    """

    border: float = eqx.field(static=True, default=1.0)
    blur: float = eqx.field(static=True, default=2.0)
    id_row: float = eqx.field(static=True, default=2.0)
    corner: float = eqx.field(static=True, default=1.0)
    taper: float = eqx.field(static=True, default=1.0)
    symmetric_border: float = eqx.field(static=True, default=1.5)
    symmetric_corner: float = eqx.field(static=True, default=0.0)
    symmetric_corner_blur: float = eqx.field(static=True, default=1.0)
    symmetric_taper: float = eqx.field(static=True, default=1.0)


class CodeMask(eqx.Module):
    """The static description of one code's masks.

    Attributes
    ----------
    n_modules : N.
    layout : "hp" (finders, ID row) or "patch" (a finder-less N×N dot patch: both masks are the
        whole square, 50 % on its edge, with no corner, ID or blur margin).
    side_border : border (modules) of the symmetric mask at the two sides that carry no ID
        ("patch": all four sides); negative reaches into the background.
    margins : :class:`MaskMargins`.
    """

    n_modules: int = eqx.field(static=True)
    layout: str = eqx.field(static=True, default="hp")
    side_border: float = eqx.field(static=True, default=0.0)
    margins: MaskMargins = eqx.field(static=True, default_factory=MaskMargins)


def smooth_step(t):
    """0 for t ≤ −½, 1 for t ≥ ½, C¹-smooth in between."""
    t = jnp.clip(t + 0.5, 0.0, 1.0)
    return t * t * (3 - 2 * t)


def septic_step(t):
    """C³ polynomial step, 10–90 % over |t| < ½ (that of a Gaussian-smoothed step), support
    |t| < 1.13: smooth enough that its pixel samples keep the continuous mask's symmetry (no
    aliasing of a sharp edge), and cheap to evaluate on a whole snapshot."""
    x = jnp.clip(t * (1 / 2.2584) + 0.5, 0.0, 1.0)
    x2 = x * x
    return x2 * x2 * (35 + x * (-84 + x * (70 - 20 * x)))


def _margins(mask: CodeMask, symmetric: bool):
    """The "hp" mask's margin factor and its taper, border, corner and side margins (modules)
    for one kind of pass."""
    # small codes (N < 33) are mostly finders: shrink the margins so some area is left
    shrink = min(1.0, max(0.25, (mask.n_modules - 17) / 16))
    m = mask.margins
    if symmetric:
        return shrink, m.symmetric_taper, m.symmetric_border, m.symmetric_corner, mask.side_border
    return shrink, m.taper, m.border, m.corner, m.border


def periodic_area_weight(u, v, mask: CodeMask, symmetric: bool = False, module_px=None):
    """Soft mask (0…1) of the periodic area at code-frame points (u, v) in module units.

    Frequency passes (``symmetric=False``): the code square less a border (and the ID row's
    extra margin) less the three finder corners (8×8 modules with their separators); the
    bottom-right corner holds plain dots and stays (it lengthens the lever arm for θ).
    Symmetric passes: the code square less the ID row and its mirror (the last row) and less
    all four corners; the sides carry no ID and need no border. ``module_px``: the module size
    (px), for the pixel margins ``blur`` and ``symmetric_corner_blur``. For N < 33 the margins
    and taper shrink (down to ¼ at N = 17) so that some area is left.

    ``layout == "patch"``: the whole N×N square in both kinds of pass, 50 % on its edge; the
    symmetric mask's 50 % edge lies −``side_border`` modules outside the square.
    """
    half = mask.n_modules / 2
    m = mask.margins
    if mask.layout == "patch":
        if symmetric:
            # a negative side border reaches into the background (all four sides: no ID)
            half, tw, step = half - mask.side_border, m.symmetric_taper, septic_step
        else:
            tw, step = m.taper, smooth_step
        inv_tw = 1 / tw
        return step((half - jnp.abs(u)) * inv_tw) * step((half - jnp.abs(v)) * inv_tw)
    shrink, taper, border, corner, side = _margins(mask, symmetric)
    blur = 0.0 if module_px is None else m.blur / module_px
    side_blur = 0.0 if symmetric else blur  # the blur of the ID row; the sides carry no ID
    tw = taper * shrink
    inv_tw = 1 / tw
    inner_v = half - (border + blur) * shrink - tw / 2
    inner_u = half - (side + side_blur) * shrink - tw / 2
    if symmetric and module_px is not None:
        corner = corner + m.symmetric_corner_blur / module_px
    corner_edge = jnp.maximum(half - (FINDER_SIZE + 1) - corner * shrink - tw / 2, 1.0)
    if symmetric:
        return _symmetric_weight(u, v, mask, inner_u, inner_v, corner_edge, inv_tw)
    step = smooth_step
    body = step((inner_u - jnp.abs(u)) * inv_tw) * step((inner_v - jnp.abs(v)) * inv_tw)
    if m.id_row:  # the ID row (v < 0) only: the slopes need no symmetry
        body = body * step((inner_v - m.id_row + v) * inv_tw)
    u_neg, u_pos = step((-u - corner_edge) * inv_tw), step((u - corner_edge) * inv_tw)
    v_neg, v_pos = step((-v - corner_edge) * inv_tw), step((v - corner_edge) * inv_tw)
    # corners: top-left = corner finder, top-right = right finder, bottom-left = bottom finder
    # (bottom-right = plain dots, kept)
    return body * (1 - (u_neg * v_neg + u_pos * v_neg + u_neg * v_pos))


def _symmetric_weight(u, v, mask: CodeMask, inner_u, inner_v, corner_edge, inv_tw):
    """The symmetric mask from its body edges (``inner_u``, ``inner_v``) and corner edge
    (modules): the body less the four corners, two septic steps per axis, or one per axis where
    the edges lie apart."""
    step = septic_step
    au, av = jnp.abs(u), jnp.abs(v)
    if edges_apart(mask):
        # each axis's body edge (near inner) and corner edge (near corner_edge) lie more than
        # two step supports apart: one step per axis, at the nearer edge, gives both (the other
        # is exactly 1 there) — the same values, at half the cost on the full-size mask
        def edges(a, inner):
            near = a < 0.5 * (inner + corner_edge)
            t = step(jnp.where(near, (a - corner_edge) * inv_tw, (inner - a) * inv_tw))
            return jnp.where(near, 1.0, t), jnp.where(near, t, 1.0)

        body_u, corner_u = edges(au, inner_u)
        body_v, corner_v = edges(av, inner_v)
        return body_u * body_v * (1 - corner_u * corner_v)
    body = step((inner_u - au) * inv_tw) * step((inner_v - av) * inv_tw)
    return body * (1 - step((au - corner_edge) * inv_tw) * step((av - corner_edge) * inv_tw))


def _symmetric_geometry(mask: CodeMask):
    """Static bounds on the symmetric mask ("hp" layout), in modules, over every module size:
    the half-extents (u, v) beyond which it is 0, the smallest corner edge reached by its
    corner cut, the taper tw and the smallest distance between an axis's body edge and its
    corner edge (the margins' pixel blurs only shrink the mask: left out of the extents)."""
    half = mask.n_modules / 2
    shrink, taper, border, corner, side = _margins(mask, True)
    tw = taper * shrink
    max_blur = mask.margins.blur / _SMALLEST_MODULE
    inner_u, inner_v = half - side * shrink - tw / 2, half - border * shrink - tw / 2
    corner_edge = max(half - (FINDER_SIZE + 1) - corner * shrink - tw / 2, 1.0)
    gap = min(inner_u, inner_v - max_blur * shrink) - corner_edge
    return inner_u, inner_v, corner_edge, tw, gap


def edges_apart(mask: CodeMask) -> bool:
    """Whether the symmetric mask's body and corner edges lie more than two step supports
    apart on each axis, at every module size (then one step per axis evaluates both)."""
    if mask.layout != "hp":
        return False
    *_, tw, gap = _symmetric_geometry(mask)
    return gap > 2 * _STEP_REACH * tw + 1e-6


def symmetric_reach(mask: CodeMask) -> float:
    """Largest distance (modules) from the code centre at which the symmetric mask is not 0,
    at any angle and module size."""
    if mask.layout == "patch":
        extent = mask.n_modules / 2 - mask.side_border + _STEP_REACH * mask.margins.symmetric_taper
        return float(np.hypot(extent, extent))
    inner_u, inner_v, corner_edge, tw, _ = _symmetric_geometry(mask)
    eu, ev = inner_u + _STEP_REACH * tw, inner_v + _STEP_REACH * tw
    cut = corner_edge + _STEP_REACH * tw  # the mask is 0 where both |u| and |v| exceed it
    return float(max(np.hypot(eu, min(cut, ev)), np.hypot(min(cut, eu), ev)))


def disc_weight(x, y, cx, cy, radius, width):
    """Soft disc (0…1) of ``radius`` px about (cx, cy), 50 % at the radius, edge ``width`` px."""
    r = jnp.sqrt((x - cx) ** 2 + (y - cy) ** 2)
    return smooth_step((radius - r) * (1 / width))


def mask_at(mask: CodeMask, cx, cy, theta, period, x, y, disc_radius, symmetric=False,
            disc=True):
    """A code's mask placed at centre (cx, cy) px, angle θ (rad) and period (px), at pixel
    points (x, y) px; ``disc``: times the snapshot's disc of ``disc_radius`` px."""
    m_px = period / 2
    c, sn = jnp.cos(theta), jnp.sin(theta)
    c, sn = c / m_px, sn / m_px
    u = c * (x - cx) + sn * (y - cy)
    v = -sn * (x - cx) + c * (y - cy)
    weight = periodic_area_weight(u, v, mask, symmetric, m_px)
    if not disc:
        return weight
    return weight * disc_weight(x, y, cx, cy, disc_radius - m_px, m_px)


def tukey_window(s: int) -> np.ndarray:
    """Radial Tukey window on S×S px: flat core, cosine taper over the outer eighth of the
    radius (keeps the lever arm for the angle)."""
    i = np.arange(s)
    r = np.hypot(i[None, :] - (s - 1) / 2, i[:, None] - (s - 1) / 2) / (s / 2)
    return np.where(r < 0.875, 1.0, np.cos(np.clip((r - 0.875) / 0.125, 0, 1) * np.pi / 2) ** 2)
