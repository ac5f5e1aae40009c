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
import math
import warnings

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from .._pose import Pose, wrap_angle
from ..estimate._phase import OK as _ESTIMATE_OK
from ..estimate._phase import EstimatorConfig, _estimate_batch, with_band_window
from ..layout import HPCode
from ._control import Controller, command
from ._robot import Stage, as_float, rotation, stage_displacement, stage_step
from ._scene import Microscope, render_windows

OK = 0
ESTIMATE_FAILED = 1  # the fine estimator's status was not ok, or its result not finite
JUMP = 2  # a measured centre moved more than jump_fraction × period since the last frame
OUT_OF_VIEW = 3  # a code's square (with the margin) crosses the frame edge
STATUS_NAMES = {OK: "ok", ESTIMATE_FAILED: "estimate-failed", JUMP: "jump",
                OUT_OF_VIEW: "out-of-view"}
_REASONS = {
    ESTIMATE_FAILED: "its phase estimate failed",
    JUMP: "its measured centre jumped by more than {jf:g} of a period between frames "
          "(too fast for the phase method: a period slip)",
    OUT_OF_VIEW: "it left the field of view (its square with a {m:g}-module margin crosses "
                 "the {c}×{r} px frame edge)",
}

# incremented each time the loop body is traced (compiled): a test hook, no other use
_TRACES = [0]


class ServoWarning(UserWarning):
    """A simulated servo run stopped early (a code lost); the message says where and why."""


class ServoError(RuntimeError):
    """Raised by :func:`simulate` with ``throw=True`` when a run stopped early."""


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
    """World pose of ``rel`` (µm, µm, rad) given in the axes of ``pose``."""
    p = pose[:2] + rotation(pose[2]) @ rel[:2]
    return jnp.stack([p[0], p[1], pose[2] + rel[2]])


def relative(p1, p2, scale=1.0):
    """Pose of p2 in the axes of p1: (R(−θ₁)·(p₂ − p₁)·scale, wrap(θ₂ − θ₁))."""
    d = rotation(-p1[2]) @ (p2[:2] - p1[:2]) * scale
    return jnp.stack([d[0], d[1], wrap_angle(p2[2] - p1[2])])


def _inside(pose, pixel_period, n_modules, margin, rows, cols):
    """True where a code's square (plus ``margin`` modules) lies inside the frame."""
    h = (n_modules / 2 + margin) * pixel_period / 2
    ex = h * (jnp.abs(jnp.cos(pose[..., 2])) + jnp.abs(jnp.sin(pose[..., 2])))
    x, y = pose[..., 0], pose[..., 1]
    return (x - ex >= 0) & (x + ex <= cols - 1) & (y - ex >= 0) & (y + ex <= rows - 1)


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
        ox = jnp.clip(jnp.round(carry.prev[:, 0]).astype(jnp.int32) - s_win // 2, 0,
                      cols - s_win)
        oy = jnp.clip(jnp.round(carry.prev[:, 1]).astype(jnp.int32) - s_win // 2, 0,
                      rows - s_win)
        origin = jnp.stack([ox, oy], axis=-1)
        images = render_windows(mic, codes, truth, origin, k_img)
        oxf, oyf = ox.astype(dtype), oy.astype(dtype)
        rough = Pose(carry.prev[:, 0] - oxf, carry.prev[:, 1] - oyf, carry.prev[:, 2])
        est = _measure(images, rough, carry.period_px, jnp.ones(2, dtype), setup.n_modules,
                       estimator)
        meas = jnp.stack([est.pose.x + oxf, est.pose.y + oyf, est.pose.theta], axis=-1)

        # per-code checks; a lost code keeps its last good pose (nothing non-finite flows on)
        finite = jnp.all(jnp.isfinite(meas), axis=-1) & jnp.isfinite(est.pixel_period)
        jump = jnp.hypot(meas[:, 0] - carry.prev[:, 0], meas[:, 1] - carry.prev[:, 1])
        inside = _inside(meas, est.pixel_period, setup.n_modules, setup.margin, rows, cols)
        fresh = jnp.where(
            ~finite | (est.status != _ESTIMATE_OK), ESTIMATE_FAILED,
            jnp.where(~inside, OUT_OF_VIEW,
                      jnp.where(jump > setup.jump_fraction * carry.period_px, JUMP, OK)),
        ).astype(jnp.int32)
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
    if not bool(_inside(np.asarray(pose_px), pixel_period, n_modules, margin, rows, cols)):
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
