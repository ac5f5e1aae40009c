"""The closed assembly loop as one ``jax.lax.scan``: render, measure, control, move.

The published experiment (André et al., IEEE T-ASE 2022): two glass chips each carry an HP code;
a stick-slip robot moves the upper chip (code 2) until the pose of code 2 in the axes of code 1
equals a desired offset d (680 µm = 17 periods of 40 µm along x). Every frame of
:func:`servo_loop`:

1. the true world pose of code 2 follows from the stage joints (plus stage jitter); the camera
   has moved by the common-mode vibration and drift;
2. each code's S×S window is placed around its *previous* measured pose and rendered with the
   hpjax renderer (both codes drawn, sensor noise);
3. both windows are measured by one batched call of the fine phase estimator, the rough poses
   being the previous measurements (a code must move less than about a quarter period per
   frame: the phase fixes the lattice position modulo one period);
4. the measured task error ê = pose(code 2 in code-1 axes) − d, with code 1 measured in this
   frame ("every frame") or in frame 0 only ("once");
5. the command q̇ = J⁻¹(q̂)·sat(−γ·L⁺·ê) is sent; with ``latency = 1`` it acts during the next
   frame interval (image integration and processing take a frame).

Each frame gets a status: a code whose estimate fails, whose measured centre jumps more than
``jump_fraction`` of a period (a period slip), or whose square (with a margin) leaves the frame
stops the servo (zero command from then on; the status stays set) — trajectories stay finite and
:func:`simulate` reports the frame and reason. Bad settings raise ``ValueError`` up front
(:func:`check_setup`).
"""

from __future__ import annotations

import dataclasses
import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from .._pose import Pose, wrap_angle
from ..estimate._frame import (
    FRAME_STATUS_NAMES,
    FrameStatus,
    first_failure,
    measure_windows,
    status_code,
    window_origins,
)
from ..estimate._phase import OK as _ESTIMATE_OK
from ..estimate._phase import EstimatorConfig, _estimate_batch, with_band_window
from ..layout import HPCode
from ._control import Controller, command
from ._robot import Stage, as_float, stage_displacement, stage_step
from ._scene import Microscope, render_windows

# the per-frame vocabulary shared with the Tracker (:class:`hpjax.estimate.FrameStatus`)
OK = status_code(FrameStatus.ok)
ESTIMATE_FAILED = status_code(FrameStatus.estimate_failed)  # estimate not ok or not finite
JUMP = status_code(FrameStatus.jump)  # a centre moved more than jump_fraction × period
OUT_OF_VIEW = status_code(FrameStatus.out_of_frame)  # a code's square (+ margin) leaves the frame
STATUS_NAMES = {k: FRAME_STATUS_NAMES[k] for k in (OK, ESTIMATE_FAILED, JUMP, OUT_OF_VIEW)}
# incremented each time the loop body is traced (compiled): a test hook, no other use
_TRACES = [0]


def _arr(default):
    return eqx.field(converter=as_float, default=default)


def _fast_estimator() -> EstimatorConfig:
    # one pass of each kind: from a rough pose a frame old (≪ 0.1 px off) it measures what the
    # default (two passes of each kind, two iterations) does within 2 % of the noise std, at
    # ¼ of the cost (measured on these 6.15 px-period images)
    return EstimatorConfig(passes=1, symmetric_passes=1, iterations=1)


