"""The refinement's outcomes: the status of a fit, the rules that set it, and the batch result."""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, Int

from .._pose import Pose
from .._status import status_names
from ._refine_config import MAX_MOVE, Config
from ._refine_solver import FAILED, MAX_STEPS


class RefineStatus(eqx.Enumeration):
    """Outcome of one marker's refinement; ``REFINE_STATUS[i]`` is the name of code ``i``."""

    converged = "the fit met its tolerances"
    max_steps = "the step limit was reached; the last iterate is kept"
    non_finite = "non-finite parameters or fewer than half of the pixels usable; start kept"
    moved_too_far = "a corner of the code moved more than 1 px from the start; start kept"
    border = "the code is not fully inside the image; not fitted"
    failed = "the solver failed; start kept"
    overlap = "another marker covers half of the code; not fitted"
    not_moved = "the fit never left the start (no usable information); start kept"
    noise_dominated = "the pose's standard error exceeds 0.25 px: the noise dominates; start kept"
    model_mismatch = "reduced χ² above 2: the model does not fit the image; start kept"
    saturated = "more than 1 % of the code's pixels on a full-scale plateau; start kept"


REFINE_STATUS = tuple(name.replace("_", "-") for name in RefineStatus._name_to_item)
"""Names of the refinement statuses (``quality["refine_status"]``), indexed by code."""

KEPT = ("converged", "max-steps")
"""Statuses whose fitted parameters are returned; the others keep the start."""

NOISE_LIMIT = 0.25
"""px: a fit whose x or y standard error exceeds this is "noise-dominated"."""

CHI2_MAX = 2.0
"""A reduced χ² above this (with a noise model) is "model-mismatch": the model leaves structure
in the residuals (wrong N, illumination, unmodelled saturation). A χ² below 1 only says that
the camera's noise is overstated: the pose is unaffected, its standard errors are too large by
1/√χ²."""


def fit_status(result, finite, moved, still, sd, chi2, noiseless, saturated, cfg: Config):
    """The :class:`RefineStatus` of a fit (the first that applies, most serious first)."""
    S = RefineStatus
    status = S.where(result == MAX_STEPS, S.max_steps, S.converged)
    mismatch = ~noiseless & (chi2 > CHI2_MAX)
    status = S.where(mismatch, S.model_mismatch, status)
    status = S.where(still, S.not_moved, status)
    if cfg.std:
        status = S.where(jnp.maximum(sd[0], sd[1]) > NOISE_LIMIT, S.noise_dominated, status)
    status = S.where(saturated, S.saturated, status)
    status = S.where(result == FAILED, S.failed, status)
    status = S.where(moved > MAX_MOVE, S.moved_too_far, status)
    return S.where(finite, status, S.non_finite)


class RefineResult(eqx.Module):
    """Result of :func:`refine_batch`, batch axes first.

    Attributes
    ----------
    pose : refined pose (px, rad; θ wrapped to (−π, π]); the start where the fit is rejected.
    pixel_size : refined pixel size (physical units per px).
    background, contrast : fitted levels (DN). psf_sigma : fitted (or fixed) PSF σ (px).
    status : int, index into :data:`REFINE_STATUS` (:class:`RefineStatus`; 0 "converged",
        1 "max-steps": both keep the fit; the others keep the start); ``.status_name`` reads it.
    steps : model evaluations of the fit's steps. chi2 : reduced χ² (the residual variance in
        DN² for a noiseless camera). moved : largest corner displacement from the start (px).
    std : Gauss–Newton standard errors of (x px, y px, θ rad, pixel size), (*batch, 4).
    saturated : fraction of the code's dot-coloured pixels on a full-scale plateau (0 when the
        full scale is unknown: a camera without ``bits``).
    """

    pose: Pose
    pixel_size: Float[Array, "*batch"]
    background: Float[Array, "*batch"]
    contrast: Float[Array, "*batch"]
    psf_sigma: Float[Array, "*batch"]
    status: Int[Array, "*batch"]
    steps: Int[Array, "*batch"]
    chi2: Float[Array, "*batch"]
    moved: Float[Array, "*batch"]
    std: Float[Array, "*batch 4"]
    saturated: Float[Array, "*batch"]

    @property
    def ok(self):
        """True where the fit is kept ("converged" or "max-steps")."""
        return self.status <= RefineStatus.max_steps._value

    @property
    def status_name(self) -> str | np.ndarray:
        """The status name(s) of :data:`REFINE_STATUS` (an array of names for a batch)."""
        return status_names(self.status, REFINE_STATUS)

    def __repr__(self) -> str:
        if isinstance(self.status, jax.core.Tracer):
            return "RefineResult(traced)"
        names = self.status_name
        status = names if isinstance(names, str) else list(names)
        std = np.asarray(self.std, dtype=np.float64)
        return (f"RefineResult(status={status}, pose={self.pose!r}, "
                f"pixel_size={_fmt(self.pixel_size)} units/px, std_x={_fmt(std[..., 0])} px, "
                f"std_y={_fmt(std[..., 1])} px, std_theta={_fmt(std[..., 2])} rad, "
                f"chi2={_fmt(self.chi2)}, steps={np.asarray(self.steps).tolist()}, "
                f"moved={_fmt(self.moved)} px)")


def _fmt(value) -> str:
    v = np.asarray(value, dtype=np.float64)
    if v.ndim == 0:
        return f"{v.item():.6g}"
    return np.array2string(v, precision=6, threshold=8, separator=", ")
