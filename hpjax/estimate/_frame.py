"""Per-frame measurement of codes from rough poses: windows, fine estimate, frame checks.

What a tracker and a closed loop do with every frame, in one place (pure, static shapes,
jit/vmap/scan-able):

1. :func:`window_origins`: an S×S window's top-left pixel (col, row) around each rough centre,
   as :func:`hpjax.estimate.extract_snapshot` places it, clamped so that the window stays inside
   the frame; :func:`cut_windows` cuts them from a frame on the device;
2. :func:`measure_windows`: the batched fine phase estimator on the windows, its poses moved back
   to frame coordinates, with the motion since the rough pose and whether the code (with a
   margin) is inside the frame (:func:`code_inside`);
3. :func:`first_failure`: a per-code :class:`FrameStatus` from checks in priority order.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int

from .._pose import Pose, wrap_angle
from .._status import status_index
from ._phase import PhaseEstimate, _estimate_batch


class FrameStatus(eqx.Enumeration):
    """Status of one code in one frame (the vocabulary of the Tracker and the servo loop).

    Results store the item's index (``int32``; ok = 0): :data:`FRAME_STATUS_NAMES` names it.
    """

    ok = "measured"
    estimate_failed = "the fine estimator's status was not ok, or its result not finite"
    jump = "moved or turned more than the thresholds since the last frame (a period slip)"
    out_of_frame = "the code, with its margin, is not inside the frame"
    signal_lost = "its spectral peak fell below the set fraction of its value at seeding"
    empty = "an unused marker slot"


FRAME_STATUS_NAMES: dict[int, str] = {
    status_index(getattr(FrameStatus, name)): name.replace("_", "-")
    for name in ("ok", "estimate_failed", "jump", "out_of_frame", "signal_lost", "empty")
}
"""Index of each :class:`FrameStatus` item → its name ("ok", "estimate-failed", …)."""


def status_code(item) -> int:
    """The ``int32`` index stored in results for a :class:`FrameStatus` item."""
    return status_index(item)


def first_failure(checks: Sequence[tuple[Bool[Array, "..."], object]]) -> Int[Array, "..."]:
    """The status of the first failing check, ``ok`` where none fails.

    ``checks``: ``(failed, FrameStatus item)`` pairs in priority order, ``failed`` boolean
    arrays of one shape. Returns the statuses' ``int32`` indices.
    """
    conditions = [jnp.asarray(failed) for failed, _ in checks]
    codes = [status_code(item) for _, item in checks]
    return jnp.select(conditions, codes, status_code(FrameStatus.ok)).astype(jnp.int32)


def code_inside(pose: Pose, pixel_period, n_modules: int, margin: float,
                shape: tuple[int, int]) -> Bool[Array, "..."]:
    """True where the code square plus ``margin`` modules lies inside a (rows, cols) frame.

    The half-extent of the rotated square along each image axis is
    ``(N/2 + margin)·λ_px/2·(|cos θ| + |sin θ|)``; pixel centres span [0, cols − 1].
    """
    rows, cols = shape
    h = (n_modules / 2 + margin) * pixel_period / 2
    ex = h * (jnp.abs(jnp.cos(pose.theta)) + jnp.abs(jnp.sin(pose.theta)))
    x, y = pose.x, pose.y
    return (x - ex >= 0) & (x + ex <= cols - 1) & (y - ex >= 0) & (y + ex <= rows - 1)


def window_origins(x, y, size: int, shape: tuple[int, int]) -> tuple[Array, Array]:
    """Top-left (col, row) of S×S windows centred on (x, y) (px), kept inside the frame."""
    rows, cols = shape
    ox = jnp.clip(jnp.round(x).astype(jnp.int32) - size // 2, 0, cols - size)
    oy = jnp.clip(jnp.round(y).astype(jnp.int32) - size // 2, 0, rows - size)
    return ox, oy


def cut_windows(frame: Array, ox: Array, oy: Array, size: int) -> Array:
    """(M, S, S) windows of ``frame`` at origins (col ``ox``, row ``oy``), in its dtype."""
    return jax.vmap(lambda r, c: jax.lax.dynamic_slice(frame, (r, c), (size, size)))(oy, ox)


class WindowMeasurement(eqx.Module):
    """Fine estimates of M windows, in frame coordinates.

    Attributes
    ----------
    pose : measured pose in the frame (px, rad).
    estimate : the estimator's own result (window coordinates, statuses, quality).
    jump : distance (px) between the rough centre and the measured one.
    turn : |measured θ − rough θ| (rad), wrapped.
    inside : the measured code, with its margin, lies inside the frame.
    """

    pose: Pose
    estimate: PhaseEstimate
    jump: Float[Array, " M"]
    turn: Float[Array, " M"]
    inside: Bool[Array, " M"]


def measure_windows(
    windows: Float[Array, "M S S"],
    ox: Int[Array, " M"],
    oy: Int[Array, " M"],
    rough: Pose,
    pixel_period: Float[Array, " M"],
    sign: Float[Array, " M"],
    n_modules: int,
    config,
    *,
    frame_shape: tuple[int, int],
    margin: float = 1.0,
    estimator: Callable = _estimate_batch,
) -> WindowMeasurement:
    """Measure codes in windows cut (or rendered) at origins (col ``ox``, row ``oy``).

    ``rough`` is in frame coordinates (px, rad); ``estimator`` has the signature of the batched
    fine estimator (snapshots, rough, pixel period, sign, N, config) → :class:`PhaseEstimate`.
    """
    dtype = windows.dtype
    oxf, oyf = ox.astype(dtype), oy.astype(dtype)
    local = Pose(rough.x - oxf, rough.y - oyf, rough.theta)
    est = estimator(windows, local, pixel_period, sign, n_modules, config)
    pose = Pose(est.pose.x + oxf, est.pose.y + oyf, est.pose.theta)
    return WindowMeasurement(
        pose=pose,
        estimate=est,
        jump=jnp.hypot(pose.x - rough.x, pose.y - rough.y),
        turn=jnp.abs(wrap_angle(pose.theta - rough.theta)),
        inside=code_inside(pose, est.pixel_period, n_modules, margin, frame_shape),
    )
