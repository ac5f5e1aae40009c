"""Tracker: compiled frame-to-frame tracking of rendered sequences with known sub-pixel motion.

Two HPCode(33, 6.0) codes (3 px modules, 6 px pixel period at pixel size 1; ``detect`` needs
about 3 px modules) in 256×320 frames, σ_PSF = 1 px. Each code is rendered once per frame in a
144×144 crop (one batched render per code) and pasted into a zero background, which is the
full-frame image up to PSF tails of the crop border; the tracker uses 128 px snapshots.
"""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jaxtyping import install_import_hook

import hpjax
from hpjax import Camera, HPCode, Pose, detect, render_image

with install_import_hook("hpjax.track", "beartype.beartype"):  # shape checks, as conftest does
    from hpjax import track
from hpjax.track import (  # noqa: E402
    EMPTY,
    LOST_JUMP,
    LOST_OUT_OF_FRAME,
    TRACK_OK,
    TRACK_STATUS_NAMES,
    Tracker,
    track_step,
)

SHAPE = (256, 320)
CROP = 144
S = 128
PERIOD = 6.0
T = 12
IDS = (5, 300)


def _angle_diff(a, b):
    return np.angle(np.exp(1j * (np.asarray(a) - np.asarray(b))))


@pytest.fixture(scope="module")
def sequence():
    """12 ideal frames; truth[c] is a (T, 3) array (x, y, θ) per code."""
    k = np.arange(T)
    truth = [
        np.stack([86.3 + 0.37 * k, 102.1 - 0.21 * k, 0.15 + 0.002 * k], axis=1),
        np.stack([232.2 + 0.13 * k, 154.0 + 0.29 * k, -0.12 - 0.001 * k], axis=1),
    ]
    # quadrature 3 (not 4) saves a third of the render time; images differ by 1.5e-6 of the
    # contrast, far below what moves a pose by 1e-6 px
    cam = Camera((CROP, CROP), pixel_size=1.0, psf_sigma=1.0, quadrature=3)
    frames = np.zeros((T, *SHAPE))
    for marker_id, t in zip(IDS, truth, strict=True):
        ox, oy = np.round(t[0, :2]).astype(int) - CROP // 2
        pose = Pose(jnp.asarray(t[:, 0] - ox), jnp.asarray(t[:, 1] - oy), jnp.asarray(t[:, 2]))
        frames[:, oy : oy + CROP, ox : ox + CROP] += np.asarray(
            render_image(HPCode(33, PERIOD, marker_id), pose, cam))
    markers = detect(frames[0], period=PERIOD, snapshot=S)
    assert [m.id for m in markers] == list(IDS) and all(m.ok for m in markers)
    return frames, truth, markers


def _errors(results, truth, frames=slice(None)):
    """(T, M) errors in x, y (px) and θ (rad) of stacked or listed results."""
    if isinstance(results, list):
        results = jax.tree_util.tree_map(lambda *a: jnp.stack(a), *results)
    tx = np.stack([t[frames, 0] for t in truth], axis=1)
    ty = np.stack([t[frames, 1] for t in truth], axis=1)
    tt = np.stack([t[frames, 2] for t in truth], axis=1)
    return (np.asarray(results.pose.x) - tx, np.asarray(results.pose.y) - ty,
            _angle_diff(results.pose.theta, tt))


@pytest.fixture(scope="module")
def looped(sequence):
    """The host loop over the ideal sequence, with the step's trace count."""
    frames, truth, markers = sequence
    tracker = Tracker(markers, SHAPE, snapshot=S)
    before = track._TRACES[0]
    results = [tracker.update(frames[0])]
    after_first = track._TRACES[0]
    results += [tracker.update(f) for f in frames[1:]]
    traces = (after_first - before, track._TRACES[0] - after_first)
    return tracker, results, traces


def test_loop_tracks_truth_and_compiles_once(sequence, looped):
    """Measured: ≤ 2e-6 px, ≤ 1e-7 rad on every frame; the step is traced once for 12 frames."""
    frames, truth, markers = sequence
    tracker, results, (first, rest) = looped
    assert first <= 1 and rest == 0  # one compilation (none if already cached), no retrace
    assert tracker.spec.snapshot == S and tracker.spec.n_markers == 2
    assert tracker.marker_ids == list(IDS)
    for r in results:
        assert np.all(np.asarray(r.status) == TRACK_OK)
        assert not np.any(np.asarray(r.reseeded))
        np.testing.assert_allclose(np.asarray(r.pixel_size), 1.0, atol=2e-4)
        assert np.all(np.asarray(r.peak_power) > 0.05)
    dx, dy, dth = _errors(results, truth)
    assert np.max(np.abs(dx)) < 1e-4 and np.max(np.abs(dy)) < 1e-4
    assert np.max(np.abs(dth)) < 5e-6
    assert tracker.redetections == 0
    assert int(tracker.state.frame) == T
    # a second tracker with the same spec reuses the compiled step
    again = Tracker(markers, SHAPE, snapshot=S)
    n = track._TRACES[0]
    again.update(frames[0])
    assert track._TRACES[0] == n


