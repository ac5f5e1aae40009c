"""The host-side :class:`Tracker`: seeds from :func:`hpjax.detect`, steps, re-detects."""

from __future__ import annotations

import math
from collections.abc import Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._pose import Pose
from ..estimate._detect import detect, standard_snapshot_size
from ..estimate._marker import Marker
from ..estimate._phase import EstimatorConfig, with_band_window
from ._step import EMPTY, TRACK_OK, TrackResult, TrackSpec, TrackState, track_run, track_step


def _snapshot_for(marker: Marker) -> int:
    """The snapshot size ``detect`` picks for a code of this size (rotated, a module of margin)."""
    module = marker.period / marker.pixel_size / 2
    return standard_snapshot_size((marker.n_modules + 2) * module * math.sqrt(2))


def _pixel_period(marker: Marker) -> float:
    return float(marker.period / marker.pixel_size)


def _check_frame(frame, shape) -> np.ndarray | jax.Array:
    if not hasattr(frame, "shape"):
        frame = np.asarray(frame)
    if tuple(frame.shape) != tuple(shape):
        raise ValueError(f"frame must have shape {tuple(shape)} (rows, cols), got "
                         f"{tuple(frame.shape)}")
    dt = np.dtype(frame.dtype)
    if dt.kind not in "biuf":
        raise ValueError(f"frame must be a real numeric array, got dtype {dt}")
    return frame