class ServoSetup(eqx.Module):
    """Everything a simulated assembly run needs (static fields: shapes and options).

    Attributes
    ----------
    microscope, stage, controller : see :class:`Microscope`, :class:`Stage`,
        :class:`Controller`.
    reference : image pose of code 1 at t = 0 before vibration (px, px, rad).
    offset : desired offset d of code 2 in code-1 axes (µm, µm, rad); published: 680 µm along x.
    scale_filter : κ ∈ (0, 1], constant of the running mean of the measured pixel size
        ŝ ← ŝ + κ·(s_frame − ŝ) (1: each frame's own). The pixel size multiplies the 680 µm
        offset, so its per-frame noise (≈ 2e-5) would add ≈ 15 nm to ê_x.
    n_frames : frames of the loop. Static.
    dt : frame period Δt (s). Static.
    latency : frames between an image and the motion its command causes (0 or 1). Static.
    n_modules, period : N and λ (µm) of both codes (IDs 1 and 2). Static.
    estimator : options of the fine estimator. Static.
    jump_fraction : largest accepted motion of a measured centre per frame (in periods). Static.
    margin : modules of margin around a code that must stay inside the frame. Static.
    seed_error : error (px, px, rad) of the rough poses for frame 0, standing for the coarse
        finder detection that starts a real run. Static.
    """

    microscope: Microscope = eqx.field(default_factory=Microscope)
    stage: Stage = eqx.field(default_factory=Stage)
    controller: Controller = eqx.field(default_factory=Controller)
    reference: Float[Array, "3"] = _arr((267.3, 241.6, 0.012))
    offset: Float[Array, "3"] = _arr((680.0, 0.0, 0.0))
    scale_filter: Float[Array, ""] = _arr(0.1)
    n_frames: int = eqx.field(static=True, default=500)
    dt: float = eqx.field(static=True, default=0.04)
    latency: int = eqx.field(static=True, default=1)
    n_modules: int = eqx.field(static=True, default=33)
    period: float = eqx.field(static=True, default=40.0)
    estimator: EstimatorConfig = eqx.field(static=True, default_factory=_fast_estimator)
    jump_fraction: float = eqx.field(static=True, default=0.35)
    margin: float = eqx.field(static=True, default=1.0)
    seed_error: tuple[float, float, float] = eqx.field(static=True, default=(0.25, -0.2, 2e-3))

    @property
    def codes(self) -> tuple[HPCode, HPCode]:
        """Code 1 (on the fixed lower chip, ID 1) and code 2 (on the moving upper chip, ID 2)."""
        return (HPCode(self.n_modules, self.period, marker_id=1),
                HPCode(self.n_modules, self.period, marker_id=2))

    @property
    def pixel_period(self) -> float:
        """Nominal lattice period in the image (px)."""
        return self.period / self.microscope.pixel_size

    def replace(self, **changes) -> ServoSetup:
        """A copy with some fields changed (``dataclasses.replace``)."""
        return dataclasses.replace(self, **changes)


class ServoTrace(eqx.Module):
    """Per-frame record of a run (leading ``(B,)`` batch axis when batched).

    Attributes
    ----------
    time : frame time (s).
    error : true task error (µm, µm, rad): the real pose of code 2 in code-1 axes minus d.
    measured : measured task error ê (µm, µm, rad), what the controller used.
    velocity : commanded task velocity v (µm/s, µm/s, rad/s).
    joints : true joint position q (µm, µm, rad).
    image_pose : true image pose of each code (px, px, rad), (T, 2, 3).
    measured_pose : measured image pose of each code (px, px, rad), (T, 2, 3).
    vibration : common-mode camera vibration (µm, µm, rad).
    status : 0 while servoing; once a code is lost, the reason (``STATUS_NAMES``), kept.
    code_status : that frame's check of each code (0 ok), (T, 2).
    lost_code : 0, or the code (1, 2) whose loss stopped the servo.
    every_frame : whether code 1 was measured every frame (else once, in frame 0).
    """

    time: Float[Array, "*B T"]
    error: Float[Array, "*B T 3"]
    measured: Float[Array, "*B T 3"]
    velocity: Float[Array, "*B T 3"]
    joints: Float[Array, "*B T 3"]
    image_pose: Float[Array, "*B T 2 3"]
    measured_pose: Float[Array, "*B T 2 3"]
    vibration: Float[Array, "*B T 3"]
    status: Int[Array, "*B T"]
    code_status: Int[Array, "*B T 2"]
    lost_code: Int[Array, "*B T"]
    every_frame: Bool[Array, "*B"]


def compose(pose, rel):
    """World pose of ``rel`` (µm, µm, rad) given in the axes of ``pose`` ((3,) arrays)."""
    return Pose.from_array(pose).compose(Pose.from_array(rel)).as_array()


def relative(p1, p2, scale=1.0):
    """Pose of p2 in the axes of p1 ((3,) arrays): (R(−θ₁)·(p₂ − p₁)·scale, wrap(θ₂ − θ₁))."""
    return Pose.from_array(p1).relative(Pose.from_array(p2), scale).as_array()


@functools.partial(jax.custom_jvp, nondiff_argnums=(4, 5))
def _measure(snapshots, rough, pixel_period, sign, n_modules, config):
    """The batched fine estimator, with a NaN-free derivative.

    The estimator's own forward-mode derivative can be NaN: its plane fit takes |z| and
    arg z of the band-passed field, which is exactly 0 at a few pixels far from the code
    (rounding level, masked out with weight 0, but 0·NaN = NaN). The derivative here is the
    central difference of the estimator along the tangent (inputs moved by ≤ 1e-3 DN and
    ≤ 1e-6 px: linear to ~1e-6 relative in float64).
    """
    return _estimate_batch(snapshots, rough, pixel_period, sign, n_modules, config)


