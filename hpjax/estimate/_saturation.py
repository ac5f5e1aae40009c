"""Saturation checks: pixels at the sensor's full scale inside a code's footprint.

A clipped code is measured with a bias that neither its status nor its residuals reveal (the
dots' flat tops move the phase and the fitted levels), so :func:`hpjax.detect` and
:func:`hpjax.refine` report the fraction of a code's pixels on a full-scale plateau (at full
scale, and so is a 4-neighbour: isolated noise peaks clipped at full scale do not count) and
mark a code above :data:`SATURATED_FRACTION` as "saturated".
"""

from __future__ import annotations

import dataclasses
import math

import jax.numpy as jnp
import numpy as np

from ._marker import STATUS_OK, Marker

SATURATED_FRACTION = 0.01
"""A code with more than this fraction of its footprint's pixels at full scale is saturated."""

FULL_SCALES = tuple(float(2**b - 1) for b in (8, 10, 12, 14, 16))
"""Full scales (DN) recognised in integer-valued images of unknown bit depth."""


def full_scale_level(image) -> float | None:
    """The full scale (DN) an image was clipped at, when it can be told: its maximum if that is
    2**b − 1 for b in 8, 10, 12, 14, 16 (an integer image of that depth), else None."""
    img = np.asarray(image)
    if img.size == 0:
        return None
    top = float(np.max(img))  # one pass; the finite pixels are gathered only when needed
    if not math.isfinite(top):
        finite = img[np.isfinite(img)]
        if finite.size == 0:
            return None
        top = float(np.max(finite))
    return top if top in FULL_SCALES else None


def footprint(shape, marker: Marker, margin_px: float = 0.0) -> tuple[slice, slice, np.ndarray]:
    """The image window around ``marker`` and the mask of its pixels within ``margin_px`` of
    the code's N·λ/2 square, as (row slice, column slice, bool mask)."""
    s = float(marker.pixel_size)
    x, y = float(np.asarray(marker.pose.x)), float(np.asarray(marker.pose.y))
    th = float(np.asarray(marker.pose.theta))
    half_px = marker.n_modules * marker.period / 4 / s + margin_px
    reach = half_px * math.sqrt(2) + 1
    r0, r1 = max(int(y - reach), 0), min(int(y + reach) + 2, shape[0])
    c0, c1 = max(int(x - reach), 0), min(int(x + reach) + 2, shape[1])
    if r1 <= r0 or c1 <= c0:
        return slice(0, 0), slice(0, 0), np.zeros((0, 0), bool)
    dx = np.arange(c0, c1, dtype=float)[None, :] - x  # broadcast: no (rows, cols) grids
    dy = np.arange(r0, r1, dtype=float)[:, None] - y
    u = np.cos(th) * dx + np.sin(th) * dy
    v = -np.sin(th) * dx + np.cos(th) * dy
    return slice(r0, r1), slice(c0, c1), (np.abs(u) <= half_px) & (np.abs(v) <= half_px)


def plateau(at_top):
    """Pixels of ``at_top`` (2-D bool, or a JAX array) with a 4-neighbour also in it."""
    xp = np if isinstance(at_top, np.ndarray) else jnp
    pad = xp.pad(at_top, 1)
    return at_top & (pad[1:-1, 2:] | pad[1:-1, :-2] | pad[2:, 1:-1] | pad[:-2, 1:-1])


def saturated_fraction(image, marker: Marker, level: float | None,
                       image_level=full_scale_level) -> float:
    """Fraction of ``marker``'s footprint pixels on a plateau at ≥ ``level`` − ½ DN.

    ``level`` None: the image's :func:`full_scale_level`, found only where the footprint
    could reach one (its brightest pixel within ½ DN below a full scale of
    :data:`FULL_SCALES`, or not finite), by ``image_level(image)``; 0 when no full scale can
    be told.
    """
    rows, cols, mask = footprint(np.shape(image), marker)
    if not mask.any():
        return 0.0
    window = np.asarray(image)[rows, cols]
    if level is None:
        top = float(np.max(window[mask]))
        # the image's maximum G ≥ top: a pixel here is within ½ DN of G only if G lies in
        # [top, top + ½], so a full scale outside that range cannot clip this code
        if math.isfinite(top) and not any(top <= f <= top + 0.5 for f in FULL_SCALES):
            return 0.0
        level = image_level(image)
        if level is None:
            return 0.0
    return float(np.mean(plateau(window >= level - 0.5)[mask]))


def flag_saturated(image, markers: list[Marker], level: float | None = None) -> list[Marker]:
    """Markers with ``quality["saturated_fraction"]`` set and status "saturated" where more
    than :data:`SATURATED_FRACTION` of the footprint is at full scale (measured markers only:
    "ok" or "id-uncertain"; clipping is then the first thing wrong).

    ``level`` : the full scale (DN); None: :func:`full_scale_level` of the image, looked for
    only where a code's own pixels reach a full scale (the fraction is 0 when it cannot be
    told).
    """
    level = None if level is None else float(level)
    known: list[float | None] = []

    def image_level(img):  # one pass over the image at most, for all markers
        if not known:
            known.append(full_scale_level(img))
        return known[0]

    out = []
    for mk in markers:
        if mk.status not in (STATUS_OK, "id-uncertain"):  # no measured pose to judge
            out.append(mk)
            continue
        frac = saturated_fraction(image, mk, level, image_level)
        quality = dict(mk.quality, saturated_fraction=frac)
        status = "saturated" if frac > SATURATED_FRACTION else mk.status
        out.append(dataclasses.replace(mk, status=status, quality=quality))
    return out
