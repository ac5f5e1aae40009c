"""Object stiffness from the near-linear phase of a compression (force vs object displacement).

André et al. (IEEE T-ASE 2022) read a fibre's transverse stiffness from the slope of the
near-linear compression phase of F(δm), after the free motion and the nonlinear rigid-body
(rolling/sliding) phase. :func:`identify_stiffness` finds that phase robustly and fits it.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float, Int

from ._checks import as_float_array, check_1d_pair


class IdentifyStatus(eqx.Enumeration):
    """Outcome of :func:`identify_stiffness`; ``status_code`` is the index of the item."""

    ok = "ok"
    no_segment = "no near-linear segment of min_points samples after contact"


IDENTIFY_STATUS = tuple(IdentifyStatus[item] for item in IdentifyStatus._name_to_item.values())
"""Messages of :class:`IdentifyStatus`, indexed by ``status_code``."""


class StiffnessFit(eqx.Module):
    """Result of :func:`identify_stiffness` (SI units).

    Attributes
    ----------
    k, k_se : slope dF/dδm (N/m) of the near-linear phase and its standard error (ordinary
        least squares on the segment, residual-based).
    intercept : force (N) of the line at δm = 0.
    start, stop : the segment is samples ``start … stop − 1``.
    dm_mean : mean δm (m) over the segment: the point where a curved law's tangent equals the
        fitted slope (exact for a locally quadratic law).
    nonlinearity : noise-corrected rms deviation from the line over the force span.
    noise : the force-residual noise estimate (N) used for the correction.
    status_code : 0 ok, 1 no segment (see ``IDENTIFY_STATUS``); ``.status``, ``.ok``.
    """

    k: Float[Array, "*batch"]
    k_se: Float[Array, "*batch"]
    intercept: Float[Array, "*batch"]
    start: Int[Array, "*batch"]
    stop: Int[Array, "*batch"]
    dm_mean: Float[Array, "*batch"]
    nonlinearity: Float[Array, "*batch"]
    noise: Float[Array, "*batch"]
    status_code: Int[Array, "*batch"]

    @property
    def ok(self):
        return self.status_code == 0

    @property
    def status(self) -> str | np.ndarray:
        c = np.asarray(self.status_code)
        if c.ndim == 0:
            return IDENTIFY_STATUS[int(c)]
        return np.vectorize(lambda i: IDENTIFY_STATUS[int(i)], otypes=[object])(c)


def _rev_cumsum(a: Array) -> Array:
    return jnp.cumsum(a[::-1])[::-1]


def identify_stiffness(
    displacement: Float[ArrayLike, " _T"],
    force: Float[ArrayLike, " _T"],
    start: Int[ArrayLike, ""] | int = 0,
    *,
    tol: float = 0.005,
    min_points: int = 20,
    significance: float = 3.0,
) -> StiffnessFit:
    """Slope of the near-linear final phase of a compression, F = intercept + k·δm.

    Parameters
    ----------
    displacement : (T,) object displacement δm (m), e.g. ``measure(...).dm``.
    force : (T,) force (N), e.g. ``measure(...).force``; loading, in time order.
    start : first sample to consider (the contact index).
    tol : nonlinearity allowed in the segment (fraction of its force span).
    min_points : shortest acceptable segment.
    significance : a candidate violates only if its residual variance also exceeds the noise
        variance by more than ``significance`` standard errors (χ² approximation, √(2/dof)),
        so short, noise-dominated segments are not cut.

    Segmentation rule: for every candidate first sample j the line fitted to samples j … T−1
    has rms residual r_j and force span S_j; its nonlinearity is ``√max(r_j² − σ², 0)/S_j``
    with σ the residual noise (robust: 1.4826·MAD of the second differences of F − k_end·δm
    over the contact samples, /√6; k_end the slope of the last ``min_points`` samples). The
    segment is the *longest* final one that passes (nonlinearity ≤ ``tol``, or an excess over
    the noise that is not significant): the nonlinearity grows systematically as the segment
    reaches into the curved rigid-body phase, while a noisy short candidate near the end
    cannot cut the segment. Assumes a loading record (no unloading at its end).
    jit/vmap-able.
    """
    x = as_float_array(displacement, "displacement")
    y = as_float_array(force, "force")
    dtype = jnp.result_type(x, y)
    x, y = x.astype(dtype), y.astype(dtype)
    check_1d_pair(x, y, ("displacement", "force"), min_points=min_points)
    return _identify_core(x, y, jnp.asarray(start), float(tol), int(min_points),
                          float(significance))


@eqx.filter_jit
def _identify_core(x, y, start, tol, min_points, significance):
    T = x.shape[0]
    start = jnp.clip(start, 0, T)
    i = jnp.arange(T)
    inside = i >= start
    # centre for conditioning (means over the contact samples)
    n_in = jnp.maximum(jnp.sum(inside), 1)
    xc = x - jnp.sum(jnp.where(inside, x, 0.0)) / n_in
    yc = y - jnp.sum(jnp.where(inside, y, 0.0)) / n_in
    n = _rev_cumsum(jnp.ones_like(xc))
    sx, sy = _rev_cumsum(xc), _rev_cumsum(yc)
    sxx = _rev_cumsum(xc * xc) - sx**2 / n
    sxy = _rev_cumsum(xc * yc) - sx * sy / n
    syy = _rev_cumsum(yc * yc) - sy**2 / n
    safe_sxx = jnp.where(sxx > 0, sxx, 1.0)
    slope = sxy / safe_sxx
    sse = jnp.maximum(syy - sxy * slope, 0.0)
    dof = jnp.maximum(n - 2, 1.0)
    span = jax.lax.cummax(y, reverse=True) - jax.lax.cummin(y, reverse=True)

    # residual noise from second differences over the second half of the contact samples
    k_end = slope[T - min_points]
    r = y - k_end * x
    d2 = r[2:] - 2 * r[1:-1] + r[:-2]
    tail = i[1:-1] >= start + 1
    d2m = jnp.where(tail, d2, jnp.nan)
    med = jnp.nanmedian(d2m)
    noise = 1.4826 * jnp.nanmedian(jnp.abs(d2m - med)) / jnp.sqrt(6.0)
    noise = jnp.where(jnp.isfinite(noise), noise, 0.0)

    rms2 = sse / dof
    nonlin = jnp.sqrt(jnp.maximum(rms2 - noise**2, 0.0)) / jnp.where(span > 0, span, 1.0)
    candidate = inside & (i <= T - min_points)
    # a violation must also be significant: residual variance above the noise by > z·√(2/dof)
    excess = rms2 > noise**2 * (1 + significance * jnp.sqrt(2 / dof))
    violated = candidate & (nonlin > tol) & excess
    accepted = candidate & ~violated
    ok = jnp.any(accepted)
    j = jnp.where(ok, jnp.argmax(accepted), T - min_points)
    jj = jnp.clip(j, 0, T - 1)
    k = slope[jj]
    k_se = jnp.sqrt(rms2[jj] / safe_sxx[jj])
    xm = sx[jj] / n[jj]
    ym = sy[jj] / n[jj]
    x_shift = jnp.sum(jnp.where(inside, x, 0.0)) / n_in
    y_shift = jnp.sum(jnp.where(inside, y, 0.0)) / n_in
    intercept = (ym + y_shift) - k * (xm + x_shift)
    return StiffnessFit(
        k=k,
        k_se=k_se,
        intercept=intercept,
        start=jj.astype(jnp.int32),
        stop=jnp.asarray(T, jnp.int32),
        dm_mean=xm + x_shift,
        nonlinearity=nonlin[jj],
        noise=noise,
        status_code=IdentifyStatus.where(ok, IdentifyStatus.ok,
                                         IdentifyStatus.no_segment)._value.astype(jnp.int32),
    )