def test_results_carry_ids_and_print_values(looped):
    tracker, results, _ = looped
    r = results[-1]
    assert np.asarray(r.marker_id).tolist() == list(IDS)
    assert r.status_names.tolist() == ["ok", "ok"]
    text = repr(r)
    x0 = float(np.asarray(r.pose.x)[0])
    assert text.startswith("TrackResult(id 5: x ") and f"{x0:.4f} px" in text
    assert "id 300" in text and text.count(", ok") == 2
    # the last frame's markers, for hpjax.refine: its poses, pixel sizes and IDs
    mks = tracker.markers()
    assert [m.id for m in mks] == list(IDS) and all(m.ok for m in mks)
    for k, m in enumerate(mks):
        assert isinstance(m, hpjax.Marker) and m.n_modules == tracker.spec.n_modules
        assert (m.pose.x, m.pose.y, m.pose.theta) == tuple(
            float(np.asarray(v)[k]) for v in (r.pose.x, r.pose.y, r.pose.theta))
        assert m.pixel_size == pytest.approx(float(np.asarray(r.pixel_size)[k]), rel=1e-12)
        assert m.polarity == "bright" and m.period == tracker.period
    stacked = jax.tree_util.tree_map(lambda *a: jnp.stack(a), *results)
    assert repr(stacked) == (f"TrackResult({T} frames × 2 markers, ids=[5, 300], "
                             f"statuses {{'ok': {2 * T}}})")


def test_run_scan_equals_loop(sequence, looped):
    frames, truth, markers = sequence
    _, results, _ = looped
    tracker = Tracker(markers, SHAPE, snapshot=S)
    stacked = tracker.run(jnp.asarray(frames))
    assert stacked.pose.x.shape == (T, 2)
    loop = jax.tree_util.tree_map(lambda *a: jnp.stack(a), *results)
    for field in ("x", "y", "theta"):
        np.testing.assert_allclose(np.asarray(getattr(stacked.pose, field)),
                                   np.asarray(getattr(loop.pose, field)), rtol=0, atol=1e-9)
    np.testing.assert_array_equal(np.asarray(stacked.status), np.asarray(loop.status))
    np.testing.assert_allclose(np.asarray(stacked.pixel_size), np.asarray(loop.pixel_size),
                               rtol=1e-12)
    assert int(tracker.state.frame) == T


@pytest.mark.slow  # a second compilation of the step (≈ 10 s); the dtype plumbing is also
def test_float32(sequence):  # checked without stepping in test_float32_state
    """float32 estimator: measured ≤ 2e-5 px (the float32 spacing of coordinates ≈ 250 px is
    1.5e-5 px), ≤ 1e-6 rad."""
    frames, truth, markers = sequence
    tracker = Tracker(markers, SHAPE, snapshot=S, dtype="float32")
    results = [tracker.update(f) for f in frames[:4]]
    assert results[-1].pose.x.dtype == jnp.float32 and tracker.state.pose.x.dtype == jnp.float32
    assert all(np.all(np.asarray(r.status) == TRACK_OK) for r in results)
    dx, dy, dth = _errors(results, truth, slice(0, 4))
    assert np.max(np.abs(dx)) < 1e-4 and np.max(np.abs(dy)) < 1e-4
    assert np.max(np.abs(dth)) < 1e-5


def test_float32_state(sequence):
    frames, truth, markers = sequence
    tracker = Tracker(markers, SHAPE, snapshot=S, dtype="float32")
    assert tracker.spec.dtype == "float32"
    for leaf in (tracker.state.pose.x, tracker.state.pixel_period, tracker.state.ref_power):
        assert leaf.dtype == jnp.float32


