"""Visual-servoing control law: v = −γ·L⁺·e, q̇ = J⁻¹(q)·v (André et al., IEEE T-ASE 2022).

The task error e = (e_x, e_y, e_θ) is the pose of code 2 in the axes of code 1 minus the desired
offset d (µm, µm, rad). With v = (v_x, v_y, ω) the world velocity of the code-2 centre (µm/s,
µm/s, rad/s), ė = L·v with the interaction matrix L = diag(R(−θ₁), 1) (θ₁ the world angle of
code 1). The joint speeds come from the *model* Jacobian of the stage (XY stage carrying a
rotation stage, lever arm r̂ from the axis to the code): ṗ = q̇_xy + R(q_θ)·(−r̂_y, r̂_x)·q̇_θ,
θ̇ = q̇_θ. The task velocity is bounded (|v_xy| ≤ v_max, |ω| ≤ ω_max, scaled uniformly so its
direction holds): the phase method resolves a code's position modulo one period from the
previous frame, so a code must move less than about a quarter period per frame.
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Float

from ._robot import as_float, rotation


def _arr(default):
    return eqx.field(converter=as_float, default=default)


class Controller(eqx.Module):
    """Proportional visual-servoing controller (array fields: differentiable, e.g. the gain).

    Attributes
    ----------
    gain : γ (1/s), > 0. With one frame of latency the loop is stable for γ·Δt < 1 and
        critically damped at γ·Δt = ¼.
    lever : r̂, the controller's model of the stage lever arm (µm).
    max_speed : task-speed bounds (v_max µm/s, ω_max rad/s).
    camera_rotation : φ̂, the assumed angle (rad) of the camera axes from the stage axes.
    """

    gain: Float[Array, ""] = _arr(5.0)
    lever: Float[Array, "2"] = _arr((0.0, -1500.0))
    max_speed: Float[Array, "2"] = _arr((200.0, 0.05))
    camera_rotation: Float[Array, ""] = _arr(0.0)


def interaction_matrix(theta1) -> Float[Array, "3 3"]:
    """L with ė = L·v: diag(R(−θ₁), 1) for the error in code-1 axes (θ₁ in rad)."""
    r = rotation(-theta1)
    z = jnp.zeros((2, 1), r.dtype)
    return jnp.block([[r, z], [z.T, jnp.ones((1, 1), r.dtype)]])


def robot_jacobian(q, lever) -> Float[Array, "3 3"]:
    """Model Jacobian J(q) of the code-2 centre velocity w.r.t. the joint speeds."""
    w = rotation(q[2]) @ jnp.stack([-lever[1], lever[0]])
    one, zero = jnp.ones((), w.dtype), jnp.zeros((), w.dtype)
    return jnp.stack([jnp.stack([one, zero, w[0]]), jnp.stack([zero, one, w[1]]),
                      jnp.stack([zero, zero, one])])


def _bounded(v, max_speed):
    """Scale v uniformly so that |v_xy| ≤ v_max and |ω| ≤ ω_max."""
    tiny = jnp.finfo(v.dtype).tiny
    nxy = jnp.sqrt(v[0] ** 2 + v[1] ** 2 + tiny)
    nw = jnp.sqrt(v[2] ** 2 + tiny)
    return v * jnp.minimum(1.0, jnp.minimum(max_speed[0] / nxy, max_speed[1] / nw))


def command(controller: Controller, error, theta1, q_hat):
    """Joint-speed command q̇ (µm/s, µm/s, rad/s) and task velocity v from the measured error.

    Parameters
    ----------
    error : measured task error (µm, µm, rad).
    theta1 : the controller's estimate of code 1's world angle (rad).
    q_hat : the commanded joint position (µm, µm, rad).
    """
    lmat = interaction_matrix(theta1)
    l_pinv = jnp.linalg.solve(lmat.T @ lmat, lmat.T)  # L⁺ (full rank)
    v = _bounded(-controller.gain * (l_pinv @ error), controller.max_speed)
    qdot = jnp.linalg.solve(robot_jacobian(q_hat, controller.lever), v)
    return qdot, v
