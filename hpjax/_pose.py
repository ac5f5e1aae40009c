"""The pose of a code in an image: position of its centre (px) and angle (rad)."""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float


def wrap_angle(theta: ArrayLike) -> Array:
    """Wrap an angle (rad) to (−π, π]."""
    theta = jnp.asarray(theta)
    return jnp.pi - jnp.mod(jnp.pi - theta, 2 * jnp.pi)


def _array_module(*values):
    """numpy when no value is a JAX array (host callers pay no dispatch per operation), else
    jax.numpy (JAX arrays, tracers under jit)."""
    return jnp if any(isinstance(v, jax.Array) for v in values) else np


class Pose(eqx.Module):
    """Image pose of an HP code.

    Attributes
    ----------
    x, y : image position (px) of the code origin, the centre of the central dot; x is the
        column coordinate, y the row coordinate, an integer index being a pixel centre.
    theta : angle (rad) of the code's +u axis from image +x toward image +y (clockwise on
        screen).

    Fields may be arrays of the same shape: a batch of poses, batch axis first (a scalar
    field broadcasts against the others). Shapes that do not broadcast raise ``ValueError``.
    """

    x: Float[ArrayLike, "*batch"]
    y: Float[ArrayLike, "*batch"]
    theta: Float[ArrayLike, "*batch"]

    def __check_init__(self):
        shapes = []
        for name in ("x", "y", "theta"):
            value = getattr(self, name)
            shape = getattr(value, "shape", None)
            if shape is None:
                try:
                    shape = np.shape(value)
                except Exception:  # not array-like (a pytree placeholder): nothing to check
                    return
            shapes.append(tuple(shape))
        try:
            np.broadcast_shapes(*shapes)
        except ValueError:
            raise ValueError(f"Pose fields x, y, theta have shapes {shapes[0]}, {shapes[1]}, "
                             f"{shapes[2]}, which do not broadcast to one batch") from None

    @property
    def shape(self) -> tuple[int, ...]:
        """The batch shape: the broadcast shape of the fields (() for one pose)."""
        return np.broadcast_shapes(*(np.shape(getattr(self, n)) for n in ("x", "y", "theta")))

    def __repr__(self) -> str:
        fields = (("x", self.x, "px"), ("y", self.y, "px"), ("theta", self.theta, "rad"))
        if any(isinstance(v, jax.core.Tracer) for _, v, _ in fields):
            return "Pose(traced)"
        parts = []
        for name, value, unit in fields:
            try:
                v = np.asarray(value, dtype=np.float64)
            except (TypeError, ValueError):
                return f"Pose(x={self.x!r}, y={self.y!r}, theta={self.theta!r})"
            text = (f"{v.item():.6g}" if v.ndim == 0 else
                    np.array2string(v, precision=6, threshold=8, separator=", "))
            parts.append(f"{name}={text} {unit}")
        return "Pose(" + ", ".join(parts) + ")"

    def as_array(self) -> Float[Array, "*batch 3"]:
        """Stack as ``[..., (x, y, theta)]``."""
        return jnp.stack(
            [jnp.asarray(self.x), jnp.asarray(self.y), jnp.asarray(self.theta)], axis=-1
        )

    @classmethod
    def from_array(cls, a: Float[ArrayLike, "*batch 3"]) -> Pose:
        a = jnp.asarray(a)
        return cls(a[..., 0], a[..., 1], a[..., 2])

    def to_image(self, u: ArrayLike, v: ArrayLike,
                 pixel_size: ArrayLike) -> tuple[ArrayLike, ArrayLike]:
        """Image coordinates (px) of code-frame points (u, v) (physical units).

        ``[x, y] + R(θ)·[u, v] / s`` with s the pixel size (physical units per px). numpy
        arrays (or floats) when no input is a JAX array, JAX arrays otherwise (as in
        :meth:`to_code`).
        """
        xp = _array_module(self.x, self.y, self.theta, u, v, pixel_size)
        c, s_ = xp.cos(self.theta), xp.sin(self.theta)
        u = xp.asarray(u) / pixel_size
        v = xp.asarray(v) / pixel_size
        return self.x + c * u - s_ * v, self.y + s_ * u + c * v

    def to_code(self, px: ArrayLike, py: ArrayLike,
                pixel_size: ArrayLike) -> tuple[ArrayLike, ArrayLike]:
        """Code-frame coordinates (physical units) of image points (px): numpy when no input
        is a JAX array (host code), JAX arrays otherwise (traceable)."""
        xp = _array_module(self.x, self.y, self.theta, px, py, pixel_size)
        c, s_ = xp.cos(self.theta), xp.sin(self.theta)
        dx = xp.asarray(px) - self.x
        dy = xp.asarray(py) - self.y
        return (c * dx + s_ * dy) * pixel_size, (-s_ * dx + c * dy) * pixel_size

    def relative(self, other: Pose, scale: ArrayLike = 1.0) -> Pose:
        """Pose of ``other`` in the axes of this pose.

        ``(R(−θ)·(p_other − p)·scale, wrap(θ_other − θ))``: with ``scale`` the pixel size
        (physical units per px) the position comes in physical units.
        """
        u, v = self.to_code(other.x, other.y, scale)
        return Pose(u, v, wrap_angle(jnp.asarray(other.theta) - self.theta))

    def compose(self, relative: Pose, scale: ArrayLike = 1.0) -> Pose:
        """The pose given as ``relative`` in the axes of this pose (the inverse of
        :meth:`relative`): ``(p + R(θ)·p_rel / scale, θ + θ_rel)``."""
        x, y = self.to_image(relative.x, relative.y, scale)
        return Pose(x, y, self.theta + jnp.asarray(relative.theta))
