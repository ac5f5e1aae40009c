"""The summary of a tracking table: per-code std of the pose and relative pose, problem frames."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence

import numpy as np

__all__ = ["MarkerStats", "TrackingSummary", "summarize"]


@dataclasses.dataclass
class MarkerStats:
    """Per-marker figures over a run: ok frames, mean and std of the pose and relative pose."""

    id: int
    n_ok: int
    n_rows: int
    mean: dict[str, float]
    std: dict[str, float]
    redetections: int


@dataclasses.dataclass
class TrackingSummary:
    """Figures of a tracking results file (:func:`summarize`)."""

    n_frames: int
    n_rows: int
    reference: int | None
    markers: list[MarkerStats]
    problems: dict[int, list[str]]  # frame → statuses other than ok

    def text(self) -> str:
        """A short human-readable table."""
        lines = [f"{self.n_frames} frames, {self.n_rows} rows"
                 + (f"; relative poses in the axes of code {self.reference}"
                    if self.reference is not None else "")]
        head = (f"  {'id':>4} {'ok frames':>10} {'mean x (px)':>13} {'mean y (px)':>13} "
                f"{'std x (px)':>11} {'std y (px)':>11} {'std θ (rad)':>12} "
                f"{'std rel u':>10} {'std rel v':>10} {'std rel θ':>10}")
        lines.append(head)

        def f(d, k, fmt):
            v = d.get(k)
            width = int(fmt.split(".")[0])
            return format(v, fmt) if v is not None and math.isfinite(v) else "-".rjust(width)

        for m in self.markers:
            lines.append(
                f"  {m.id:>4} {m.n_ok:>4}/{m.n_rows:<5} {f(m.mean, 'x', '13.4f')} "
                f"{f(m.mean, 'y', '13.4f')} {f(m.std, 'x', '11.3e')} {f(m.std, 'y', '11.3e')} "
                f"{f(m.std, 'theta', '12.3e')} {f(m.std, 'rel_u', '10.3e')} "
                f"{f(m.std, 'rel_v', '10.3e')} {f(m.std, 'rel_theta', '10.3e')}")
        lines.append("  (std over the run; rel u, v in µm (the unit of --period), θ in rad; "
                     f"{sum(m.redetections for m in self.markers)} re-detection(s))")
        if self.problems:
            shown = list(self.problems.items())[:8]
            text = ", ".join(f"{k} ({'/'.join(v)})" for k, v in shown)
            more = f", … {len(self.problems) - len(shown)} more" if len(self.problems) > 8 else ""
            lines.append(f"  frames with problems: {len(self.problems)}: {text}{more}")
        else:
            lines.append("  frames with problems: none")
        return "\n".join(lines)


def summarize(rows: Sequence[dict]) -> TrackingSummary:
    """Per-marker std of x, y, θ and of the relative pose over the ok rows, and the frames
    with a status other than ok (see :data:`COLUMNS`)."""
    frames = sorted({r["frame"] for r in rows})
    problems: dict[int, list[str]] = {}
    for r in rows:
        if r["status"] != "ok":
            statuses = problems.setdefault(r["frame"], [])
            label = r["status"] if r.get("id") is None else f"{r['id']}:{r['status']}"
            if label not in statuses:
                statuses.append(label)
    ids = sorted({r["id"] for r in rows if r.get("id") is not None})
    refs = {r["ref_id"] for r in rows if r.get("ref_id") is not None}
    markers = []
    for i in ids:
        mine = [r for r in rows if r.get("id") == i]
        good = [r for r in mine if r["status"] == "ok"]
        mean, std = {}, {}
        for k in ("x", "y", "theta", "pixel_size", "rel_u", "rel_v", "rel_theta"):
            v = np.array([r[k] for r in good if r.get(k) is not None], float)
            if v.size:
                mean[k] = float(np.mean(v))
                std[k] = float(np.std(v, ddof=1)) if v.size > 1 else math.nan
        redet = sum(1 for r in mine if r.get("detected") == 1) - (1 if mine else 0)
        markers.append(MarkerStats(i, len(good), len(mine), mean, std, max(redet, 0)))
    return TrackingSummary(len(frames), len(rows), min(refs) if refs else None, markers,
                           problems)