def test_run_lost_stays_lost_and_host_reseeds(sequence):
    """In a scan a blanked code is lost for good (no re-detection inside); the host re-seeds."""
    frames, truth, markers = sequence
    frames = frames.copy()
    frames[6, :, :160] = 0.0  # code 1 (id 5) vanishes for one frame, then comes back
    tracker = Tracker(markers, SHAPE, snapshot=S)
    res = tracker.run(frames)
    status = np.asarray(res.status)
    assert np.all(status[:6] == TRACK_OK) and np.all(status[:, 1] == TRACK_OK)
    assert np.all(status[6:, 0] != TRACK_OK) and len(set(status[6:, 0])) == 1
    assert TRACK_STATUS_NAMES[int(status[6, 0])] in ("signal-lost", "estimate-failed")
    # the lost marker keeps its last good pose; the other one is tracked throughout
    np.testing.assert_array_equal(np.asarray(res.pose.x)[6:, 0], np.asarray(res.pose.x)[5, 0])
    dx, dy, _ = _errors(res, truth)
    assert np.max(np.abs(dx[:, 1])) < 1e-4 and np.max(np.abs(dy[:, 1])) < 1e-4
    assert np.max(np.abs(dx[:6, 0])) < 1e-4
    # the same semantics in a host loop without re-detection
    loop = Tracker(markers, SHAPE, snapshot=S, redetect=False)
    statuses = [np.asarray(loop.update(f).status) for f in frames]
    np.testing.assert_array_equal(np.stack(statuses), status)
    # host re-seeding after the scan
    assert tracker.redetect(frames[-1]) == [0]
    assert int(tracker.state.status[0]) == TRACK_OK
    assert abs(float(tracker.state.pose.x[0]) - truth[0][-1, 0]) < 1e-4


def test_update_jump_and_blank_are_redetected(sequence):
    """A jump is flagged by the pure step and recovered by ``update``'s re-detection; a blanked
    code is lost (the other one tracked), and re-detected when it reappears."""
    frames, truth, markers = sequence
    tracker = Tracker(markers, SHAPE, snapshot=S)
    for f in frames[:3]:
        tracker.update(f)
    # frame 3: code 1 jumps by (2, 2) px (2.8 px > 0.35 × 6 px), code 2 stays
    jumped = frames[3].copy()
    jumped[2:, 2:160] = frames[3, :-2, :158]
    _, pure = tracker.step(tracker.state, jumped)
    assert np.asarray(pure.status).tolist() == [LOST_JUMP, TRACK_OK]
    step = truth[0][3, :2] + 2 - truth[0][2, :2]  # motion since frame 2, jump included
    assert abs(float(pure.jump[0]) - np.hypot(*step)) < 1e-4
    r = tracker.update(jumped)
    assert np.asarray(r.status).tolist() == [TRACK_OK, TRACK_OK]
    assert np.asarray(r.reseeded).tolist() == [True, False]
    assert abs(float(r.pose.x[0]) - (truth[0][3, 0] + 2)) < 1e-4
    assert abs(float(r.pose.y[0]) - (truth[0][3, 1] + 2)) < 1e-4
    assert abs(float(r.pose.x[1]) - truth[1][3, 0]) < 1e-4
    assert tracker.redetections == 1
    # frame 4: code 1 blanked: lost, its last good pose kept, code 2 tracked
    blank = frames[4].copy()
    blank[:, :160] = 0.0
    r = tracker.update(blank)
    assert int(r.status[0]) != TRACK_OK and int(r.status[1]) == TRACK_OK
    assert float(r.pose.x[0]) == float(tracker.state.pose.x[0])
    assert abs(float(r.pose.x[0]) - (truth[0][3, 0] + 2)) < 1e-4
    assert abs(float(r.pose.y[1]) - truth[1][4, 1]) < 1e-4
    assert tracker.redetections == 2 and tracker.marker_ids == list(IDS)
    # frame 5: code 1 is back (at its original track): re-detected and measured
    r = tracker.update(frames[5])
    assert np.asarray(r.status).tolist() == [TRACK_OK, TRACK_OK]
    assert bool(r.reseeded[0]) and not bool(r.reseeded[1])
    dx, dy, _ = _errors([r], truth, slice(5, 6))
    assert np.max(np.abs(dx)) < 1e-4 and np.max(np.abs(dy)) < 1e-4
    r = tracker.update(frames[6])
    assert np.all(np.asarray(r.status) == TRACK_OK) and not np.any(np.asarray(r.reseeded))
    assert tracker.redetections == 3


def _shift_left(frame, n):
    out = np.zeros_like(frame)
    out[:, : frame.shape[1] - n] = frame[:, n:]
    return out


