"""The fine phase estimator's result and its status vocabulary."""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, Int

from .._pose import Pose
from .._status import status_index, status_names


class EstimateStatus(eqx.Enumeration):
    """Status of one fine estimate (the first failing check, in this order of priority:
    polarity, finiteness, period range, peak power, fit residual)."""

    ok = "ok"
    weak_signal = "weak-signal"
    fit_residual = "fit-residual"
    non_finite = "non-finite"
    period_range = "period-range"
    bad_polarity = "bad-polarity"


def status_code(item) -> Int[Array, ""]:
    """The int32 code of an :class:`EstimateStatus` item (its index in the enumeration)."""
    return jnp.asarray(item._value, jnp.int32)  # traced inside jit: no int()


_ITEMS = (EstimateStatus.ok, EstimateStatus.weak_signal, EstimateStatus.fit_residual,
          EstimateStatus.non_finite, EstimateStatus.period_range, EstimateStatus.bad_polarity)
STATUS_NAMES = {status_index(item): EstimateStatus[item] for item in _ITEMS}
"""Status code → name ("ok", "weak-signal", "fit-residual", "non-finite", "period-range",
"bad-polarity")."""
OK, WEAK_PEAK, BAD_FIT, NON_FINITE, PERIOD_RANGE, BAD_POLARITY = sorted(STATUS_NAMES)


class PhaseEstimate(eqx.Module):
    """Result of :func:`estimate_phase` (batched like its input).

    Attributes
    ----------
    pose : pose of the code centre in snapshot pixel coordinates (px, rad).
    pixel_period : lattice period (px), mean of both directions.
    period_u, period_v : period (px) along each lattice direction.
    theta_u, theta_v : angle (rad) of each direction (θ_v measured from +v, so both ≈ θ).
    non_orthogonality : angle(k_v) − angle(k_u) − π/2 (rad).
    peak_power : fraction of the snapshot's AC spectral energy in the fundamental bands.
    residual_rms : the larger weighted rms phase residual of the two fundamentals' plane fits
        (rad).
    status : int32 code of :class:`EstimateStatus` (0 when ok; names in ``status_names``).
    """

    pose: Pose
    pixel_period: Float[Array, "*batch"]
    period_u: Float[Array, "*batch"]
    period_v: Float[Array, "*batch"]
    theta_u: Float[Array, "*batch"]
    theta_v: Float[Array, "*batch"]
    non_orthogonality: Float[Array, "*batch"]
    peak_power: Float[Array, "*batch"]
    residual_rms: Float[Array, "*batch"]
    status: Int[Array, "*batch"]

    @property
    def status_names(self):
        """The status name of each element ("ok", …): a str, or an array of them."""
        names = status_names(self.status, STATUS_NAMES)
        return names if isinstance(names, str) else names.astype(str)

    @property
    def ok(self):
        """True where the status is ok."""
        return self.status == OK

    def __repr__(self) -> str:
        try:
            fields = (("x", self.pose.x, "px"), ("y", self.pose.y, "px"),
                      ("theta", self.pose.theta, "rad"), ("pixel_period", self.pixel_period, "px"))
            parts = [f"{name}={_numbers(value)} {unit}" for name, value, unit in fields]
            parts.append(f"status={_names(self.status_names)}")
        except Exception:  # traced (inside jit / vmap): no numbers to show
            return f"PhaseEstimate(traced, status shape {jnp.shape(self.status)})"
        return "PhaseEstimate(" + ", ".join(parts) + ")"


def _numbers(value) -> str:
    a = np.asarray(value)
    if a.ndim == 0:
        return f"{float(a):.6f}"
    return np.array2string(a, precision=6, floatmode="fixed", separator=", ", threshold=8,
                           max_line_width=10**6)


def _names(names) -> str:
    if isinstance(names, str):
        return repr(names)
    return np.array2string(np.asarray(names), separator=", ", threshold=8,
                           max_line_width=10**6, formatter={"all": lambda n: repr(str(n))})
