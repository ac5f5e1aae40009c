"""Host-boundary checks of the imaging model's inputs: one-line ``ValueError``/``TypeError``.

Values that are traced (inside ``jit``/``vmap``/``grad``) cannot be inspected and are skipped;
the functions that take them document what happens then.
"""

from __future__ import annotations

import math
import os
from numbers import Integral, Real

import jax
import numpy as np

MAX_INDEX = 2**31 - 1
"""Largest pixel count of one image: the renderer indexes pixels in int32."""


def is_traced(x) -> bool:
    """True when ``x`` (or a leaf of it) is a JAX tracer."""
    return any(isinstance(leaf, jax.core.Tracer) for leaf in jax.tree.leaves(x))


def concrete(x) -> np.ndarray | None:
    """``x`` as a NumPy array when it is concrete, else None (a tracer)."""
    if x is None or is_traced(x):
        return None
    try:
        return np.asarray(x)
    except Exception:  # an abstract value without a concrete array
        return None


def check_real(x, name: str) -> np.ndarray | None:
    """The concrete value of ``x`` as an array; TypeError for complex, bool or non-numeric."""
    v = concrete(x)
    if v is None:
        return None
    if v.dtype == bool or not (np.issubdtype(v.dtype, np.integer)
                               or np.issubdtype(v.dtype, np.floating)):
        raise TypeError(f"{name} must be a real number, got {_short(x)} (dtype {v.dtype})")
    return v


def check_finite(x, name: str, *, positive: bool = False, nonnegative: bool = False) -> None:
    """ValueError unless every concrete value of ``x`` is finite (and > 0 / ≥ 0 if asked)."""
    v = check_real(x, name)
    if v is None:
        return
    v = v.astype(np.float64)
    if v.size == 0:
        raise ValueError(f"{name} is empty")
    if not np.all(np.isfinite(v)):
        raise ValueError(f"{name} must be finite, got {_short(x)}")
    if positive and not np.all(v > 0):
        raise ValueError(f"{name} must be positive, got {_short(x)}")
    if nonnegative and not np.all(v >= 0):
        raise ValueError(f"{name} must be ≥ 0, got {_short(x)}")


def check_int(x, name: str, minimum: int | None = None) -> int:
    """``x`` as an int (Python or NumPy integer, not bool); TypeError / ValueError otherwise."""
    if isinstance(x, bool) or not isinstance(x, Integral):
        raise TypeError(f"{name} must be an integer, got {x!r}")
    if minimum is not None and int(x) < minimum:
        raise ValueError(f"{name} must be ≥ {minimum}, got {x!r}")
    return int(x)


def check_number(x, name: str, *, lo: float | None = None, hi: float | None = None,
                 positive: bool = False) -> float:
    """``x`` as a finite float within [lo, hi] (or > 0); TypeError for bool or non-real."""
    if isinstance(x, bool) or not isinstance(x, Real):
        v = concrete(x)
        if v is None or v.shape != () or v.dtype == bool or not (
                np.issubdtype(v.dtype, np.integer) or np.issubdtype(v.dtype, np.floating)):
            raise TypeError(f"{name} must be a real number, got {_short(x)}")
        x = v.item()
    value = float(x)
    if not math.isfinite(value):
        raise ValueError(f"{name} must be finite, got {value!r}")
    if positive and not value > 0:
        raise ValueError(f"{name} must be positive, got {value!r}")
    if (lo is not None and value < lo) or (hi is not None and value > hi):
        raise ValueError(f"{name} must be in [{lo}, {hi}], got {value!r}")
    return value


def physical_memory() -> int:
    """Bytes of physical memory of this machine (8 GiB when the OS does not say)."""
    try:
        return int(os.sysconf("SC_PAGE_SIZE")) * int(os.sysconf("SC_PHYS_PAGES"))
    except (AttributeError, OSError, ValueError):  # pragma: no cover - non-POSIX
        return 8 << 30


def check_memory(n_bytes: int | float, what: str) -> None:
    """ValueError when ``what`` would take more than half of the physical memory."""
    limit = physical_memory() / 2
    if n_bytes > limit:
        raise ValueError(f"{what} needs ≈ {n_bytes / 2**30:.3g} GiB, more than half of this "
                         f"machine's memory ({2 * limit / 2**30:.3g} GiB)")


def _short(x) -> str:
    v = concrete(x)
    if v is not None and v.dtype != object:
        text = repr(v.item()) if v.size == 1 else np.array2string(v.ravel()[:6], precision=4)
    else:
        text = repr(x)
    return text if len(text) <= 60 else text[:57] + "..."
