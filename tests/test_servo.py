"""The assembly servo: hpjax.servo and studies/assembly.py.

Default tests use short loops (≤ 70 frames); the ≥ 500-frame closed loop is ``-m slow``.
"""

import csv
import dataclasses
import sys
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import hpjax

if "hpjax.servo" not in sys.modules:  # not imported by hpjax/__init__: check it too
    from jaxtyping import install_import_hook

    with install_import_hook("hpjax.servo", "beartype.beartype"):
        import hpjax.servo  # noqa: F401
from hpjax import servo  # noqa: E402
from hpjax.servo import _loop, _tune  # noqa: E402
from hpjax_studies import assembly  # noqa: E402

TOL_XY, TOL_TH = 0.05, 1e-3  # µm, rad: the published 50 nm and 1 mrad
RUN_A = (150.0, -100.0, 0.02)
RUN_B = (60.0, 180.0, -0.015)


def _finite(trace):
    for name in ("error", "measured", "velocity", "joints", "image_pose", "measured_pose"):
        assert np.all(np.isfinite(np.asarray(getattr(trace, name)))), name


# -- pieces ----------------------------------------------------------------------------------


def test_jacobian_and_interaction_matrix():
    q = jnp.asarray([3.0, -2.0, 0.05])
    lever = jnp.asarray([120.0, -1500.0])
    ideal = servo.Stage(lever=lever, yaw=0.0, coupling=jnp.zeros((2, 2)))
    jac = jax.jacfwd(lambda qq: servo.stage_displacement(ideal, qq))(q)
    np.testing.assert_allclose(servo.robot_jacobian(q, lever), jac, atol=1e-12)
    lmat = servo.interaction_matrix(0.3)
    # ė = L·v: a world velocity of code 2 seen in code-1 axes (rotated by −θ₁)
    np.testing.assert_allclose(lmat[:2, :2] @ jnp.asarray([np.cos(0.3), np.sin(0.3)]),
                               [1.0, 0.0], atol=1e-12)
    ctrl = servo.Controller(gain=4.0, lever=lever, max_speed=(1e6, 1e6))
    e = jnp.asarray([1.0, -2.0, 1e-3])
    qdot, v = servo.command(ctrl, e, 0.3, q)
    np.testing.assert_allclose(lmat @ v, -4.0 * e, atol=1e-12)  # ė = −γ·e
    np.testing.assert_allclose(servo.robot_jacobian(q, lever) @ qdot, v, atol=1e-9)
    slow = servo.Controller(gain=4.0, lever=lever, max_speed=(2.0, 1e-3))
    _, vs = servo.command(slow, 100 * e, 0.3, q)  # bounded, same direction
    assert float(jnp.hypot(vs[0], vs[1])) <= 2.0 + 1e-9 and abs(float(vs[2])) <= 1e-3 + 1e-12
    np.testing.assert_allclose(vs / jnp.linalg.norm(vs), v / jnp.linalg.norm(v), atol=1e-9)


def test_stage_step_bounds_and_resolution():
    st = servo.Stage(step_noise=0.0)
    q = jnp.zeros(3)
    q1, q1_hat = servo.stage_step(st, q, q, jnp.asarray([1e4, 0.0, 0.0]), 0.04, jax.random.key(0))
    assert float(q1[0]) == pytest.approx(250.0 * 0.04)  # joint speed bound
    q2, _ = servo.stage_step(st, q, q, jnp.asarray([0.05, 0.0, 0.0]), 0.04, jax.random.key(0))
    assert float(q2[0]) == 0.0  # 2 nm < half a 5 nm step: no motion
    np.testing.assert_allclose(q1, q1_hat)


def test_vibration_rms_and_spectrum():
    mic = servo.Microscope(vibration_rms=0.5, vibration_rotation_rms=1e-4)
    v = np.asarray(mic.vibration(4000, 0.04, jax.random.key(3)))
    np.testing.assert_allclose(v.std(axis=0), [0.5, 0.5, 1e-4], rtol=0.1)
    f = np.fft.rfftfreq(4000, 0.04)
    p = np.abs(np.fft.rfft(v[:, 0])) ** 2
    band = lambda lo, hi: p[(f >= lo) & (f < hi)].mean()
    assert band(1.8, 2.2) > 5 * band(0.2, 1.0) > 5 * band(6.0, 12.0)  # resonance at 2 Hz


# -- bad settings ----------------------------------------------------------------------------


