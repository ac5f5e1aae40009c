"""Status vocabularies shared by every stage: an ``eqx.Enumeration`` item's stored index, and
the names of an array of stored indices.

Results keep statuses as ``int32`` index arrays (cheap under ``vmap``/``scan``, easy to write to
tables); these two functions are the one place that turns items into indices and indices into
names.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np


def status_index(item) -> int:
    """The index an ``eqx.Enumeration`` item is stored as in results."""
    return int(item._value)


def status_names(codes, names: Mapping[int, str] | Sequence[str]) -> str | np.ndarray:
    """Names of stored status indices: a ``str`` for a scalar, an object array otherwise
    ("unknown-K" for an index the vocabulary lacks)."""
    table = dict(enumerate(names)) if not isinstance(names, Mapping) else names
    codes = np.asarray(codes)
    out = np.vectorize(lambda k: table.get(int(k), f"unknown-{int(k)}"), otypes=[object])(codes)
    return str(out) if out.ndim == 0 else out
