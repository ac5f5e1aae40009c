"""Frame-to-frame tracking of HP codes: one compiled step per frame, ``lax.scan``-able.

A :class:`Tracker` is seeded by a full :func:`hpjax.detect` on a first frame. Each later frame is
measured by one jit-compiled, static-shaped step (:func:`track_step`):

1. the rough pose of every marker is its last good pose;
2. an S×S snapshot around it is cut on the device with ``jax.lax.dynamic_slice`` (its origin
   clamped so that it stays inside the frame) and converted to the estimator's float dtype;
3. one batched call of the fine phase estimator (``hpjax.estimate_phase``'s vmapped core)
   measures all
   markers at once;
4. the poses are moved back to frame coordinates and checked: a marker is *lost* when the
   estimator's status is not ok, when it moved more than a threshold since the last frame, when
   its code (with a module of margin) leaves the frame, or when its spectral peak fell below a
   fraction of its peak at seeding. A lost marker keeps its last good pose and stays lost.

Inside ``jit``/``scan`` nothing can re-detect a lost marker (the coarse finder search runs on the
host), so in :meth:`Tracker.run` (and :func:`track_run`) lost markers stay lost, with their
status, until the host re-seeds them (:meth:`Tracker.redetect`). :meth:`Tracker.update`, the
host loop, does that itself: when a marker is lost it runs :func:`hpjax.detect` on that frame,
matches the found codes to the lost slots by ID and nearest position, and measures the frame
again from the re-seeded state.

Inter-frame motion must stay below half a pixel period (λ_px/2) along the lattice (a quarter is
comfortable): the phase method resolves the lattice position modulo one period from the rough
pose, so a larger step would be measured one period off (``max_jump`` flags steps above
0.35 λ_px by default).

The phase method is that of André et al., IEEE T-ASE 2022 (see ``hpjax.estimate_phase``).
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Bool, Float, Int, Shaped

from .._pose import Pose
from .._status import status_names
from ..estimate._frame import (
    FRAME_STATUS_NAMES,
    FrameStatus,
    code_inside,
    cut_windows,
    first_failure,
    measure_windows,
    status_code,
    window_origins,
)
from ..estimate._phase import OK as _ESTIMATE_OK
from ..estimate._phase import EstimatorConfig

# per-marker status of a tracking step: the indices of :class:`FrameStatus`
TRACK_OK = status_code(FrameStatus.ok)
LOST_ESTIMATE = status_code(FrameStatus.estimate_failed)
LOST_JUMP = status_code(FrameStatus.jump)
LOST_OUT_OF_FRAME = status_code(FrameStatus.out_of_frame)
LOST_SIGNAL = status_code(FrameStatus.signal_lost)
EMPTY = status_code(FrameStatus.empty)
TRACK_STATUS_NAMES = FRAME_STATUS_NAMES

# incremented each time the step is traced (compiled): a test hook, no other use
_TRACES = [0]


class TrackSpec(eqx.Module):
    """Static description of a tracking problem (every field is static: shapes and options).

    Attributes
    ----------
    frame_shape : (rows, cols) of the frames (px).
    snapshot : snapshot size S (px), even.
    n_markers : number of marker slots M.
    n_modules : N of the tracked codes (one N per tracker).
    dtype : float dtype of the estimator ("float32" or "float64"); frames of any numeric dtype
        are converted to it on the device (only the snapshots are converted).
    config : options of the fine estimator.
    max_jump : largest accepted motion (px) of a code centre between its last good pose and its
        measurement; None: ``jump_fraction`` × its pixel period.
    jump_fraction : see ``max_jump`` (default 0.35: motion must stay below λ_px/2 anyway).
    max_rotation : largest accepted rotation (rad) between last good pose and measurement.
    min_power_ratio : a marker is lost when its spectral peak power falls below this fraction
        of its value at the first step after seeding (a code blanked, covered or defocused).
    margin : modules of margin around the code that must lie inside the frame.
    """

    frame_shape: tuple[int, int] = eqx.field(static=True)
    snapshot: int = eqx.field(static=True)
    n_markers: int = eqx.field(static=True)
    n_modules: int = eqx.field(static=True)
    dtype: str = eqx.field(static=True, default="float64")
    config: EstimatorConfig = eqx.field(static=True, default_factory=EstimatorConfig)
    max_jump: float | None = eqx.field(static=True, default=None)
    jump_fraction: float = eqx.field(static=True, default=0.35)
    max_rotation: float = eqx.field(static=True, default=0.1)
    min_power_ratio: float = eqx.field(static=True, default=0.25)
    margin: float = eqx.field(static=True, default=1.0)


class TrackState(eqx.Module):
    """Array state of a tracker (M marker slots).

    Attributes
    ----------
    pose : last good pose of each marker in frame coordinates (px, rad).
    pixel_period : last good lattice period (px).
    sign : +1 for bright dots, −1 for dark dots.
    marker_id : decoded ID of each slot (−1 for an empty slot).
    status : 0 while tracked; once lost, the reason (``TRACK_STATUS_NAMES``), kept until the
        host re-seeds the slot.
    ref_power : peak power at the first step after seeding (NaN until measured).
    period : the codes' period λ (physical units), for the pixel size λ / pixel period.
    frame : number of steps taken.
    """

    pose: Pose
    pixel_period: Float[Array, " M"]
    sign: Float[Array, " M"]
    marker_id: Int[Array, " M"]
    status: Int[Array, " M"]
    ref_power: Float[Array, " M"]
    period: Float[Array, ""]
    frame: Int[Array, ""]


class TrackResult(eqx.Module):
    """Per-frame result of a tracking step (batched ``(T, M)`` when stacked by a scan).

    Attributes
    ----------
    pose : pose of each marker in frame coordinates (px, rad); the last good pose when lost.
    pixel_size : λ / pixel period (physical units per px).
    pixel_period : lattice period (px).
    status : 0 when tracked in this frame, else a code of ``TRACK_STATUS_NAMES``.
    estimator_status : the fine estimator's own status (``hpjax.estimate.STATUS_NAMES``).
    peak_power : fraction of the snapshot's AC spectral energy in the fundamental bands.
    residual_rms : largest weighted rms phase residual of the plane fits (rad).
    jump : distance (px) between the last good centre (the rough one) and the measured one.
    reseeded : True where :meth:`Tracker.update` re-seeded the slot from a detection in this
        frame (always False from the pure step).
    marker_id : decoded ID of each slot (−1 for an empty slot).
    """

    pose: Pose
    pixel_size: Float[Array, "*T M"]
    pixel_period: Float[Array, "*T M"]
    status: Int[Array, "*T M"]
    estimator_status: Int[Array, "*T M"]
    peak_power: Float[Array, "*T M"]
    residual_rms: Float[Array, "*T M"]
    jump: Float[Array, "*T M"]
    reseeded: Bool[Array, "*T M"]
    marker_id: Int[Array, "*T M"]

    @property
    def status_names(self) -> np.ndarray:
        """The status of each marker as a name ("ok", "jump", …; see :class:`FrameStatus`)."""
        return status_names(self.status, TRACK_STATUS_NAMES)

    def __repr__(self) -> str:
        status = np.asarray(self.status)
        if status.ndim != 1:
            names = self.status_names
            counts = {n: int(np.sum(names == n)) for n in dict.fromkeys(names.ravel())}
            return (f"TrackResult({status.shape[0]} frames × {status.shape[-1]} markers, "
                    f"ids={np.asarray(self.marker_id)[-1].tolist()}, statuses {counts})")
        rows = [f"id {int(i):d}: x {float(x):.4f} px, y {float(y):.4f} px, "
                f"θ {float(t):.6f} rad, pixel size {float(s):.6g}, {n}"
                for i, x, y, t, s, n in zip(np.asarray(self.marker_id), np.asarray(self.pose.x),
                                            np.asarray(self.pose.y), np.asarray(self.pose.theta),
                                            np.asarray(self.pixel_size), self.status_names,
                                            strict=True)]
        return "TrackResult(" + "; ".join(rows) + ")"


def _step(spec: TrackSpec, state: TrackState, frame) -> tuple[TrackState, TrackResult]:
    """The body of one tracking step (pure, static shapes)."""
    dtype = jnp.dtype(spec.dtype)
    rows, cols = spec.frame_shape
    s = spec.snapshot
    if frame.shape != (rows, cols):  # static check (shapes are static under jit)
        raise ValueError(f"frame must have shape {spec.frame_shape}, got {frame.shape}")
    if not (jnp.issubdtype(frame.dtype, jnp.floating) or jnp.issubdtype(frame.dtype, jnp.integer)
            or frame.dtype == jnp.bool_):
        raise ValueError(f"frame must be a real numeric array, got dtype {frame.dtype}")
    if s > rows or s > cols:  # small frame: pad (bottom/right, coordinates unchanged) with its mean
        frame = frame.astype(dtype)
        fill = jnp.mean(frame)
        frame = jnp.pad(frame, ((0, max(s - rows, 0)), (0, max(s - cols, 0))),
                        constant_values=fill)

    prev = state.pose  # the rough pose: the last good one
    finite = jnp.isfinite(prev.x) & jnp.isfinite(prev.y) & jnp.isfinite(prev.theta)
    rough = Pose(jnp.where(finite, prev.x, (cols - 1) / 2),
                 jnp.where(finite, prev.y, (rows - 1) / 2), jnp.where(finite, prev.theta, 0.0))
    ox, oy = window_origins(rough.x, rough.y, s, frame.shape)
    snaps = cut_windows(frame, ox, oy, s).astype(dtype)
    period_in = jnp.where(jnp.isfinite(state.pixel_period) & (state.pixel_period > 0),
                          state.pixel_period, 8.0).astype(dtype)
    m = measure_windows(snaps, ox, oy, rough, period_in, state.sign.astype(dtype),
                        spec.n_modules, spec.config, frame_shape=spec.frame_shape,
                        margin=spec.margin)
    est = m.estimate
    limit = (spec.jump_fraction * period_in if spec.max_jump is None
             else jnp.full_like(period_in, spec.max_jump))
    inside_pred = code_inside(rough, period_in, spec.n_modules, spec.margin, spec.frame_shape)
    weak = jnp.isfinite(state.ref_power) & (
        est.peak_power < spec.min_power_ratio * state.ref_power)
    fresh = first_failure([
        (~finite | ~inside_pred, FrameStatus.out_of_frame),
        (est.status != _ESTIMATE_OK, FrameStatus.estimate_failed),
        (~m.inside, FrameStatus.out_of_frame),
        ((m.jump > limit) | (m.turn > spec.max_rotation), FrameStatus.jump),
        (weak, FrameStatus.signal_lost),
    ])
    status = jnp.where(state.status != TRACK_OK, state.status, fresh).astype(jnp.int32)
    ok = status == TRACK_OK

    pose = Pose(jnp.where(ok, m.pose.x, prev.x), jnp.where(ok, m.pose.y, prev.y),
                jnp.where(ok, m.pose.theta, prev.theta))
    pixel_period = jnp.where(ok, est.pixel_period, state.pixel_period)
    ref_power = jnp.where(ok & ~jnp.isfinite(state.ref_power), est.peak_power, state.ref_power)
    new_state = TrackState(
        pose=pose,
        pixel_period=pixel_period,
        sign=state.sign,
        marker_id=state.marker_id,
        status=status,
        ref_power=ref_power,
        period=state.period,
        frame=state.frame + 1,
    )
    result = TrackResult(
        pose=pose,
        pixel_size=state.period / pixel_period,
        pixel_period=pixel_period,
        status=status,
        estimator_status=est.status,
        peak_power=est.peak_power,
        residual_rms=est.residual_rms,
        jump=m.jump,
        reseeded=jnp.zeros(status.shape, bool),
        marker_id=state.marker_id,
    )
    return new_state, result


def _traced_step(spec, state, frame):
    _TRACES[0] += 1  # runs at trace time only
    return _step(spec, state, frame)


@eqx.filter_jit
def _step_jit(spec, state, frame):
    return _traced_step(spec, state, frame)


@eqx.filter_jit
def _run_jit(spec, state, frames):
    return jax.lax.scan(lambda st, fr: _traced_step(spec, st, fr), state, frames)


def track_step(spec: TrackSpec, state: TrackState,
               frame: Shaped[ArrayLike, "rows cols"]) -> tuple[TrackState, TrackResult]:
    """One tracking step (pure, jit-compiled; one compilation per spec and frame dtype).

    Parameters
    ----------
    spec : static shapes and options (:class:`TrackSpec`).
    state : the state after the previous frame (:class:`TrackState`).
    frame : (rows, cols) image (DN), uint8/uint16/any integer or float dtype.

    Returns
    -------
    ``(new_state, result)``. Never raises for image content: lost markers get a status.
    """
    return _step_jit(spec, state, jnp.asarray(frame))


def track_run(spec: TrackSpec, state: TrackState,
              frames: Shaped[ArrayLike, "T rows cols"]) -> tuple[TrackState, TrackResult]:
    """Track a stack of frames under one ``jax.lax.scan`` (pure, jit-compiled).

    One compilation per spec, number of frames T and frame dtype. Lost markers stay lost for
    the rest of the stack (nothing can re-detect inside the scan); re-seed them on the host.

    Returns
    -------
    ``(final_state, results)`` with results stacked along a leading T axis.
    """
    frames = jnp.asarray(frames)
    if frames.ndim != 3:
        raise ValueError(f"frames must be a (T, rows, cols) stack, got shape {frames.shape}")
    return _run_jit(spec, state, frames)