@pytest.mark.parametrize(
    "change, match",
    [
        (lambda s: s.replace(controller=servo.Controller(gain=-2.0)), "gain γ must be positive"),
        (lambda s: s.replace(controller=servo.Controller(gain=0.0)), "gain γ must be positive"),
        (lambda s: s.replace(controller=servo.Controller(gain=30.0)), "unstable"),
        (lambda s: s.replace(offset=(3000.0, 0.0, 0.0)), "outside the 640×480 px frame"),
        (lambda s: s.replace(offset=(0.0, -1500.0, 0.0)), "outside the 640×480 px frame"),
        (lambda s: s.replace(offset=(300.0, 0.0, 0.0)), "would overlap"),
        (lambda s: s.replace(controller=servo.Controller(max_speed=(2000.0, 0.05))),
         "quarter period"),
        (lambda s: s.replace(reference=(20.0, 240.0, 0.0)), "reference pose"),
        (lambda s: s.replace(latency=2), "latency"),
        (lambda s: s.replace(scale_filter=0.0), "scale_filter"),
        (lambda s: s.replace(microscope=servo.Microscope(pixel_size=2.0)), "window"),
    ],
)
def test_bad_settings_raise(change, match):
    setup = change(servo.ServoSetup(n_frames=10))
    with pytest.raises(ValueError, match=match):
        servo.check_setup(setup, RUN_A)
    with pytest.raises(ValueError, match=match):
        servo.simulate(setup, RUN_A)  # before anything is compiled or run


def test_bad_initial_error_raises():
    setup = servo.ServoSetup(n_frames=10)
    with pytest.raises(ValueError, match="initial error"):
        servo.simulate(setup, (0.0, 2000.0, 0.0))
    with pytest.raises(ValueError, match="overlap"):
        servo.simulate(setup, (-400.0, 0.0, 0.0))
    with pytest.raises(ValueError, match=r"\(3,\) or \(B, 3\)"):
        servo.simulate(setup, (1.0, 2.0))
    with pytest.raises(ValueError, match="finite"):
        servo.simulate(setup, (np.nan, 0.0, 0.0))


def test_code_leaving_the_field_of_view_is_flagged():
    # the camera drifts by 10 µm (1.5 px) per frame: code 1, near the left edge, leaves the view
    mic = servo.Microscope(drift=(250.0, 0.0, 0.0), neighbours=False)
    setup = servo.ServoSetup(microscope=mic, reference=(62.0, 240.0, 0.0), n_frames=12)
    with pytest.warns(servo.ServoWarning, match=r"frame \d+ .*code 1 lost.*field of view"):
        trace = servo.simulate(setup, (2.0, -1.0, 1e-3))
    _finite(trace)
    status = np.asarray(trace.status)
    first = int(np.argmax(status != servo.OK))
    assert 1 <= first <= 8 and status[first] == servo.OUT_OF_VIEW
    assert np.all(status[first:] == servo.OUT_OF_VIEW)  # sticky
    assert np.all(np.asarray(trace.velocity)[first:] == 0)  # the servo stopped
    q = np.asarray(trace.joints)
    np.testing.assert_allclose(q[first:], np.broadcast_to(q[first], q[first:].shape), atol=0)
    assert servo.summarize(trace, setup, steady_frames=4).converged is False
    with pytest.raises(servo.ServoError, match="left the field of view"):
        servo.simulate(setup, (2.0, -1.0, 1e-3), throw=True)


# -- the closed loop -------------------------------------------------------------------------


@pytest.fixture(scope="module")
def study():
    """The quick assembly study's results (runs A, B every frame and A, B once, 0.5 µm rms
    vibration, 70 frames; then the gain tuning), computed once for the loop tests and the
    study's outputs, and the number of times the frame body was traced meanwhile."""
    cfg = assembly.Config.quick()
    assert (cfg.initial_errors, cfg.n_frames) == ((RUN_A, RUN_B), 70)
    before = _loop._TRACES[0]
    with warnings.catch_warnings():
        warnings.simplefilter("error", servo.ServoWarning)
        results = assembly.run(cfg, progress=False)
    return results, _loop._TRACES[0] - before


@pytest.fixture(scope="module")
def runs(study):
    """The study's set-up, its trace (numpy) and the frame-body trace count."""
    results, traced = study
    return results.setup, results.trace, traced


def test_closed_loop_converges(runs):
    setup, trace, _ = runs
    _finite(trace)
    assert trace.error.shape == (4, 70, 3) and trace.image_pose.shape == (4, 70, 2, 3)
    for s in servo.summarize(trace, setup, steady_frames=15)[:2]:
        assert s.status == "ok" and s.converged
        # ≈ 180 µm at 200 µm/s, then the exponential tail; settled well before the end
        assert 0.8 < s.settle_time and s.settle_frame <= 55
        assert np.all(np.abs(s.final) < [TOL_XY, TOL_XY, TOL_TH])
        assert np.all(s.steady_std < [TOL_XY, TOL_XY, TOL_TH])
        assert np.all(np.abs(s.steady_mean) < [TOL_XY, TOL_XY, TOL_TH])
    # the measured error follows the true one (measurement noise of a few tens of nm)
    d = trace.measured[:2, -15:] - trace.error[:2, -15:]
    assert np.all(np.abs(d).max(axis=(0, 1)) < [0.1, 0.15, 2e-4])


def test_every_frame_beats_once(runs):
    setup, trace, _ = runs
    summ = servo.summarize(trace, setup, steady_frames=15)
    for every, once in zip(summ[:2], summ[2:], strict=True):
        assert not once.converged
        pos_every = np.hypot(*every.steady_rms[:2])
        pos_once = np.hypot(*once.steady_rms[:2])
        assert pos_once > 0.2  # the vibration (0.5 µm rms) and drift are in the error
        assert pos_once / pos_every >= 5


