"""Baselines for comparison with the phase method (André et al. 2022, Fig. 5).

- :func:`finder_centre`: the code centre from the three finder positions, each located by its
  thresholded (edge-defined) region, as a corner-based detector would.
- :func:`centroid_centre`: the intensity-weighted centroid of the code area, corrected by the
  layout's own centroid offset so that it estimates the code centre.
"""

from __future__ import annotations

import math

import numpy as np

from .._pose import Pose
from ..layout import HPCode
from ._finders import find_finders, group_triples
from ._gray import as_gray_image


def finder_centre(image, *, n_modules: int | None = None, polarity: str | None = None) -> list:
    """Poses (px, rad) of the codes in ``image`` from their finder triples alone."""
    img = as_gray_image(image)
    triples = group_triples(find_finders(img, polarity=polarity), n_modules=n_modules)
    return [Pose(t.x, t.y, t.theta) for t in triples]


def layout_centroid(code: HPCode) -> tuple[float, float]:
    """(u, v) centroid of the dot-coloured area of a code (physical units)."""
    u, v = code.module_centres()
    m = code.modules
    return float(u[m].mean()), float(v[m].mean())


def centroid_centre(image, pose: Pose, code: HPCode, pixel_size: float,
                    polarity: str = "bright", margin_modules: float = 1.5) -> Pose:
    """Code centre (px) from the background-subtracted intensity centroid of the code square.

    The square (side N modules + ``margin_modules`` on each side) is placed at ``pose``; the
    background level is the median of the pixels outside it within twice its size.
    """
    img = as_gray_image(image)
    module_px = code.module_size / pixel_size
    half = (code.n_modules / 2 + margin_modules) * module_px
    rows, cols = img.shape
    x0, x1 = max(int(pose.x - 2 * half), 0), min(int(pose.x + 2 * half) + 1, cols)
    y0, y1 = max(int(pose.y - 2 * half), 0), min(int(pose.y + 2 * half) + 1, rows)
    patch = img[y0:y1, x0:x1]
    yy, xx = np.mgrid[y0:y1, x0:x1].astype(float)
    c, s = math.cos(float(pose.theta)), math.sin(float(pose.theta))
    u = c * (xx - float(pose.x)) + s * (yy - float(pose.y))
    v = -s * (xx - float(pose.x)) + c * (yy - float(pose.y))
    inside = (np.abs(u) <= half) & (np.abs(v) <= half)
    background = np.median(patch[~inside]) if (~inside).any() else 0.0
    w = (patch - background) * inside
    if polarity == "dark":
        w = -w
    w = np.clip(w, 0, None)
    total = w.sum()
    if total <= 0:
        return Pose(float("nan"), float("nan"), float(pose.theta))
    cx, cy = (w * xx).sum() / total, (w * yy).sum() / total
    du, dv = layout_centroid(code)
    du, dv = du / pixel_size, dv / pixel_size
    return Pose(cx - (c * du - s * dv), cy - (s * du + c * dv), float(pose.theta))
