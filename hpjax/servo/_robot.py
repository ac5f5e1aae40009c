"""Planar 3-DoF stick-slip stage carrying the upper chip (code 2).

The stage of the published assembly (André et al., IEEE T-ASE 2022) is a 6-DoF stick-slip
piezo robot of which three DoF move the upper chip in the plane. It is modelled here as an XY
translation stage carrying a rotation stage: joint coordinates q = (q_x, q_y, q_θ) (µm, µm,
rad) from the start pose. The code-2 centre sits at a lever arm r from the rotation axis, so its
world pose moves by

    Δp = A·(q_x, q_y) + (R(q_θ) − I)·r,    Δθ = q_θ,

with A = R(ψ)·(I + K): the XY axes are turned by a small yaw ψ from the camera axes and have a
small cross-coupling/scale error K. Both are *unmodelled*: the controller assumes A = I (and its
own estimate of r).

The actuators are velocity controlled: a joint-speed command is bounded (uniformly scaled so its
direction holds), turned into whole steps of the actuator resolution (``round``, with a
straight-through gradient), and each step's length varies (stick-slip step noise, proportional
to the motion). On top, the stage jitters (a non-accumulating position noise).
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from ..render import straight_through_round


def as_float(v) -> Array:
    """``jnp.asarray`` with integers promoted to JAX's default float."""
    v = jnp.asarray(v)
    return v if jnp.issubdtype(v.dtype, jnp.floating) else v.astype(jnp.result_type(float))


def _arr(default):
    return eqx.field(converter=as_float, default=default)


def rotation(theta) -> Float[Array, "2 2"]:
    """2-D rotation matrix R(θ) = [[cos, −sin], [sin, cos]]."""
    c, s = jnp.cos(theta), jnp.sin(theta)
    return jnp.stack([jnp.stack([c, -s]), jnp.stack([s, c])])


class Stage(eqx.Module):
    """The true (simulated) stage. Every field is an array (traced under ``jit``).

    Attributes
    ----------
    lever : lever arm r (µm, world axes at q = 0) from the rotation axis to the code-2 centre.
    yaw : ψ, angle (rad) of the XY axes from the camera axes (unmodelled).
    coupling : K, 2×2 cross-coupling/scale error of the XY axes (unmodelled).
    resolution : actuator step (µm, µm, rad) per joint.
    max_speed : joint speed bounds (µm/s, µm/s, rad/s).
    step_noise : relative std of the stick-slip step length (each joint, each frame).
    jitter : rms of the stage's non-accumulating position noise (µm, µm, rad).
    """

    lever: Float[Array, "2"] = _arr((0.0, -1500.0))
    yaw: Float[Array, ""] = _arr(3e-3)
    coupling: Float[Array, "2 2"] = _arr(((0.01, 0.006), (-0.008, -0.012)))
    resolution: Float[Array, "3"] = _arr((0.005, 0.005, 2e-6))
    max_speed: Float[Array, "3"] = _arr((250.0, 250.0, 0.05))
    step_noise: Float[Array, ""] = _arr(0.03)
    jitter: Float[Array, "3"] = _arr((0.003, 0.003, 1e-5))

    @property
    def axes(self) -> Float[Array, "2 2"]:
        """A = R(ψ)·(I + K), the true map of (q_x, q_y) to world displacement."""
        return rotation(self.yaw) @ (jnp.eye(2, dtype=self.coupling.dtype) + self.coupling)


def stage_displacement(stage: Stage, q: Float[Array, "3"]) -> Float[Array, "3"]:
    """World displacement (µm, µm, rad) of the code-2 pose at joint position q from q = 0."""
    r = stage.lever
    dp = stage.axes @ q[:2] + rotation(q[2]) @ r - r
    return jnp.concatenate([dp, q[2:]])


def stage_step(stage: Stage, q, q_hat, qdot, dt, key):
    """Apply a joint-speed command for one frame.

    Parameters
    ----------
    q : true joint position (µm, µm, rad); ``q_hat`` the commanded one (counted steps, what the
        controller knows: stick-slip stages have no encoder here).
    qdot : joint-speed command (µm/s, µm/s, rad/s).
    dt : frame period (s).

    Returns
    -------
    ``(q_new, q_hat_new)``.
    """
    a = jnp.abs(qdot)
    ratio = jnp.where(a > 0, stage.max_speed / jnp.where(a > 0, a, 1.0), jnp.inf)
    scale = jnp.minimum(1.0, jnp.min(ratio))  # uniform: keep the direction
    steps = straight_through_round(qdot * scale * dt / stage.resolution)
    dq_cmd = steps * stage.resolution
    dq = dq_cmd * (1 + stage.step_noise * jax.random.normal(key, (3,), dq_cmd.dtype))
    return q + dq, q_hat + dq_cmd