def test_loop_is_one_compiled_scan(runs):
    _, trace, traced = runs
    # the frame body was traced once for the 4 runs × 70 frames (one program) and once for
    # the gain tuning's differentiated loop
    assert traced == 2


def test_gain_gradient_matches_finite_difference():
    # the quick study's tuning runs (its compiled value-and-slope is shared with the study)
    cfg = assembly.Config.quick()
    setup = cfg.setup(cfg.tune_frames)
    dtype = setup.offset.dtype
    e0 = jnp.asarray(cfg.tune_error, dtype)
    key = jax.random.key(cfg.seed + 1)

    def f(lg):  # the arguments as tune_gain passes them (strong dtypes): one compilation
        return _tune._value_and_slope(setup, e0, jnp.asarray(True), key, jnp.asarray(lg, dtype),
                                      tuple(float(t) for t in servo.TOLERANCE))

    lg = float(np.log(5.0))
    value, slope, (error, _) = f(lg)
    h = 0.03
    fd = (float(f(lg + h)[0]) - float(f(lg - h)[0])) / (2 * h)
    assert np.isfinite(float(slope)) and np.all(np.isfinite(np.asarray(error)))
    assert float(slope) < 0  # a faster gain settles the 25 µm error sooner
    assert float(slope) == pytest.approx(fd, rel=0.1)


# -- the study -------------------------------------------------------------------------------


def test_assembly_study_quick(study, tmp_path, capsys, monkeypatch):
    cfg = assembly.Config.quick()
    assert dataclasses.is_dataclass(cfg)
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.seed = 3
    results, _ = study
    assert results.config == cfg
    # main's outputs from the results computed once (the fixture ran assembly.run on this cfg)
    monkeypatch.setattr(assembly, "run", lambda config, progress=None: results)
    paths = assembly.main(quick=True, out=tmp_path)
    assert [p.name for p in paths] == ["assembly.csv", "assembly.png"]
    assert all(p.is_file() and p.stat().st_size > 0 for p in paths)
    with open(paths[0], newline="") as fh:
        rows = list(csv.DictReader(fh))
    frames = [r for r in rows if r["kind"] == "frame"]
    assert len(frames) == 4 * cfg.n_frames and all(r["status"] == "ok" for r in frames)
    summary = {(r["run"], r["scenario"]): r for r in rows if r["kind"] == "summary"}
    for run in "AB":
        every = summary[run, "every"]
        assert every["status"] == "converged"
        assert float(every["settle_s"]) < 2.0
        for ax in ("x_nm", "y_nm"):
            assert abs(float(every[f"e_{ax}"])) < 50 and float(every[f"std_{ax}"]) < 50
        assert abs(float(every["e_theta_mrad"])) < 1 and float(every["std_theta_mrad"]) < 1
        assert summary[run, "once"]["status"] == "not-converged"
    for r in (r for r in rows if r["kind"] == "ratio"):
        assert float(r["ratio_x"]) >= 5 and float(r["ratio_y"]) >= 5
    tune = [r for r in rows if r["kind"] == "tune"]
    assert len(tune) == cfg.tune_steps + 1
    assert float(tune[-1]["gamma_per_s"]) > float(tune[0]["gamma_per_s"])  # sluggish start
    assert float(tune[-1]["objective"]) < float(tune[0]["objective"])
    out = capsys.readouterr().out
    assert "every frame settles" in out and "gradient descent on log γ" in out


@pytest.mark.slow
def test_full_loop_500_frames():
    setup = servo.ServoSetup(n_frames=500)
    before = _loop._TRACES[0]
    trace = servo.simulate(setup, [RUN_A, RUN_B, RUN_A, RUN_B],
                           every_frame=[True, True, False, False], key=5, throw=True)
    assert _loop._TRACES[0] - before == 1  # one compiled scan of 500 frames
    trace = jax.tree.map(np.asarray, trace)
    assert trace.error.shape == (4, 500, 3)
    _finite(trace)
    summ = servo.summarize(trace, setup, steady_frames=300)
    for every, once in zip(summ[:2], summ[2:], strict=True):
        assert every.converged and every.settle_time < 2.5
        assert np.all(np.abs(every.final) < [TOL_XY, TOL_XY, TOL_TH])
        assert np.all(every.steady_std < [TOL_XY, TOL_XY, TOL_TH])
        assert np.hypot(*once.steady_rms[:2]) / np.hypot(*every.steady_rms[:2]) >= 5


def test_servo_is_importable_from_hpjax():
    assert hpjax.servo.simulate is servo.simulate


def test_key_batch_must_match():
    setup = servo.ServoSetup(n_frames=10)
    with pytest.raises(ValueError, match="key must be one PRNG key"):
        servo.simulate(setup, [RUN_A, RUN_B], key=jax.random.split(jax.random.key(0), 3))