@_measure.defjvp
def _measure_jvp(n_modules, config, primals, tangents):
    snaps, rough, pp, sign = primals
    d_snaps, d_rough, d_pp, _ = tangents
    out = _estimate_batch(snaps, rough, pp, sign, n_modules, config)
    tiny = jnp.finfo(snaps.dtype).tiny
    img_scale = jnp.max(jnp.abs(d_snaps)) / 1e-3
    pose_scale = jnp.max(jnp.abs(jnp.stack([d_rough.x, d_rough.y, d_rough.theta, d_pp]))) / 1e-6
    eps = 1.0 / jnp.maximum(jnp.maximum(img_scale, pose_scale), tiny)

    def moved(h):
        r = Pose(rough.x + h * d_rough.x, rough.y + h * d_rough.y,
                 rough.theta + h * d_rough.theta)
        return _estimate_batch(snaps + h * d_snaps, r, pp + h * d_pp, sign, n_modules, config)

    plus, minus = moved(eps), moved(-eps)

    def diff(a, b, o):
        if jnp.issubdtype(o.dtype, jnp.floating):
            return (a - b) / (2 * eps)
        return np.zeros(o.shape, jax.dtypes.float0)

    return out, jax.tree.map(diff, plus, minus, out)


class _Carry(eqx.Module):
    q: Array
    q_hat: Array
    u_prev: Array
    prev: Array  # (2, 3) last good measured image poses
    period_px: Array  # (2,) last good pixel periods
    ref: Array  # (3,) code 1 as measured in frame 0
    ref_period: Array
    scale: Array  # running mean of the measured pixel size (µm/px)
    status: Array
    lost: Array
    frame: Array


