"""Host side of the simulated assembly: settings checks, compiled batched runs, summaries."""

from __future__ import annotations

import dataclasses
import math
import warnings

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._pose import Pose
from ..estimate._frame import code_inside
from ._loop import (
    ESTIMATE_FAILED,
    JUMP,
    OK,
    OUT_OF_VIEW,
    ServoSetup,
    ServoTrace,
    compose,
    servo_loop,
)
from ._scene import Microscope

_REASONS = {
    ESTIMATE_FAILED: "its phase estimate failed",
    JUMP: "its measured centre jumped by more than {jf:g} of a period between frames "
          "(too fast for the phase method: a period slip)",
    OUT_OF_VIEW: "it left the field of view (its square with a {m:g}-module margin crosses "
                 "the {c}×{r} px frame edge)",
}

class ServoWarning(UserWarning):
    """A simulated servo run stopped early (a code lost); the message says where and why."""


class ServoError(RuntimeError):
    """Raised by :func:`simulate` with ``throw=True`` when a run stopped early."""


@eqx.filter_jit
def _simulate_batch(setup, initial_error, every_frame, keys):
    return jax.vmap(lambda e, f, k: servo_loop(setup, e, f, k))(initial_error, every_frame, keys)


# -- host side -------------------------------------------------------------------------------


def _concrete(x) -> np.ndarray:
    try:
        return np.asarray(x, float)
    except Exception as exc:  # a tracer
        raise ValueError("check_setup needs concrete (not traced) settings") from exc


def _frame_check(mic: Microscope, pose_px, n_modules, margin, pixel_period, what):
    rows, cols = mic.frame_shape
    if not bool(code_inside(Pose.from_array(np.asarray(pose_px)), pixel_period, n_modules,
                            margin, (rows, cols))):
        x, y, th = (float(v) for v in pose_px)
        raise ValueError(
            f"{what} places its code at image ({x:.1f}, {y:.1f}) px, θ = {th:.3f} rad: "
            f"outside the {cols}×{rows} px frame (the code square plus a {margin:g}-module "
            "margin must be inside)")


