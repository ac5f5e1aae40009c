"""The imaging model's parameters: optics, pixel aperture and sensor, in one equinox Module."""

from __future__ import annotations

from numbers import Integral

import equinox as eqx
import jax.numpy as jnp

from ._validate import MAX_INDEX, check_finite, check_int, concrete


def _as_array(x):
    return None if x is None else jnp.asarray(x)


def _as_shape(shape) -> tuple[int, int]:
    """(rows, cols) as Python ints ≥ 1; TypeError / ValueError otherwise."""
    try:
        shape = tuple(shape)
    except TypeError:
        raise TypeError(f"Camera.shape must be (rows, cols), got {shape!r}") from None
    if len(shape) != 2:
        raise ValueError(f"Camera.shape must be (rows, cols), got {shape!r}")
    for n in shape:
        if isinstance(n, bool) or not isinstance(n, Integral):
            raise TypeError(f"Camera.shape must hold integers, got {shape!r}")
        if int(n) < 1:
            raise ValueError(f"Camera.shape must be ≥ 1 px per side, got {shape!r}")
    rows, cols = (int(n) for n in shape)
    if rows * cols > MAX_INDEX:
        raise ValueError(f"Camera.shape {rows}×{cols} has more than 2**31 − 1 pixels")
    return rows, cols


def _concrete(x) -> float | None:
    """``float(x)`` when x is a concrete scalar (not a tracer), else None."""
    v = concrete(x)
    return None if v is None or v.size != 1 else float(v.reshape(()))


POLARITIES = ("bright", "dark")
SHOT_NOISE = ("gaussian", "poisson")


class Camera(eqx.Module):
    """Camera and microscope model. Defaults give an ideal, noise-free float image.

    Parameters
    ----------
    shape : (rows, cols) of the image (px). Static.
    pixel_size : s, physical units per px (µm/px), the same unit as the codes' periods.
    psf_sigma : σ of the Gaussian point-spread function (px), > 0.
    polarity : "bright" (dots brighter than the substrate) or "dark". Static.
    background : substrate level (DN).
    contrast : |dot level − substrate level| (DN); dots are ``background ± contrast``.
    gain : electrons per DN; when given, shot noise of variance ``signal/gain`` (DN²) is drawn
        (with a ``key``). None: no shot noise.
    read_noise : read-noise std (DN), drawn with a ``key``.
    full_well : saturation (electrons); needs ``gain``. None: no full-well clipping.
    bits : quantise to integers in [0, 2**bits − 1] (8, 10, 12, 16), straight-through gradient.
        None: float output. Static.
    quadrature : Gauss–Legendre order per axis of the pixel-aperture integral (4 is exact to
        ≈ 1e-8 of the contrast for σ ≥ 1 px; see tests). Static.
    shot_noise : "gaussian" (reparameterised, differentiable) or "poisson" (exact sampling).
        Static.

    Numeric fields are stored as JAX arrays, so they can be differentiated and vmapped.
    Concrete values are checked on construction (one-line ``ValueError``/``TypeError``:
    integer shape, finite values, σ, pixel size, gain and full well > 0, read noise and
    contrast ≥ 0); fields traced inside ``jit``/``vmap`` are not.
    """

    shape: tuple[int, int] = eqx.field(static=True, converter=_as_shape)
    pixel_size: jnp.ndarray = eqx.field(converter=jnp.asarray, default=1.0)
    psf_sigma: jnp.ndarray = eqx.field(converter=jnp.asarray, default=1.0)
    polarity: str = eqx.field(static=True, default="bright")
    background: jnp.ndarray = eqx.field(converter=jnp.asarray, default=0.0)
    contrast: jnp.ndarray = eqx.field(converter=jnp.asarray, default=1.0)
    gain: jnp.ndarray | None = eqx.field(converter=_as_array, default=None)
    read_noise: jnp.ndarray = eqx.field(converter=jnp.asarray, default=0.0)
    full_well: jnp.ndarray | None = eqx.field(converter=_as_array, default=None)
    bits: int | None = eqx.field(static=True, default=None)
    quadrature: int = eqx.field(static=True, default=4)
    shot_noise: str = eqx.field(static=True, default="gaussian")

    def __check_init__(self):
        if self.polarity not in POLARITIES:
            raise ValueError(f"polarity must be one of {POLARITIES}, got {self.polarity!r}")
        if self.shot_noise not in SHOT_NOISE:
            raise ValueError(f"shot_noise must be one of {SHOT_NOISE}, got {self.shot_noise!r}")
        if self.bits is not None and not 1 <= check_int(self.bits, "Camera.bits") <= 32:
            raise ValueError(f"bits must be in 1…32 (8, 10, 12, 16), got {self.bits!r}")
        check_int(self.quadrature, "Camera.quadrature", minimum=1)
        # concrete values only: fields traced under jit/vmap/grad are not inspected
        for name in ("pixel_size", "psf_sigma", "gain", "full_well"):
            check_finite(getattr(self, name), f"Camera.{name}", positive=True)
        check_finite(self.read_noise, "Camera.read_noise", nonnegative=True)
        check_finite(self.contrast, "Camera.contrast", nonnegative=True)
        check_finite(self.background, "Camera.background")
        if self.full_well is not None and self.gain is None:
            raise ValueError("Camera.full_well needs gain (electrons per DN)")

    @property
    def sign(self) -> float:
        """+1 for bright dots, −1 for dark dots."""
        return 1.0 if self.polarity == "bright" else -1.0

    @property
    def full_scale(self) -> float | None:
        """Largest output value (DN) when quantised, else None."""
        return None if self.bits is None else float(2**self.bits - 1)