def test_out_of_frame(sequence):
    """The scene drifts left 2 px per frame until code 1 leaves: out-of-frame, no crash; code 2
    keeps being tracked, and re-detection does not hand code 2 to the lost slot."""
    frames, truth, markers = sequence
    start = 18
    moved = [dataclasses.replace(m, pose=Pose(m.pose.x - start, m.pose.y, m.pose.theta))
             for m in markers]
    tracker = Tracker(moved, SHAPE, snapshot=S)
    shifts = start + 2 * np.arange(8)
    statuses = []
    for n in shifts:
        r = tracker.update(_shift_left(frames[0], int(n)))
        statuses.append(np.asarray(r.status))
        assert abs(float(r.pose.x[1]) - (truth[1][0, 0] - n)) < 1e-4
        assert abs(float(r.pose.y[1]) - truth[1][0, 1]) < 1e-4
    statuses = np.stack(statuses)
    assert np.all(statuses[:, 1] == TRACK_OK)
    gone = np.flatnonzero(statuses[:, 0] != TRACK_OK)
    assert gone.size and np.all(statuses[gone[0]:, 0] == LOST_OUT_OF_FRAME)
    # code 1's extent with a module of margin is ≈ 59.7 px: it leaves near x = 59.7 px
    assert 55 < truth[0][0, 0] - shifts[gone[0]] < 62
    assert tracker.marker_ids == list(IDS)
    assert tracker.redetections == len(shifts) - gone[0]


def test_noisy_uint16_frames(sequence):
    """12-bit frames with shot and read noise, fed as uint16: the tracking error is that of
    independent single-frame estimates (from the true pose) within a small factor. Measured:
    1.3e-3 px rms for both, the two differing by < 1e-8 px frame by frame."""
    frames, truth, markers = sequence
    rng = np.random.default_rng(3)
    signal = 200.0 + 1500.0 * frames
    noisy = signal + np.sqrt(signal / 2.0) * rng.normal(size=frames.shape)
    noisy = noisy + 5.0 * rng.normal(size=frames.shape)
    noisy = np.clip(np.round(noisy), 0, 4095).astype(np.uint16)
    tracker = Tracker.from_detection(noisy[0], PERIOD, snapshot=S)
    assert tracker.marker_ids == list(IDS)
    results = [tracker.update(f) for f in noisy]
    assert all(np.all(np.asarray(r.status) == TRACK_OK) for r in results)
    dx, dy, _ = _errors(results, truth)
    track_rms = np.sqrt(np.mean(np.r_[dx.ravel(), dy.ravel()] ** 2))
    # single-frame estimates: the same step, seeded at the true pose of each frame
    single = []
    for i, f in enumerate(noisy):
        seeded = [dataclasses.replace(m, pose=Pose(*truth[c][i])) for c, m in enumerate(markers)]
        state = Tracker(seeded, SHAPE, snapshot=S).state
        single.append(track_step(tracker.spec, state, jnp.asarray(f, jnp.float64))[1])
    sx, sy, _ = _errors(single, truth)
    single_rms = np.sqrt(np.mean(np.r_[sx.ravel(), sy.ravel()] ** 2))
    assert 1e-4 < single_rms < 0.02
    assert track_rms < 2 * single_rms
    assert np.max(np.abs(np.r_[dx - sx, dy - sy])) < 1e-4  # no drift, no accumulation


def test_empty_slot_filled_by_redetection(sequence):
    frames, truth, markers = sequence
    tracker = Tracker(markers[:1], SHAPE, snapshot=S, max_markers=2)
    assert tracker.marker_ids == [IDS[0], -1]
    r = tracker.update(frames[0])
    assert np.asarray(r.status).tolist() == [TRACK_OK, EMPTY] and tracker.redetections == 0
    assert tracker.redetect(frames[0]) == [1]  # code 1 is tracked: only code 2 is new
    assert tracker.marker_ids == list(IDS)
    r = tracker.update(frames[1])
    dx, dy, _ = _errors([r], truth, slice(1, 2))
    assert np.all(np.asarray(r.status) == TRACK_OK) and np.max(np.abs(np.r_[dx, dy])) < 1e-4