def check_setup(setup: ServoSetup, initial_error=None) -> None:
    """Raise ``ValueError`` with a clear message for settings the loop cannot run with.

    Checks: a positive, stable gain (γ·Δt < 1 with one frame of latency, < 2 without); the
    code's lattice period and size against the window (4 px ≤ λ_px ≤ S/4, the code with its
    margin inside S); the frame at least one window; the per-frame motion at full speed below
    a quarter period; that code 1, code 2 at the start and at the goal (d) lie inside the frame
    and that the two codes do not overlap there; positive stage resolution and speeds; finite
    values.
    """
    if not isinstance(setup, ServoSetup):
        raise ValueError(f"setup must be a ServoSetup, got {type(setup).__name__}")
    mic, stage, ctrl = setup.microscope, setup.stage, setup.controller
    rows, cols = mic.frame_shape
    s_win = mic.window
    if s_win % 2 or s_win < 32:
        raise ValueError(f"microscope.window must be an even size ≥ 32 px, got {s_win}")
    if rows < s_win or cols < s_win:
        raise ValueError(f"frame {cols}×{rows} px is smaller than the {s_win} px window")
    if setup.latency not in (0, 1):
        raise ValueError(f"latency must be 0 or 1 frame, got {setup.latency!r}")
    if not (setup.dt > 0 and math.isfinite(setup.dt)):
        raise ValueError(f"dt must be a positive frame period (s), got {setup.dt!r}")
    if setup.n_frames < 2:
        raise ValueError(f"n_frames must be ≥ 2, got {setup.n_frames}")
    gain = float(_concrete(ctrl.gain))
    if not (math.isfinite(gain) and gain > 0):
        raise ValueError(f"controller gain γ must be positive (1/s), got {gain:g}: a negative "
                         "gain drives the error away from zero")
    limit = 1.0 if setup.latency else 2.0
    if gain * setup.dt >= limit:
        raise ValueError(
            f"controller gain γ = {gain:g} /s is unstable: γ·Δt = {gain * setup.dt:.3g} ≥ "
            f"{limit:g} with {setup.latency} frame of latency (Δt = {setup.dt:g} s); "
            f"critical damping is at γ = {0.25 / setup.dt if setup.latency else 1 / setup.dt:g} /s")
    lam_px = setup.pixel_period
    if not 4.0 <= lam_px <= s_win / 4:
        raise ValueError(f"the codes' image period λ/s = {lam_px:.2f} px must lie in "
                         f"[4, {s_win / 4:g}] px (window {s_win} px)")
    side = (setup.n_modules + 2 * setup.margin + 2) * lam_px / 2
    if side > s_win:
        raise ValueError(f"a {setup.n_modules}-module code ({setup.n_modules * lam_px / 2:.0f} "
                         f"px) with its margin does not fit the {s_win} px window")
    vmax, wmax = (float(v) for v in _concrete(ctrl.max_speed))
    if not (vmax > 0 and wmax > 0):
        raise ValueError(f"controller max_speed must be positive, got ({vmax:g}, {wmax:g})")
    step_px = vmax * setup.dt / mic.pixel_size
    if step_px > lam_px / 4:
        raise ValueError(
            f"max_speed {vmax:g} µm/s moves a code {step_px:.2f} px per frame, more than a "
            f"quarter period ({lam_px / 4:.2f} px): the phase method would slip a period")
    arm = setup.n_modules * lam_px / 2 * math.sqrt(0.5)
    if wmax * setup.dt * arm > lam_px / 4:
        raise ValueError(f"max rotation speed {wmax:g} rad/s moves the code corners more than "
                         "a quarter period per frame")
    res = _concrete(stage.resolution)
    if not np.all(res > 0) or not np.all(_concrete(stage.max_speed) > 0):
        raise ValueError("stage resolution and max_speed must be positive")
    kappa = float(_concrete(setup.scale_filter))
    if not 0 < kappa <= 1:
        raise ValueError(f"scale_filter must be in (0, 1], got {kappa:g}")
    for name, val in (("microscope.vibration_rms", mic.vibration_rms),
                      ("microscope.vibration_rotation_rms", mic.vibration_rotation_rms),
                      ("stage.jitter", stage.jitter), ("stage.step_noise", stage.step_noise)):
        a = _concrete(val)
        if not (np.all(np.isfinite(a)) and np.all(a >= 0)):
            raise ValueError(f"{name} must be finite and ≥ 0, got {a}")
    if not float(_concrete(mic.vibration_frequency)) > 0:
        raise ValueError("microscope.vibration_frequency must be positive (Hz)")
    for name, val in (("reference", setup.reference), ("offset", setup.offset),
                      ("microscope.drift", mic.drift)):
        if not np.all(np.isfinite(_concrete(val))):
            raise ValueError(f"{name} must be finite, got {_concrete(val)}")

    # geometry at t = 0 (no vibration): code 1, code 2 at the start and at the goal
    ref = _concrete(setup.reference)
    _frame_check(mic, ref, setup.n_modules, setup.margin, lam_px, "the reference pose")
    x1 = mic.to_world(jnp.asarray(ref), jnp.zeros(2), mic.rotation)
    offset = _concrete(setup.offset)
    code_side = setup.n_modules * setup.period / 2

    def place(rel, what):
        pose = np.asarray(mic.to_image(compose(x1, jnp.asarray(rel)), jnp.zeros(2),
                                       mic.rotation))
        _frame_check(mic, pose, setup.n_modules, setup.margin, lam_px, what)
        # the rotated code-2 square must stay clear of code 1 (both µm, code-1 axes)
        reach = code_side / 2 * (1 + abs(math.cos(rel[2])) + abs(math.sin(rel[2])))
        if abs(rel[0]) < reach and abs(rel[1]) < reach:
            raise ValueError(f"{what} puts code 2 at ({rel[0]:.1f}, {rel[1]:.1f}) µm from "
                             f"code 1: the {code_side:.0f} µm codes would overlap")

    place(offset, f"the desired offset d = ({offset[0]:g} µm, {offset[1]:g} µm, "
                  f"{offset[2]:g} rad)")
    if initial_error is not None:
        e0 = np.asarray(initial_error, float).reshape(-1, 3)
        if not np.all(np.isfinite(e0)):
            raise ValueError(f"initial_error must be finite, got {e0}")
        for e in e0:
            place(offset + e, f"the initial error e₀ = ({e[0]:g} µm, {e[1]:g} µm, {e[2]:g} "
                              "rad)")


def status_message(trace: ServoTrace, setup: ServoSetup) -> str:
    """"ok", or where and why a (single, unbatched) run stopped."""
    status = np.asarray(trace.status)
    bad = np.flatnonzero(status != OK)
    if bad.size == 0:
        return "ok"
    f = int(bad[0])
    code = int(np.asarray(trace.lost_code)[f])
    rows, cols = setup.microscope.frame_shape
    reason = _REASONS[int(status[f])].format(jf=setup.jump_fraction, m=setup.margin, c=cols,
                                             r=rows)
    mode = "every frame" if bool(trace.every_frame) else "once"
    return (f"servoing stopped at frame {f} (t = {f * setup.dt:.2f} s, reference measured "
            f"{mode}): code {code} lost, {reason}; the stage was held from then on")


def _unbatch(trace: ServoTrace, i: int) -> ServoTrace:
    return jax.tree.map(lambda a: a[i], trace)


