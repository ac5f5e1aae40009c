"""Aggregation of several calibration fits (runs, sensors): mean ± std, host side."""

from __future__ import annotations

from typing import Any, NamedTuple

import numpy as np
from jaxtyping import ArrayLike

from ._calibrate import CalibrationResult, ThicknessResult, _FitStatus


class Summary(NamedTuple):
    """mean ± std (ddof = 1) of n values; ``sem`` = std/√n."""

    mean: float
    std: float
    n: int
    sem: float

    def __str__(self) -> str:
        return f"{self.mean:.6g} ± {self.std:.2g} (n = {self.n})"


class Aggregate(NamedTuple):
    """:func:`aggregate` output: over all values, per group, and over the group means."""

    overall: Summary
    groups: dict[Any, Summary]
    between: Summary | None
    n_excluded: int


def _summary(v: np.ndarray, ddof: int) -> Summary:
    n = int(v.size)
    mean = float(np.mean(v)) if n else float("nan")
    std = float(np.std(v, ddof=ddof)) if n > ddof else float("nan")
    return Summary(mean, std, n, std / np.sqrt(n) if n else float("nan"))


def aggregate(
    values: CalibrationResult | ThicknessResult | ArrayLike | list | tuple,
    groups: ArrayLike | list | tuple | None = None,
    *,
    ddof: int = 1,
) -> Aggregate:
    """Mean ± std of several fits (runs, sensors), e.g. André et al.'s ``k = 667 ± 1 N/m``.

    ``values``: a batched :class:`CalibrationResult`/:class:`ThicknessResult` (its ``.k``;
    fits whose status is not ok are excluded and counted) or an array. ``groups``: a label per
    value (e.g. the sensor index), same shape; gives per-group summaries and the summary of the
    group means (``between``: the sensor-to-sensor spread).
    """
    if isinstance(values, _FitStatus):
        v = np.asarray(values.k, dtype=float).ravel()
        keep = np.asarray(values.ok).ravel() & np.isfinite(v)
    else:
        v = np.asarray(values, dtype=float).ravel()
        keep = np.isfinite(v)
    g = None
    if groups is not None:
        g = np.asarray(groups).ravel()
        if g.shape != v.shape:
            raise ValueError(f"groups has {g.size} labels for {v.size} values")
    overall = _summary(v[keep], ddof)
    per: dict[Any, Summary] = {}
    between = None
    if g is not None:
        for label in np.unique(g):
            sel = (g == label) & keep
            per[label.item() if hasattr(label, "item") else label] = _summary(v[sel], ddof)
        means = np.array([s.mean for s in per.values() if s.n > 0])
        between = _summary(means, ddof)
    return Aggregate(overall, per, between, int(np.sum(~keep)))
