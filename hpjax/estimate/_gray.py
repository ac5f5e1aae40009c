"""Images as the measurement sees them: 2-D float64 gray levels (DN)."""

from __future__ import annotations

import numpy as np

__all__ = ["as_gray_image"]


def as_gray_image(image) -> np.ndarray:
    """A 2-D float64 array from a gray or RGB(A) image; ``ValueError`` for anything else."""
    arr = np.asarray(image)
    if arr.dtype == object or not (np.issubdtype(arr.dtype, np.number) or arr.dtype == bool):
        raise ValueError(f"image must be a numeric array, got dtype {arr.dtype}")
    if arr.ndim == 3 and arr.shape[-1] in (3, 4):
        arr = arr[..., :3].astype(np.float64) @ np.array([0.2126, 0.7152, 0.0722])
    elif arr.ndim == 3 and arr.shape[-1] == 1:
        arr = arr[..., 0]
    if arr.ndim != 2:
        raise ValueError(
            f"image must be 2-D (rows, cols) or RGB (rows, cols, 3), got shape {arr.shape}"
        )
    return np.asarray(arr, dtype=np.float64)  # no copy for float64 input
