"""Per-element functions over a batch's leading axis, with a batch of one traced unbatched."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax


def over_batch(fn: Callable, args: Any, batched: Callable) -> Any:
    """``batched(fn, args)`` (e.g. ``jax.vmap`` or ``lax.map`` of ``fn`` over the leading axis
    of the pytree ``args``); for a batch of one, ``fn`` of its one element with the batch axis
    put back: the same result, without tracing the batching rules of ``fn``'s loops (≈ 1.4 s
    less tracing for a refinement fit, 0.4 s for the phase estimator)."""
    if jax.tree.leaves(args)[0].shape[0] == 1:
        return jax.tree.map(lambda a: a[None], fn(jax.tree.map(lambda a: a[0], args)))
    return batched(fn, args)
