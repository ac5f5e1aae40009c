"""Host-boundary input checks: clear ``ValueError`` messages, skipped for traced values."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike


def is_concrete(*xs) -> bool:
    """True when no argument is a JAX tracer (checks on values are then possible)."""
    return not any(isinstance(x, jax.core.Tracer) for x in xs)


def as_float_array(x: ArrayLike, name: str) -> Array:
    """``jnp.asarray`` with integer/bool input promoted to the default float dtype."""
    a = jnp.asarray(x)
    if not jnp.issubdtype(a.dtype, jnp.inexact):
        a = a.astype(jnp.result_type(float))
    if jnp.issubdtype(a.dtype, jnp.complexfloating):
        raise ValueError(f"{name} must be real, got dtype {a.dtype}")
    return a


def check_finite(x: Array, name: str) -> None:
    if is_concrete(x):
        v = np.asarray(x)
        if not np.all(np.isfinite(v)):
            n_bad = int(np.sum(~np.isfinite(v)))
            raise ValueError(f"{name} contains {n_bad} non-finite value(s) (NaN or inf)")


def check_positive(x: Array, name: str) -> None:
    if is_concrete(x):
        v = np.asarray(x)
        if not np.all(np.isfinite(v)):
            raise ValueError(f"{name} must be finite, got {v}")
        if np.any(v <= 0):
            raise ValueError(f"{name} must be positive, got {v}")


def check_1d_pair(a: Array, b: Array, names: tuple[str, str], min_points: int = 3) -> None:
    """Same-length 1-D arrays (batch axes of vmap are invisible here), at least ``min_points``."""
    na, nb = names
    if a.ndim != 1 or b.ndim != 1:
        raise ValueError(
            f"{na} and {nb} must be 1-D arrays (vmap over batches), got shapes {a.shape} and "
            f"{b.shape}"
        )
    if a.shape[0] != b.shape[0]:
        raise ValueError(
            f"{na} and {nb} have mismatched lengths: {a.shape[0]} and {b.shape[0]}"
        )
    if a.shape[0] < min_points:
        raise ValueError(f"need at least {min_points} points, got {a.shape[0]}")
    check_finite(a, na)
    check_finite(b, nb)