def simulate(setup: ServoSetup, initial_error, *, every_frame=True, key=0,
             throw: bool = False) -> ServoTrace:
    """Check the settings, then run the closed loop (one compiled function, vmapped).

    Parameters
    ----------
    setup : :class:`ServoSetup`.
    initial_error : (3,) or (B, 3) task errors at t = 0 (µm, µm, rad).
    every_frame : bool or (B,) bools: measure the reference code 1 in every frame, or once.
    key : PRNG key or int seed. The same key serves every batch element (common random
        numbers: the same vibration and noise in the compared runs); a (B,) batch of keys
        gives each its own.
    throw : raise :class:`ServoError` when a run stopped early; by default a
        :class:`ServoWarning` says where and why.

    Returns
    -------
    :class:`ServoTrace`, batched like ``initial_error``.

    ``ValueError`` for bad settings (:func:`check_setup`).
    """
    e0 = np.asarray(initial_error, float)
    if e0.shape[-1:] != (3,) or e0.ndim not in (1, 2):
        raise ValueError(f"initial_error must be (3,) or (B, 3) (µm, µm, rad), got shape "
                         f"{e0.shape}")
    check_setup(setup, e0)
    single = e0.ndim == 1
    e0 = e0.reshape(-1, 3)
    b = e0.shape[0]
    flags = np.broadcast_to(np.asarray(every_frame, bool), (b,))
    if isinstance(key, (int, np.integer)):
        key = jax.random.key(int(key))
    key = jnp.asarray(key)
    if not jnp.issubdtype(key.dtype, jax.dtypes.prng_key):  # raw uint32 key data
        key = jax.random.wrap_key_data(key)
    if key.ndim == 0:
        keys = jnp.broadcast_to(key, (b,))
    elif key.shape == (b,):
        keys = key
    else:
        raise ValueError(f"key must be one PRNG key or a ({b},) batch, got shape {key.shape}")
    dtype = setup.offset.dtype
    trace = _simulate_batch(setup, jnp.asarray(e0, dtype), jnp.asarray(flags), keys)
    problems = [m for m in (status_message(_unbatch(trace, i), setup) for i in range(b))
                if m != "ok"]
    if problems:
        text = "; ".join(problems)
        if throw:
            raise ServoError(text)
        warnings.warn(text, ServoWarning, stacklevel=2)
    return _unbatch(trace, 0) if single else trace


# -- metrics ---------------------------------------------------------------------------------

TOLERANCE = (0.05, 0.05, 1e-3)
"""Convergence tolerance on |e_x|, |e_y| (µm) and |e_θ| (rad): the published 50 nm, 1 mrad."""


@dataclasses.dataclass(frozen=True)
class ServoSummary:
    """Figures of one run (host numbers; errors in µm, µm, rad).

    Attributes
    ----------
    settle_frame : first frame from which |e| stays within the tolerance to the end (−1: never).
    settle_time : that frame's time (s), NaN when never.
    final : error at the last frame.
    steady_mean, steady_std, steady_rms : over the last ``steady_frames`` frames.
    converged : settled, within the tolerance at the end, and no code lost.
    status : "ok" or the message of :func:`status_message`.
    """

    settle_frame: int
    settle_time: float
    final: np.ndarray
    steady_mean: np.ndarray
    steady_std: np.ndarray
    steady_rms: np.ndarray
    steady_frames: int
    converged: bool
    status: str


def summarize(trace: ServoTrace, setup: ServoSetup, *, steady_frames: int | None = None,
              tolerance=TOLERANCE, measured: bool = False):
    """:class:`ServoSummary` of a run (a list for a batch), from the true error (or the
    measured one with ``measured=True``). Default steady state: the last 40 % of the frames."""
    if np.ndim(trace.status) == 2:
        return [summarize(_unbatch(trace, i), setup, steady_frames=steady_frames,
                          tolerance=tolerance, measured=measured)
                for i in range(np.shape(trace.status)[0])]
    e = np.asarray(trace.measured if measured else trace.error, float)
    n = e.shape[0]
    k = max(2, int(0.4 * n)) if steady_frames is None else int(steady_frames)
    if not 2 <= k <= n:
        raise ValueError(f"steady_frames must be in [2, {n}], got {k}")
    within = np.all(np.abs(e) < np.asarray(tolerance, float), axis=-1)
    outside = np.flatnonzero(~within)
    settle = 0 if outside.size == 0 else int(outside[-1]) + 1
    settle = -1 if settle >= n else settle
    tail = e[-k:]
    message = status_message(trace, setup)
    return ServoSummary(
        settle_frame=settle,
        settle_time=float("nan") if settle < 0 else settle * setup.dt,
        final=e[-1],
        steady_mean=tail.mean(axis=0),
        steady_std=tail.std(axis=0, ddof=1),
        steady_rms=np.sqrt(np.mean(tail**2, axis=0)),
        steady_frames=k,
        converged=bool(settle >= 0 and message == "ok"),
        status=message,
    )
