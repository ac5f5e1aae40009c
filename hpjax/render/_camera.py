"""The imaging model's parameters: optics, pixel aperture and sensor, in one equinox Module."""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
import numpy as np


def _as_array(x):
    return None if x is None else jnp.asarray(x)


def _concrete(x) -> float | None:
    """``float(x)`` when x is concrete (not a tracer), else None."""
    try:
        return float(np.asarray(x))
    except Exception:  # a tracer under jit/grad/vmap
        return None


POLARITIES = ("bright", "dark")
SHOT_NOISE = ("gaussian", "poisson")


class Camera(eqx.Module):
    """Camera and microscope model (DESIGN §4). Defaults give an ideal, noise-free float image.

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
    """

    shape: tuple[int, int] = eqx.field(static=True)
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
        shape = tuple(self.shape)
        if len(shape) != 2 or any(int(n) < 1 for n in shape):
            raise ValueError(f"Camera.shape must be (rows, cols) ≥ 1, got {self.shape!r}")
        if self.polarity not in POLARITIES:
            raise ValueError(f"polarity must be one of {POLARITIES}, got {self.polarity!r}")
        if self.shot_noise not in SHOT_NOISE:
            raise ValueError(f"shot_noise must be one of {SHOT_NOISE}, got {self.shot_noise!r}")
        if self.bits is not None and not 1 <= int(self.bits) <= 32:
            raise ValueError(f"bits must be in 1…32 (8, 10, 12, 16), got {self.bits!r}")
        if int(self.quadrature) < 1:
            raise ValueError(f"quadrature must be ≥ 1, got {self.quadrature!r}")
        for name in ("pixel_size", "psf_sigma"):
            v = _concrete(getattr(self, name))
            if v is not None and not v > 0:
                raise ValueError(f"Camera.{name} must be positive, got {v}")
        for name in ("gain", "full_well", "read_noise"):
            v = getattr(self, name)
            v = None if v is None else _concrete(v)
            if v is not None and v < 0:
                raise ValueError(f"Camera.{name} must be non-negative, got {v}")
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