def servo_loop(setup: ServoSetup, initial_error, every_frame, key) -> ServoTrace:
    """One closed-loop run (pure, static shapes, jit/vmap/jvp-able; not checked: see
    :func:`simulate`).

    Parameters
    ----------
    initial_error : task error (µm, µm, rad) at t = 0; code 2 starts at d ⊕ e₀ from code 1.
    every_frame : bool; measure code 1 in every frame (else in frame 0 only).
    key : PRNG key (vibration, stage noise, sensor noise).
    """
    mic, stage, ctrl = setup.microscope, setup.stage, setup.controller
    dtype = setup.offset.dtype
    n, dt = setup.n_frames, setup.dt
    s_win = mic.window
    rows, cols = mic.frame_shape
    codes = setup.codes
    lam_px = setup.pixel_period
    try:  # the estimator runs inside this jit: size its spectral windows from the period
        estimator = with_band_window(setup.estimator, s_win, 0.8 * float(lam_px))
    except (TypeError, jax.errors.ConcretizationTypeError):
        estimator = setup.estimator  # traced period: whole-spectrum windows
    every_frame = jnp.asarray(every_frame, bool)
    initial_error = jnp.asarray(initial_error, dtype)

    k_vib, k_loop = jax.random.split(key)
    vib = mic.vibration(n, dt, k_vib)
    times = jnp.arange(n, dtype=dtype) * dt
    x1 = mic.to_world(setup.reference, jnp.zeros(2, dtype), mic.rotation)
    x2_start = compose(x1, setup.offset + initial_error)

    def image_poses(x2w, c, phi):
        return jnp.stack([mic.to_image(x1, c, phi), mic.to_image(x2w, c, phi)])

    c0, phi0 = mic.camera_motion(times[0], vib[0])
    seed = image_poses(x2_start, c0, phi0) + jnp.asarray(setup.seed_error, dtype)[None]
    zeros3 = jnp.zeros(3, dtype)
    init = _Carry(q=zeros3, q_hat=zeros3, u_prev=zeros3, prev=seed,
                  period_px=jnp.full(2, lam_px, dtype), ref=seed[0],
                  ref_period=jnp.asarray(lam_px, dtype),
                  scale=jnp.asarray(mic.pixel_size, dtype), status=jnp.zeros((), jnp.int32),
                  lost=jnp.zeros((), jnp.int32), frame=jnp.zeros((), jnp.int32))

    def body(carry: _Carry, xs):
        _TRACES[0] += 1  # trace time only
        t, vib_t, k = xs
        k_jit, k_img, k_stage = jax.random.split(k, 3)
        c, phi = mic.camera_motion(t, vib_t)
        jitter = stage.jitter * jax.random.normal(k_jit, (3,), dtype)
        x2w = x2_start + stage_displacement(stage, carry.q) + jitter
        truth = image_poses(x2w, c, phi)

        # each code's window around its previous measurement, kept inside the frame
        prev = Pose.from_array(carry.prev)
        ox, oy = window_origins(prev.x, prev.y, s_win, (rows, cols))
        images = render_windows(mic, codes, truth, jnp.stack([ox, oy], axis=-1), k_img)
        m = measure_windows(images, ox, oy, prev, carry.period_px, jnp.ones(2, dtype),
                            setup.n_modules, estimator, frame_shape=(rows, cols),
                            margin=setup.margin, estimator=_measure)
        est = m.estimate
        meas = m.pose.as_array()

        # per-code checks; a lost code keeps its last good pose (nothing non-finite flows on)
        finite = jnp.all(jnp.isfinite(meas), axis=-1) & jnp.isfinite(est.pixel_period)
        fresh = first_failure([
            (~finite | (est.status != _ESTIMATE_OK), FrameStatus.estimate_failed),
            (~m.inside, FrameStatus.out_of_frame),
            (m.jump > setup.jump_fraction * carry.period_px, FrameStatus.jump),
        ])
        good = fresh == OK
        meas = jnp.where(good[:, None], meas, carry.prev)
        period_px = jnp.where(good, est.pixel_period, carry.period_px)
        watched = jnp.stack([every_frame | (carry.frame == 0), jnp.ones((), bool)])
        code_status = jnp.where(watched, fresh, OK).astype(jnp.int32)
        first = jnp.where(code_status[0] != OK, code_status[0], code_status[1])
        which = jnp.where(code_status[0] != OK, 1, jnp.where(code_status[1] != OK, 2, 0))
        held = carry.status != OK
        status = jnp.where(held, carry.status, first).astype(jnp.int32)
        lost = jnp.where(held, carry.lost, which).astype(jnp.int32)
        ok = status == OK

        # measured task error: code 1 from this frame, or from frame 0
        first_frame = carry.frame == 0
        ref = jnp.where(first_frame, meas[0], carry.ref)
        ref_period = jnp.where(first_frame, period_px[0], carry.ref_period)
        m1 = jnp.where(every_frame, meas[0], ref)
        pp1 = jnp.where(every_frame, period_px[0], ref_period)
        s_frame = 0.5 * (setup.period / pp1 + setup.period / period_px[1])
        s_hat = jnp.where(first_frame, s_frame,
                          carry.scale + setup.scale_filter * (s_frame - carry.scale))
        e_hat = relative(m1, meas[1], s_hat) - setup.offset
        e_hat = e_hat.at[2].set(wrap_angle(e_hat[2]))
        e_true = relative(x1, x2w) - setup.offset
        e_true = e_true.at[2].set(wrap_angle(e_true[2]))

        qdot, v = command(ctrl, e_hat, m1[2] + ctrl.camera_rotation, carry.q_hat)
        qdot = jnp.where(ok, qdot, 0.0)
        v = jnp.where(ok, v, 0.0)
        applied = carry.u_prev if setup.latency else qdot
        applied = jnp.where(ok, applied, 0.0)  # a lost code stops the stage at once
        q, q_hat = stage_step(stage, carry.q, carry.q_hat, applied, dt, k_stage)

        new = _Carry(q=q, q_hat=q_hat, u_prev=qdot, prev=meas, period_px=period_px, ref=ref,
                     ref_period=ref_period, scale=s_hat, status=status, lost=lost,
                     frame=carry.frame + 1)
        row = (t, e_true, e_hat, v, carry.q, truth, meas, vib_t, status, code_status, lost)
        return new, row

    keys = jax.random.split(k_loop, n)
    _, rows_ = jax.lax.scan(body, init, (times, vib, keys))
    t, e_true, e_hat, v, q, truth, meas, vib_out, status, code_status, lost = rows_
    return ServoTrace(time=t, error=e_true, measured=e_hat, velocity=v, joints=q,
                      image_pose=truth, measured_pose=meas, vibration=vib_out, status=status,
                      code_status=code_status, lost_code=lost, every_frame=every_frame)
