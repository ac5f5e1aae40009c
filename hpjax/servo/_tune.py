"""Tuning the servo gain γ by gradient descent through the differentiable closed loop.

The loop (:func:`servo_loop`) is differentiable end to end: the renderer in the pose, the phase
estimator in the pixels, the stage's step rounding and the sensor quantisation by straight-through
gradients. For one scalar parameter, forward mode (``jax.jvp``) gives the objective and its
derivative in one pass at about twice the cost of a run and without storing the trajectory.

Objective (settling time and accuracy at once): J = mean over frames of
log(1 + (e_x/τ_x)² + (e_y/τ_y)² + (e_θ/τ_θ)²) on the true task error, τ the convergence
tolerance (50 nm, 50 nm, 1 mrad). A frame far from the goal costs about 2·log(|e|/τ), a frame
within the tolerance almost nothing: J falls with faster settling and with smaller steady-state
error. With one frame of latency the linear loop e_{t+1} = e_t − γΔt·e_{t−1} settles fastest at
γΔt = ¼ (a double pole at ½); larger gains oscillate, smaller ones creep.
"""

from __future__ import annotations

import dataclasses
import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ._loop import ServoSetup, servo_loop
from ._simulate import TOLERANCE, check_setup


def settling_objective(error, tolerance=TOLERANCE):
    """J = mean_t log(1 + Σ_i (e_i/τ_i)²) of an error trajectory (T, 3) (µm, µm, rad)."""
    tol = jnp.asarray(tolerance, error.dtype)
    return jnp.mean(jnp.log1p(jnp.sum((error / tol[None]) ** 2, axis=-1)))


@eqx.filter_jit
def _value_and_slope(setup, initial_error, every_frame, key, log_gain, tolerance):
    def f(lg):
        s = eqx.tree_at(lambda m: m.controller.gain, setup, jnp.exp(lg))
        trace = servo_loop(s, initial_error, every_frame, key)
        return settling_objective(trace.error, tolerance), (trace.error, trace.status)

    value, slope, aux = jax.jvp(f, (log_gain,), (jnp.ones_like(log_gain),), has_aux=True)
    return value, slope, aux


@dataclasses.dataclass(frozen=True)
class GainTuning:
    """Result of :func:`tune_gain` (one entry per evaluated gain; the last is the result).

    Attributes
    ----------
    gains : γ (1/s) at each iteration.
    objectives : J at each γ.
    slopes : dJ/d(log γ) at each γ.
    settle_frames : settling frame of each run (−1: not settled).
    final_error : true error (µm, µm, rad) at the last frame of each run.
    note : one-line summary.
    """

    gains: np.ndarray
    objectives: np.ndarray
    slopes: np.ndarray
    settle_frames: np.ndarray
    final_error: np.ndarray
    note: str

    @property
    def gain(self) -> float:
        """The tuned γ (1/s): the evaluated gain with the lowest objective."""
        return float(self.gains[int(np.argmin(self.objectives))])


def _settle(error, tolerance) -> int:
    within = np.all(np.abs(error) < np.asarray(tolerance), axis=-1)
    bad = np.flatnonzero(~within)
    s = 0 if bad.size == 0 else int(bad[-1]) + 1
    return -1 if s >= len(error) else s


def tune_gain(setup: ServoSetup, initial_error, *, gain: float | None = None, steps: int = 6,
              learning_rate: float = 0.15, max_step: float = 0.5, every_frame: bool = True,
              key=0, tolerance=TOLERANCE) -> GainTuning:
    """Gradient descent on log γ of :func:`settling_objective`, through the whole loop.

    Parameters
    ----------
    setup : the loop to tune (its ``n_frames`` sets the horizon; a short one is enough).
    initial_error : (3,) task error at t = 0 (µm, µm, rad).
    gain : starting γ (1/s); None: the setup's.
    steps : gradient steps (``steps + 1`` runs, each one forward-mode pass).
    learning_rate : step on log γ per unit slope; each step is clipped to ±``max_step`` and γ
        kept below the stability limit (0.9/Δt with one frame of latency).
    key : PRNG key or int seed, the same for every run (common random numbers).

    Returns
    -------
    :class:`GainTuning`.
    """
    if steps < 0:
        raise ValueError(f"steps must be ≥ 0, got {steps}")
    g0 = float(np.asarray(setup.controller.gain)) if gain is None else float(gain)
    trial = eqx.tree_at(lambda m: m.controller.gain, setup, jnp.asarray(g0))
    e0 = np.asarray(initial_error, float)
    if e0.shape != (3,):
        raise ValueError(f"initial_error must be (3,) (µm, µm, rad), got shape {e0.shape}")
    check_setup(trial, e0)
    if isinstance(key, (int, np.integer)):
        key = jax.random.key(int(key))
    dtype = setup.offset.dtype
    limit = (0.9 if setup.latency else 1.8) / setup.dt
    lg = math.log(g0)
    gains, values, slopes, settles, finals = [], [], [], [], []
    for it in range(steps + 1):
        value, slope, (error, _) = _value_and_slope(
            setup, jnp.asarray(e0, dtype), jnp.asarray(every_frame), key, jnp.asarray(lg, dtype),
            tuple(float(t) for t in tolerance))
        err = np.asarray(error)
        gains.append(math.exp(lg))
        values.append(float(value))
        slopes.append(float(slope))
        settles.append(_settle(err, tolerance))
        finals.append(err[-1])
        if it == steps or not np.isfinite(slopes[-1]):
            break
        step = float(np.clip(-learning_rate * slopes[-1], -max_step, max_step))
        lg = min(lg + step, math.log(limit))
    gains, values = np.asarray(gains), np.asarray(values)
    best = int(np.argmin(values))
    dt = setup.dt
    note = (f"gradient descent on log γ ({len(gains) - 1} steps, {setup.n_frames}-frame horizon, "
            f"forward-mode derivative through render + estimate + stage): γ {gains[0]:.2f} → "
            f"{gains[best]:.2f} /s (γΔt {gains[0] * dt:.3f} → {gains[best] * dt:.3f}; "
            f"critical damping with one frame of latency at γΔt = 0.25), objective "
            f"{values[0]:.3f} → {values[best]:.3f}, settling {settles[0]} → {settles[best]} "
            "frames")
    return GainTuning(gains=gains, objectives=values, slopes=np.asarray(slopes),
                      settle_frames=np.asarray(settles), final_error=np.asarray(finals),
                      note=note)
