"""Figures for notebooks and the ``hpjax`` command: markers over an image, poses of a track.

Both functions return a :class:`matplotlib.figure.Figure` (no pyplot state: safe in scripts,
shown inline by Jupyter); save it with ``fig.savefig(path)``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

__all__ = ["overlay", "track_rows"]

_OK = "ok"


def _figure(width_in, height_in, dpi, **kwargs):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width_in, height_in), dpi=dpi, **kwargs)
    FigureCanvasAgg(fig)
    return fig


def _display_range(image: np.ndarray) -> tuple[float, float]:
    finite = image[np.isfinite(image)]
    lo, hi = np.percentile(finite, (0.5, 99.5)) if finite.size else (0.0, 1.0)
    return float(lo), float(hi if hi > lo else lo + 1)


def overlay(image, markers: Sequence, *, title: str | None = None, max_side: int | None = None,
            dpi=100.0, values: bool = True):
    """The image with each marker's centre, code axes (u red, v green), outline, ID and status.

    Parameters
    ----------
    image : 2-D gray image (any dtype; shown from its 0.5 to 99.5 percentile) or H×W×3/4 RGB.
    markers : :class:`hpjax.Marker` s (from :func:`hpjax.detect` or :func:`hpjax.refine`); the
        outline is :attr:`Marker.corners`, cyan when the status is ``ok``, orange otherwise.
    title : text in the top-left corner.
    max_side : None: the figure has one pixel per image pixel at ``dpi`` (sub-pixel positions
        can be checked by zooming); else the longer side is scaled down to ``max_side`` px (a
        preview).
    dpi : dots per inch of the figure (sets the text size relative to the image).
    values : print the measured (x, y) in px under the ID of an ``ok`` marker.

    Returns
    -------
    A Figure of ``cols × rows`` px (times the preview scale) at ``dpi``.
    """
    img = np.asarray(image)
    if img.ndim not in (2, 3):
        raise ValueError(f"overlay needs an H×W or H×W×3/4 image, got shape {img.shape}")
    rows, cols = img.shape[:2]
    scale = 1.0 if max_side is None else min(1.0, max_side / max(rows, cols))
    fig = _figure(cols * scale / dpi, rows * scale / dpi, dpi)
    ax = fig.add_axes((0, 0, 1, 1))
    if img.ndim == 2:
        lo, hi = _display_range(img.astype(np.float64))
        ax.imshow(img, cmap="gray", vmin=lo, vmax=hi, interpolation="nearest")
    else:
        ax.imshow(img, interpolation="nearest")
    for m in markers:
        _draw_marker(ax, m, values)
    if title:
        ax.text(4, 4, title, color="white", fontsize=9, ha="left", va="top",
                bbox=dict(facecolor="black", alpha=0.6, edgecolor="none", pad=2))
    ax.set_xlim(-0.5, cols - 0.5)
    ax.set_ylim(rows - 0.5, -0.5)
    ax.set_axis_off()
    return fig


def _draw_marker(ax, m, values: bool) -> None:
    x, y, th = float(m.pose.x), float(m.pose.y), float(m.pose.theta)
    if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(th)):
        return
    module = m.period / m.pixel_size / 2  # px per module
    c, s = math.cos(th), math.sin(th)
    arm = 8 * module
    ok = m.status == _OK
    outline = m.outline
    ax.plot(outline[:, 0], outline[:, 1], "-", color="cyan" if ok else "orange", lw=1.0)
    ax.annotate("", xy=(x + c * arm, y + s * arm), xytext=(x, y),
                arrowprops=dict(arrowstyle="-|>", color="red", lw=2))
    ax.annotate("", xy=(x - s * arm, y + c * arm), xytext=(x, y),
                arrowprops=dict(arrowstyle="-|>", color="lime", lw=2))
    ax.plot([x], [y], "+", color="yellow", ms=12, mew=2)
    label = f"ID {m.id}  {m.status}" + (f"\n({x:.3f}, {y:.3f}) px" if ok and values else "")
    ax.text(x, float(outline[:, 1].min()) - 0.5 * module, label, color="yellow", fontsize=9,
            ha="center", va="bottom",
            bbox=dict(facecolor="black", alpha=0.6, edgecolor="none", pad=2))


_PANELS = (("x", "Δx (px) from the first frame"), ("y", "Δy (px) from the first frame"),
           ("theta", "Δθ (rad) from the first frame"), ("rel_u", "rel u ({unit})"),
           ("rel_v", "rel v ({unit})"), ("rel_theta", "rel θ (rad)"))


def track_rows(rows: Sequence[dict], *, title: str = "", unit: str = "µm"):
    """x, y (px), θ (rad) of every marker of a tracking table (as the change from its first
    measured value, given in the legend) and its pose relative to the reference code (``unit``,
    the unit of the period, and rad) versus frame; frames with problems are marked by red ticks
    along the bottom.

    ``rows``: dicts with the columns of ``hpjax track``'s table (frame, id, status, x, y,
    theta, ref_id, rel_u, rel_v, rel_theta; empty cells None).
    """
    fig = _figure(13, 7, 100, layout="constrained")
    axes = fig.subplots(2, 3, sharex=True)
    ids = sorted({r["id"] for r in rows if r.get("id") is not None})
    bad = sorted({r["frame"] for r in rows if r["status"] != _OK})
    for k, (ax, (key, label)) in enumerate(zip(axes.ravel(), _PANELS, strict=True)):
        for i in ids:
            pts = [(r["frame"], r[key]) for r in rows
                   if r.get("id") == i and r["status"] == _OK and r.get(key) is not None]
            if not pts:
                continue
            f, v = np.array(pts, float).T
            if k < 3:  # pose panels: motion from the first measured value, given in the legend
                symbol, u = {"x": ("x", "px"), "y": ("y", "px"), "theta": ("θ", "rad")}[key]
                name = f"ID {i} ({symbol}₀ = {v[0]:.4f} {u})"
                v = v - v[0]
            else:
                ref = next(r["ref_id"] for r in rows if r.get("id") == i and r.get(key) is not None)
                name = f"ID {i} in the axes of ID {ref}"
            ax.plot(f, v, ".-", ms=3, lw=0.8, label=name)
        if bad:
            ax.plot(bad, np.zeros(len(bad)), "|", color="red", ms=10,
                    transform=ax.get_xaxis_transform(), label="problem frame")
        ax.set_ylabel(label.format(unit=unit))
        ax.grid(alpha=0.3)
        ax.ticklabel_format(axis="y", useOffset=False)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=7, loc="best")
    for ax in axes[1]:
        ax.set_xlabel("frame")
    fig.suptitle(title or "hpjax track", fontsize=11)
    return fig