class Tracker:
    """Jit-compiled frame-to-frame tracking of HP codes, for scripts.

    Each frame's poses are phase estimates (:func:`hpjax.estimate_phase`), as ``detect``'s
    without its last step: the step never refines, so it keeps its per-frame cost. Where the
    Cramér–Rao bound is wanted, refine chosen frames (``hpjax.refine(frame, tracker.markers(),
    camera)`` after :meth:`update`; ≈ 35 ms a marker of 33 modules at 4 px on one CPU core,
    after a first call that compiles).

    Parameters
    ----------
    markers : markers from :func:`hpjax.detect` on a first frame (those with status "ok" and
        the tracker's N are used); they seed the marker slots in order.
    frame_shape : (rows, cols) of every frame (px).
    n_modules : N of the tracked codes; None: the markers' N (they must agree).
    snapshot : snapshot size S (px, even, ≥ 16); None: the size ``detect`` uses for these codes.
    config : options of the fine estimator.
    max_markers : number of slots M ≥ the number of markers (default: that number); spare
        slots are empty and are filled by codes that a later re-detection finds.
    dtype : estimator dtype ("float32"/"float64"); None: JAX's default float.
    redetect : whether :meth:`update` re-detects lost markers.
    max_jump, jump_fraction, max_rotation, min_power_ratio, margin : see :class:`TrackSpec`.

    Attributes
    ----------
    spec : :class:`TrackSpec` (static shapes and options).
    state : :class:`TrackState` after the last frame.
    period : the codes' period λ (physical units).
    redetections : number of detections run by :meth:`update` and :meth:`redetect`.

    Examples
    --------
    >>> tracker = Tracker.from_detection(frames[0], period=6.0)   # doctest: +SKIP
    >>> for frame in frames:                                        # doctest: +SKIP
    ...     result = tracker.update(frame)   # one compiled step per frame
    >>> results = tracker.run(device_frames)  # lax.scan over a (T, rows, cols) stack

    The pure pieces are :func:`track_step` / :meth:`step` and :func:`track_run`.
    """

    def __init__(
        self,
        markers: Sequence[Marker],
        frame_shape: tuple[int, int],
        *,
        n_modules: int | None = None,
        snapshot: int | None = None,
        config: EstimatorConfig | None = None,
        max_markers: int | None = None,
        dtype=None,
        redetect: bool = True,
        max_jump: float | None = None,
        jump_fraction: float = 0.35,
        max_rotation: float = 0.1,
        min_power_ratio: float = 0.25,
        margin: float = 1.0,
    ):
        shape = tuple(int(v) for v in frame_shape)
        if len(shape) != 2 or min(shape) < 16:
            raise ValueError(f"frame_shape must be (rows, cols) ≥ 16 px, got {frame_shape!r}")
        bad = [type(m).__name__ for m in markers if not isinstance(m, Marker)]
        if bad:
            raise ValueError(f"markers must be hpjax.Marker objects (from detect), got {bad[0]}")
        markers = [m for m in markers if m.ok]
        if n_modules is not None:
            markers = [m for m in markers if m.n_modules == int(n_modules)]
        if not markers:
            raise ValueError("Tracker needs at least one marker with status 'ok'"
                             + (f" and N = {n_modules}" if n_modules is not None else ""))
        sizes = sorted({m.n_modules for m in markers})
        if len(sizes) > 1:
            raise ValueError(f"markers have several code sizes N = {sizes}; a Tracker tracks one "
                             "N: pass n_modules=")
        periods = {float(m.period) for m in markers}
        if len(periods) > 1:
            raise ValueError(f"markers were measured with different periods {sorted(periods)}")
        m_slots = len(markers) if max_markers is None else int(max_markers)
        if m_slots < 1:
            raise ValueError(f"max_markers must be ≥ 1, got {max_markers!r}")
        markers = markers[:m_slots]
        if snapshot is None:
            snapshot = max(int(m.quality.get("snapshot", _snapshot_for(m))) for m in markers)
        if int(snapshot) != snapshot or int(snapshot) < 16 or int(snapshot) % 2:
            raise ValueError(f"snapshot must be an even size ≥ 16 px, got {snapshot!r}")
        if max_jump is not None and not max_jump > 0:
            raise ValueError(f"max_jump must be a positive distance (px) or None, got {max_jump!r}")
        dtype = jnp.dtype(jnp.result_type(float) if dtype is None else dtype)
        if not jnp.issubdtype(dtype, jnp.floating):
            raise ValueError(f"dtype must be a float dtype, got {dtype}")
        self.spec = TrackSpec(
            frame_shape=shape,
            snapshot=int(snapshot),
            n_markers=m_slots,
            n_modules=sizes[0],
            dtype=dtype.name,
            # the step runs inside jit: size the spectral windows from the seeding periods
            config=with_band_window(EstimatorConfig() if config is None else config,
                                    int(snapshot), 0.8 * min(_pixel_period(m) for m in markers)),
            max_jump=None if max_jump is None else float(max_jump),
            jump_fraction=float(jump_fraction),
            max_rotation=float(max_rotation),
            min_power_ratio=float(min_power_ratio),
            margin=float(margin),
        )
        self.period = periods.pop()
        self.redetect_lost = bool(redetect)
        self.redetections = 0
        self.state = self._seed_state(markers)

    @classmethod
    def from_detection(
        cls,
        first_frame,
        period: float,
        *,
        n_modules: int | None = None,
        snapshot: int | None = None,
        config: EstimatorConfig | None = None,
        max_markers: int | None = None,
        **options,
    ) -> Tracker:
        """Detect the codes in a first frame and track them.

        Parameters
        ----------
        first_frame : (rows, cols) image (DN), any numeric dtype.
        period : the codes' period λ (physical units).
        snapshot : snapshot size S (px) of the tracker, also used by this detection (and by
            later re-detections); None: the size ``detect`` picks for the codes found.
        n_modules, config, max_markers, options : as for :class:`Tracker`.

        ``ValueError`` when no code is measured in the frame.
        """
        frame = np.asarray(first_frame)
        if frame.ndim != 2:
            raise ValueError(f"first_frame must be a 2-D (rows, cols) image, got shape "
                             f"{frame.shape}")
        markers = detect(frame, period=period, n_modules=n_modules, snapshot=snapshot,
                         config=config)
        if not any(m.ok for m in markers):
            raise ValueError("no HP code could be measured in the first frame")
        return cls(markers, frame.shape, n_modules=n_modules, snapshot=snapshot, config=config,
                   max_markers=max_markers, **options)

    # -- state -------------------------------------------------------------------------------

    @property
    def marker_ids(self) -> list[int]:
        """The ID of each slot (−1: empty)."""
        return [int(v) for v in np.asarray(self.state.marker_id)]

    def markers(self) -> list[Marker]:
        """The tracked markers of the last frame (slots not lost, in slot order) as
        :class:`hpjax.Marker` objects (pose, pixel size, ID, polarity; status "ok"), e.g. for
        :func:`hpjax.refine` of that frame."""
        st = self.state
        x, y, th = (np.asarray(v) for v in (st.pose.x, st.pose.y, st.pose.theta))
        pixel_period, ids = np.asarray(st.pixel_period), np.asarray(st.marker_id)
        sign, status = np.asarray(st.sign), np.asarray(st.status)
        return [Marker(id=int(ids[i]), pose=Pose(float(x[i]), float(y[i]), float(th[i])),
                       pixel_size=float(self.period / pixel_period[i]),
                       n_modules=self.spec.n_modules,
                       polarity="bright" if sign[i] > 0 else "dark", period=float(self.period))
                for i in range(self.spec.n_markers) if status[i] == TRACK_OK]

    def _seed_state(self, markers: Sequence[Marker]) -> TrackState:
        spec = self.spec
        m = spec.n_markers
        rows, cols = spec.frame_shape
        periods = [_pixel_period(mk) for mk in markers]
        fill = float(np.median(periods))
        pose = np.tile([(cols - 1) / 2, (rows - 1) / 2, 0.0], (m, 1))
        pixel_period = np.full(m, fill)
        sign = np.ones(m)
        ids = np.full(m, -1, np.int32)
        status = np.full(m, EMPTY, np.int32)
        for i, mk in enumerate(markers):
            pose[i] = (float(mk.pose.x), float(mk.pose.y), float(mk.pose.theta))
            pixel_period[i] = periods[i]
            sign[i] = 1.0 if mk.polarity == "bright" else -1.0
            ids[i] = mk.id
            status[i] = TRACK_OK
        dt = jnp.dtype(spec.dtype)
        return TrackState(
            pose=Pose.from_array(jnp.asarray(pose, dt)),
            pixel_period=jnp.asarray(pixel_period, dt),
            sign=jnp.asarray(sign, dt),
            marker_id=jnp.asarray(ids),
            status=jnp.asarray(status),
            ref_power=jnp.full((m,), jnp.nan, dt),
            period=jnp.asarray(self.period, dt),
            frame=jnp.zeros((), jnp.int32),
        )

    # -- pure pieces -------------------------------------------------------------------------

    def step(self, state: TrackState, frame) -> tuple[TrackState, TrackResult]:
        """Pure, jit-compiled step: :func:`track_step` with this tracker's spec."""
        return track_step(self.spec, state, frame)

    # -- host loop ---------------------------------------------------------------------------

    def update(self, frame, *, redetect: bool | None = None) -> TrackResult:
        """Track one frame and advance :attr:`state` (one call of the compiled step).

        Parameters
        ----------
        frame : (rows, cols) image (DN), numpy or JAX, any real numeric dtype; it is moved to
            the device as it is and only the snapshots cut from it are converted to the
            estimator dtype (one compilation of the step per frame dtype).
        redetect : re-detect lost markers on this frame (default: the tracker's ``redetect``):
            when a seeded marker is lost, :func:`hpjax.detect` runs on the frame, codes found
            are matched to lost slots by ID and nearest position (and fill empty slots), and
            the frame is measured again from the re-seeded state.

        Returns
        -------
        :class:`TrackResult` for this frame (``reseeded`` marks the recovered slots).
        """
        frame = _check_frame(frame, self.spec.frame_shape)
        # to the device in its own dtype; the step converts only its snapshots (converting a
        # 2456×2054 uint16 frame to float64 cost twice the rest of the step)
        device_frame = jax.device_put(frame)  # (half the time of jnp.asarray for numpy)
        before = self.state
        state, result = track_step(self.spec, before, device_frame)
        self.state = state
        redetect = self.redetect_lost if redetect is None else redetect
        status = np.asarray(result.status)
        lost = (status != TRACK_OK) & (status != EMPTY)
        if redetect and lost.any():
            # re-seed the previous state's lost slots from a detection, and measure again
            seeded, slots = self._reseeded(before, state, np.asarray(frame))
            if slots:
                state, result = track_step(self.spec, seeded, device_frame)
                mask = np.zeros(self.spec.n_markers, bool)
                mask[slots] = True
                result = eqx.tree_at(lambda r: r.reseeded, result, jnp.asarray(mask))
                self.state = state
        return result

    def run(self, frames) -> TrackResult:
        """Track a (T, rows, cols) stack of frames under one ``jax.lax.scan``; advance the state.

        Lost markers stay lost for the rest of the stack (no re-detection inside the scan);
        :meth:`redetect` on a later frame re-seeds them. One compilation per stack length T
        and frame dtype. Returns the results stacked along a leading T axis.
        """
        if not hasattr(frames, "shape"):
            frames = np.asarray(frames)
        if frames.ndim != 3 or tuple(frames.shape[1:]) != self.spec.frame_shape:
            raise ValueError(f"frames must be a (T, {self.spec.frame_shape[0]}, "
                             f"{self.spec.frame_shape[1]}) stack, got shape {frames.shape}")
        self.state, results = track_run(self.spec, self.state, frames)
        return results

    def __repr__(self) -> str:
        s = self.spec
        return (f"Tracker(ids={self.marker_ids}, frame_shape={s.frame_shape}, "
                f"snapshot={s.snapshot}, n_modules={s.n_modules}, dtype={s.dtype}, "
                f"frame={int(self.state.frame)})")

    def redetect(self, frame) -> list[int]:
        """Run :func:`hpjax.detect` on ``frame`` and re-seed the lost (and empty) slots.

        Found codes are matched to lost slots by ID, nearest to the slot's last good pose;
        codes that are already tracked are left alone; spare codes fill empty slots. The
        re-seeded slots take the detected pose, which refers to ``frame``: track the next
        frame from there. Returns the re-seeded slot indices.
        """
        frame = _check_frame(frame, self.spec.frame_shape)
        self.state, slots = self._reseeded(self.state, self.state, np.asarray(frame))
        return slots

    def _reseeded(self, base: TrackState, current: TrackState, image: np.ndarray):
        """``base`` with its lost/empty slots (as of ``current``) re-seeded from a detection."""
        self.redetections += 1
        spec = self.spec
        found = [m for m in detect(image, period=self.period, n_modules=spec.n_modules,
                                   snapshot=spec.snapshot, config=spec.config)
                 if m.ok and m.n_modules == spec.n_modules]
        status = np.asarray(current.status)
        ids = np.asarray(current.marker_id)
        xy = np.stack([np.asarray(current.pose.x), np.asarray(current.pose.y)], axis=-1)
        used = set()
        # codes already tracked (same ID near a tracked slot) are not candidates
        for i in np.flatnonzero(status == TRACK_OK):
            near = [(np.hypot(*(np.array([float(m.pose.x), float(m.pose.y)]) - xy[i])), j)
                    for j, m in enumerate(found) if m.id == ids[i] and j not in used]
            if near:
                d, j = min(near)
                if d < 2 * float(np.asarray(current.pixel_period)[i]):
                    used.add(j)
        lost = [i for i in range(spec.n_markers) if status[i] not in (TRACK_OK, EMPTY)]
        pairs = sorted(
            (np.hypot(float(m.pose.x) - xy[i, 0], float(m.pose.y) - xy[i, 1]), i, j)
            for i in lost for j, m in enumerate(found) if m.id == ids[i]
        )
        assign: dict[int, int] = {}
        for _, i, j in pairs:
            if i not in assign and j not in used:
                assign[i] = j
                used.add(j)
        spare = [j for j in range(len(found)) if j not in used]
        for i in range(spec.n_markers):
            if status[i] == EMPTY and spare:
                assign[i] = spare.pop(0)
        if not assign:
            return base, []
        slots = sorted(assign)
        dt = jnp.dtype(spec.dtype)
        idx = jnp.asarray(slots)

        def col(values, dtype=dt):
            return jnp.asarray(values, dtype)

        ms = [found[assign[i]] for i in slots]
        new = TrackState(
            pose=Pose(base.pose.x.at[idx].set(col([float(m.pose.x) for m in ms])),
                      base.pose.y.at[idx].set(col([float(m.pose.y) for m in ms])),
                      base.pose.theta.at[idx].set(col([float(m.pose.theta) for m in ms]))),
            pixel_period=base.pixel_period.at[idx].set(col([_pixel_period(m) for m in ms])),
            sign=base.sign.at[idx].set(col([1.0 if m.polarity == "bright" else -1.0
                                            for m in ms])),
            marker_id=base.marker_id.at[idx].set(col([m.id for m in ms], jnp.int32)),
            status=base.status.at[idx].set(TRACK_OK),
            ref_power=base.ref_power.at[idx].set(jnp.nan),
            period=base.period,
            frame=base.frame,
        )
        return new, slots