def test_bad_input(sequence):
    frames, truth, markers = sequence
    tracker = Tracker(markers, SHAPE, snapshot=S)
    with pytest.raises(ValueError, match="shape"):
        tracker.update(frames[0][:-1])
    with pytest.raises(ValueError, match="numeric"):
        tracker.update(frames[0].astype(complex))
    with pytest.raises(ValueError, match="stack"):
        tracker.run(frames[0])
    with pytest.raises(ValueError, match="status 'ok'"):
        Tracker([], SHAPE)
    with pytest.raises(ValueError, match="status 'ok'"):
        Tracker(markers, SHAPE, n_modules=37)
    with pytest.raises(ValueError, match="several code sizes"):
        Tracker([markers[0], dataclasses.replace(markers[1], n_modules=37)], SHAPE)
    with pytest.raises(ValueError, match="snapshot"):
        Tracker(markers, SHAPE, snapshot=63)
    with pytest.raises(ValueError, match="frame_shape"):
        Tracker(markers, (8, 320))
    with pytest.raises(ValueError, match="no HP code"):
        Tracker.from_detection(np.zeros(SHAPE), PERIOD)
    with pytest.raises(ValueError, match="2-D"):
        Tracker.from_detection(np.zeros((2, *SHAPE)), PERIOD)


@pytest.mark.slow  # 100 frames, and the scan's own compilation (≈ 30 s on a CPU)
def test_100_frames_compile_once_and_scan_equals_loop():
    """A script tracking 100 frames compiles the step once, and ``lax.scan`` over the
    100-frame stack gives the loop's poses. Each code is rendered at 4 sub-pixel offsets and
    angles (one batched render), visited 0, 1, 2, 3, 2, 1, … (0.25 px steps), and pasted at a
    whole-pixel random walk (±1 px per step): at most 1.8 px per frame, below the 2.1 px jump
    limit, so nothing is re-detected and the scan (which cannot re-detect) must agree."""
    rng = np.random.default_rng(3)
    n, phases = 100, 4
    frac = np.array([[0.1, 0.2], [0.35, 0.45], [0.6, 0.7], [0.85, 0.95]])
    starts = [(86, 102, 0.15), (232, 154, -0.12)]
    cam = Camera((CROP, CROP), pixel_size=1.0, psf_sigma=1.0, quadrature=3)
    crops = []
    for marker_id, (_, _, th) in zip(IDS, starts, strict=True):
        pose = Pose(jnp.asarray(CROP / 2 + frac[:, 0]), jnp.asarray(CROP / 2 + frac[:, 1]),
                    jnp.asarray(th + 1e-3 * np.arange(phases)))
        crops.append(np.asarray(render_image(HPCode(33, PERIOD, marker_id), pose, cam)))
    steps = rng.integers(-1, 2, size=(n, 2, 2))
    steps[0] = 0
    shifts = np.clip(np.cumsum(steps, axis=0), -8, 8)
    frames = np.zeros((n, *SHAPE))
    truth = [np.empty((n, 3)), np.empty((n, 3))]
    for t in range(n):
        p = (0, 1, 2, 3, 2, 1)[t % 6]
        for c, (x0, y0, th) in enumerate(starts):
            ox, oy = x0 - CROP // 2 + shifts[t, c, 0], y0 - CROP // 2 + shifts[t, c, 1]
            frames[t, oy : oy + CROP, ox : ox + CROP] += crops[c][p]
            truth[c][t] = (ox + CROP / 2 + frac[p, 0], oy + CROP / 2 + frac[p, 1], th + 1e-3 * p)
    markers = detect(frames[0], period=PERIOD, snapshot=S)
    assert [m.id for m in markers] == list(IDS)

    tracker = Tracker(markers, SHAPE, snapshot=S)
    before = track._TRACES[0]
    looped = [tracker.update(f) for f in frames]
    loop_traces = track._TRACES[0] - before
    assert loop_traces <= 1  # one compilation for 100 frames (0 when cached)
    assert all(np.all(np.asarray(r.status) == TRACK_OK) for r in looped)
    assert tracker.redetections == 0
    dx, dy, dth = _errors(looped, truth)
    assert np.max(np.abs(dx)) < 1e-4 and np.max(np.abs(dy)) < 1e-4 and np.max(np.abs(dth)) < 5e-6

    scan = Tracker(markers, SHAPE, snapshot=S).run(jnp.asarray(frames))
    loop = jax.tree_util.tree_map(lambda *a: jnp.stack(a), *looped)
    assert scan.pose.x.shape == (n, 2)
    for field in ("x", "y", "theta"):
        np.testing.assert_allclose(np.asarray(getattr(scan.pose, field)),
                                   np.asarray(getattr(loop.pose, field)), rtol=0, atol=1e-9)
    np.testing.assert_array_equal(np.asarray(scan.status), np.asarray(loop.status))
    print(f"\n100 frames: {loop_traces} step trace(s) in the loop; max |scan − loop| "
          f"{float(jnp.max(jnp.abs(scan.pose.x - loop.pose.x))):.1e} px; max error "
          f"{max(np.max(np.abs(dx)), np.max(np.abs(dy))):.1e} px")
