"""hpjax.sensor: CT-joint model, pose streams → force, contact detection, calibration."""

import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import hpjax

if "hpjax.sensor" not in sys.modules:  # until hpjax/__init__ imports it under conftest's hook
    from jaxtyping import install_import_hook

    with install_import_hook("hpjax.sensor", "beartype.beartype"):
        import hpjax.sensor  # noqa: F401
from hpjax import sensor  # noqa: E402
from hpjax.sensor import simulate as sim  # noqa: E402

K_TRUE = 667.0
SIGMA_F = 0.27e-3


def _line_data(n=100, k=K_TRUE, offset=1e-3, sigma=SIGMA_F, seed=0, q=0.0):
    rng = np.random.default_rng(seed)
    d = np.linspace(0.0, 0.2 / k, n)
    f = k * d + offset + q * d**2 + rng.normal(0.0, sigma, n)
    return d, f


# --------------------------------------------------------------------------------- CTJoint


def test_stiffness_closed_form():
    j = sensor.CTJoint(169e9, 500e-6, 100e-6, 6e-3)
    assert abs(float(j.stiffness) - 782.4) <= 0.05
    assert float(j.stiffness) == pytest.approx(2 * 169e9 * 500e-6 * 1e-12 / 6e-3**3, rel=1e-14)
    # 667 N/m ⇔ a 5.2 % thinner beam
    t = float(j.thickness_for_stiffness(667.0))
    assert t == pytest.approx(100e-6 * (667 / 782.4074074) ** (1 / 3), rel=1e-9)
    assert 100 * (t / 100e-6 - 1) == pytest.approx(-5.18, abs=0.01)
    assert float(j.with_stiffness(667.0).stiffness) == pytest.approx(667.0, rel=1e-12)
    assert float(j.force(1e-4)) == pytest.approx(0.07824074, rel=1e-6)
    assert float(j.displacement(j.force(3e-5))) == pytest.approx(3e-5, rel=1e-12)


def test_resolution_range_and_stress():
    j = sensor.CTJoint(169e9, 500e-6, 100e-6, 6e-3).with_stiffness(667.0)
    # the paper's 0.04 mN force noise at 667 N/m is a 60 nm relative-displacement noise
    assert float(j.force_resolution(60e-9)) == pytest.approx(667 * 60e-9, rel=1e-9)  # 0.04 mN
    assert float(j.force_resolution(60e-9, n_sigma=3)) == pytest.approx(3 * 667 * 60e-9, rel=1e-9)
    assert float(j.force_range(max_displacement=300e-6)) == pytest.approx(0.2001, rel=1e-9)
    # σ = 1.5·E·t·δ/L²; the smaller of the two limits wins
    d_s = float(j.displacement_at_stress(100e6))
    assert float(j.max_stress(d_s)) == pytest.approx(100e6, rel=1e-12)
    assert float(j.force_range(max_displacement=1.0, max_stress=100e6)) == pytest.approx(
        float(j.stiffness) * d_s, rel=1e-12
    )
    assert float(j.dynamic_range(60e-9, max_displacement=300e-6)) == pytest.approx(5000.0)
    with pytest.raises(ValueError, match="max_displacement"):
        j.force_range()


def test_joint_differentiable_and_batched():
    def k_of_t(t):
        return sensor.CTJoint(169e9, 500e-6, t, 6e-3).stiffness

    t = 100e-6
    assert float(jax.grad(k_of_t)(t)) == pytest.approx(3 * float(k_of_t(t)) / t, rel=1e-12)
    ts = jnp.linspace(90e-6, 110e-6, 5)
    ks = jax.vmap(k_of_t)(ts)
    assert ks.shape == (5,)
    assert float(jax.jit(k_of_t)(t)) == pytest.approx(782.4074, rel=1e-6)
    batch = sensor.CTJoint(169e9 * jnp.ones(5), 500e-6 * jnp.ones(5), ts, 6e-3 * jnp.ones(5))
    np.testing.assert_allclose(batch.stiffness, ks, rtol=1e-14)
    j32 = sensor.CTJoint(
        np.float32(169e9), np.float32(500e-6), np.float32(100e-6), np.float32(6e-3)
    )
    assert j32.stiffness.dtype == jnp.float32
    assert float(j32.stiffness) == pytest.approx(782.4074, rel=1e-5)


@pytest.mark.parametrize("field", ["E", "w", "t", "L"])
@pytest.mark.parametrize("value", [-1e-4, 0.0, float("nan")])
def test_joint_bad_geometry(field, value):
    kw = dict(E=169e9, w=500e-6, t=100e-6, L=6e-3)
    kw[field] = value
    with pytest.raises(ValueError, match=f"CTJoint.{field}"):
        sensor.CTJoint(**kw)


# ----------------------------------------------------------------------------- pose streams


def test_relative_pose_geometry():
    # mobile code at (u, v) = (3, 40) µm in the fixed code's axes, fixed code rotated by 0.3 rad
    th, s = 0.3, 0.5
    fixed = hpjax.Pose(jnp.array([100.0, 110.0]), jnp.array([50.0, 40.0]), jnp.array([th, th]))
    u, v = 3.0, 40.0
    mx, my = fixed.to_image(u, v, s)
    mobile = hpjax.Pose(mx, my, jnp.array([th + 0.01, th - 0.02]))
    rel = sensor.relative_pose(fixed, mobile, s)
    np.testing.assert_allclose(rel[:, 0], 3e-6, rtol=1e-10)
    np.testing.assert_allclose(rel[:, 1], 40e-6, rtol=1e-10)
    np.testing.assert_allclose(rel[:, 2], [0.01, -0.02], atol=1e-14)
    # (T, 3) arrays give the same
    rel2 = sensor.relative_pose(fixed.as_array(), mobile.as_array(), s)
    np.testing.assert_allclose(rel, rel2, rtol=1e-14)
    with pytest.raises(ValueError, match="mismatched lengths"):
        sensor.relative_pose(fixed.as_array(), mobile.as_array()[:1], s)
    bad = np.asarray(mobile.as_array()).copy()
    bad[0, 1] = np.nan
    with pytest.raises(ValueError, match="non-finite"):
        sensor.relative_pose(fixed, bad, s)
    with pytest.raises(ValueError, match="pixel_size"):
        sensor.relative_pose(fixed, mobile, -0.5)


@pytest.fixture(scope="module")
def compression():
    data = sim.simulate_compression(jax.random.key(3))
    reading = sensor.measure(data.fixed, data.mobile, data.stiffness, data.pixel_size)
    return data, reading


def test_measure_matches_truth(compression):
    data, r = compression
    noise = 2e-9
    # relative displacement: √2 × the code noise; force = k·δy, positive in compression
    assert float(jnp.std(r.dy - data.dy)) == pytest.approx(np.sqrt(2) * noise, rel=0.15)
    np.testing.assert_allclose(r.force, data.force, atol=6 * 667 * np.sqrt(2) * noise)
    assert float(r.force[-1]) > 0.02
    assert float(jnp.std(r.dx - data.dx)) < 10e-9
    assert float(jnp.std(r.dtheta - data.dtheta)) < 5e-6
    # δm = y_m − y_mc: zero at the contact sample, the object's displacement after it
    c = int(r.contact.index)
    assert abs(float(r.dm[c])) < 1e-18
    np.testing.assert_allclose(r.dm[c:], data.dm[c:] - data.dm[c], atol=12e-9)
    assert abs(float(r.stiffness) - 667.0) < 1e-12


def test_measure_direction_and_joint_argument(compression):
    data = sim.simulate_compression(jax.random.key(4), direction=-1)
    joint = sim.published_joint().with_stiffness(667.0)
    r = sensor.measure(data.fixed, data.mobile, joint, data.pixel_size, direction=-1)
    assert float(r.force[-1]) > 0.005
    assert float(r.dm[-1]) > 1e-6
    assert abs(int(r.contact.index) - int(data.contact_index)) <= 3
    with pytest.raises(ValueError, match="direction"):
        sensor.measure(data.fixed, data.mobile, joint, data.pixel_size, direction=2)
    with pytest.raises(ValueError, match="n_baseline"):
        sensor.measure(data.fixed, data.mobile, joint, data.pixel_size, n_baseline=2)


def test_contact_and_fibre_stiffness_over_seeds():
    """Acceptance: contact within 3 samples in ≥ 95 % of 100 seeds (HP-code noise 2 nm);
    identified fibre stiffness within 2 % of the simulated law's tangent stiffness."""

    def one(key):
        d = sim.simulate_compression(key, code_noise=2e-9)
        r = sensor.measure(d.fixed, d.mobile, d.stiffness, d.pixel_size)
        fit = sensor.identify_stiffness(r.dm, r.force, r.contact.index)
        seg = jnp.arange(d.dm.shape[0]) >= fit.start
        dm_mean = jnp.sum(jnp.where(seg, d.dm, 0.0)) / jnp.sum(seg)
        k_true = sim.true_stiffness(d.fibre, dm_mean)
        return r.contact.index - d.contact_index, fit.k / k_true - 1, fit.status_code

    keys = jax.random.split(jax.random.key(7), 100)
    dc, rel, status = map(np.asarray, jax.jit(jax.vmap(one))(keys))
    hit = np.mean(np.abs(dc) <= 3)
    print(f"\ncontact hit rate {hit:.2f}; stiffness error {100 * rel.mean():+.3f} ± "
          f"{100 * rel.std():.3f} % (max |.| {100 * np.abs(rel).max():.3f} %)")
    assert hit >= 0.95
    assert np.all(status == 0)
    assert np.all(np.abs(rel) < 0.02)


def test_contact_false_alarm_rate():
    """The stated rule: P(false alarm in a contact-free record) ≤ false_alarm."""

    def one(key):
        return sensor.detect_contact(jax.random.normal(key, (600,)), false_alarm=0.05).detected

    rate = float(jnp.mean(jax.jit(jax.vmap(one))(jax.random.split(jax.random.key(0), 2000))))
    assert 0.015 < rate <= 0.06  # nominal 0.05 is an upper bound (union bound); ≈ 0.04 measured
    h = sensor.contact_threshold(1e-3, 550, 3)
    assert 2 * 550 * (0.5 * float(jax.scipy.special.erfc(h / np.sqrt(2)))) ** 3 == pytest.approx(
        1e-3, rel=1e-6
    )
    assert sensor.contact_threshold(1e-3, 550, 3, 50) > h  # estimated baseline: higher h


def test_contact_not_detected_and_bad_input():
    c = sensor.detect_contact(1e-9 * jax.random.normal(jax.random.key(1), (200,)))
    assert not bool(c.detected) and int(c.index) == -1
    with pytest.raises(ValueError, match="non-finite"):
        sensor.detect_contact(np.array([0.0] * 60 + [np.inf] * 10))
    with pytest.raises(ValueError, match="n_baseline"):
        sensor.detect_contact(np.zeros(10), n_baseline=50)
    with pytest.raises(ValueError, match="false_alarm"):
        sensor.detect_contact(np.zeros(100), false_alarm=2.0)


def test_identify_stiffness_line_and_failure():
    x = np.linspace(0, 1e-6, 200)
    f = 5e3 * x + 1e-4
    fit = sensor.identify_stiffness(x, f, 0)
    assert bool(fit.ok) and int(fit.start) == 0
    assert float(fit.k) == pytest.approx(5e3, rel=1e-9)
    assert float(fit.intercept) == pytest.approx(1e-4, rel=1e-6)
    none = sensor.identify_stiffness(x, f, 195, min_points=20)
    assert not bool(none.ok) and "no near-linear" in none.status
    with pytest.raises(ValueError, match="mismatched lengths"):
        sensor.identify_stiffness(x, f[:-1])


def test_rigid_support_repeatability():
    s_xy, s_th, sep = sim.code_noise_from_repeatability()
    assert s_xy == pytest.approx(29.0e-9, rel=0.01)
    assert s_th == pytest.approx(48.8e-6, rel=0.01)
    assert sep == pytest.approx(2.11e-3, rel=0.01)
    rs = sim.simulate_rigid_support(jax.random.key(2), n_runs=200, n_frames=10)
    rep = np.asarray(sensor.repeatability(rs.fixed, rs.mobile, rs.pixel_size))
    np.testing.assert_allclose(rep, sim.REPEATABILITY, rtol=0.06)  # ≈ 2200 dof: 3σ


def test_fibre_contact_model():
    fib = sensor.FibreContact()
    F = jnp.array([1e-4, 1e-3, 5e-3, 2e-2])
    x = jnp.array([0.0, 1e-6, 10e-6, 40e-6])

    @jax.jit
    def checks(fib, F, x):
        Fe = fib.equilibrium(x, 667.0)
        return (jax.vmap(jax.grad(fib.displacement))(F), fib.compliance(F),
                fib.force(fib.displacement(F)), Fe / 667.0 + fib.displacement(Fe))

    grad, compliance, roundtrip, balance = checks(fib, F, x)
    # compliance is the derivative of the law; force() inverts it; equilibrium balances
    np.testing.assert_allclose(grad, compliance, rtol=1e-10)
    np.testing.assert_allclose(roundtrip, F, rtol=1e-9)
    np.testing.assert_allclose(balance, x, atol=1e-15)
    assert float(fib.hertz(0.0)) == 0.0 and float(fib.displacement(0.0)) == 0.0
    assert not np.any(np.isnan(jax.grad(lambda f: fib.displacement(f))(0.0)))
    assert float(fib.rigid_fraction(2e-2)) < 1e-6 < float(fib.rigid_fraction(1e-4))
    # Hertz line-contact half width a = √(4FR/(πℓE*))
    a = float(fib.half_width(1e-2))
    assert a == pytest.approx(np.sqrt(4 * 1e-2 * 25e-6 / (np.pi * 1e-4 * 0.5e9 / 0.84)), rel=1e-12)
    with pytest.raises(ValueError, match="FibreContact.diameter"):
        sensor.FibreContact(diameter=-1.0)


# ------------------------------------------------------------------------------ calibration


def test_calibrate_matches_closed_form():
    d, f = _line_data()
    r = sensor.calibrate(d, f, force_noise=SIGMA_F)
    A = np.stack([d, np.ones_like(d)], 1)
    coef, *_ = np.linalg.lstsq(A, f, rcond=None)
    cov = SIGMA_F**2 * np.linalg.inv(A.T @ A)
    assert r.status == "ok" and bool(r.converged) and bool(r.ok) and bool(r.moved)
    assert float(r.k) == pytest.approx(coef[0], rel=1e-10)
    assert float(r.offset) == pytest.approx(coef[1], rel=1e-8)
    assert float(r.k_se) == pytest.approx(np.sqrt(cov[0, 0]), rel=1e-8)
    assert float(r.offset_se) == pytest.approx(np.sqrt(cov[1, 1]), rel=1e-8)
    assert float(r.residual_rms) == pytest.approx(np.sqrt(np.mean((f - A @ coef) ** 2)), rel=1e-8)
    assert float(r.noise_scale) == 1.0 and float(r.quadratic) == 0.0
    # unknown noise: residual estimate with dof correction
    u = sensor.calibrate(d, f)
    s2 = np.sum((f - A @ coef) ** 2) / (len(d) - 2)
    assert float(u.k_se) == pytest.approx(np.sqrt(s2 * np.linalg.inv(A.T @ A)[0, 0]), rel=1e-8)
    assert int(u.dof) == 98


def test_calibration_repr_shows_values_units_and_status():
    d, f = _line_data()
    r = sensor.calibrate(d, f, force_noise=SIGMA_F)
    text = repr(r)
    assert text.startswith(f"CalibrationResult(k={float(r.k):.6g} N/m, k_se=")
    assert "offset=" in text and " N," in text and "status='ok'" in text
    assert "f64[" not in text
    assert sensor.FitStatus[sensor.FitStatus.singular].startswith("singular")
    assert sensor.STATUS_MESSAGES[4].startswith("singular")


def test_calibrate_quadratic_and_float32():
    d, f = _line_data(q=-2e5, n=400, sigma=0.1e-3)
    r = sensor.calibrate(d, f, quadratic=True, force_noise=0.1e-3)
    assert abs(float(r.quadratic) + 2e5) < 4 * float(r.quadratic_se)
    assert abs(float(r.k) - K_TRUE) < 4 * float(r.k_se)
    r32 = sensor.calibrate(d.astype(np.float32), f.astype(np.float32),
                           force_noise=np.float32(SIGMA_F))
    r64 = sensor.calibrate(d, f, force_noise=SIGMA_F)
    assert r32.k.dtype == jnp.float32 and r32.status == "ok"
    assert float(r32.k) == pytest.approx(float(r64.k), rel=1e-4)


def test_calibrate_bad_input():
    d, f = _line_data()
    with pytest.raises(ValueError, match="mismatched lengths"):
        sensor.calibrate(d, f[:-1])
    bad = f.copy()
    bad[3] = np.nan
    with pytest.raises(ValueError, match="force contains 1 non-finite"):
        sensor.calibrate(d, bad)
    bad = d.copy()
    bad[0] = np.inf
    with pytest.raises(ValueError, match="displacement contains 1 non-finite"):
        sensor.calibrate(bad, f)
    with pytest.raises(ValueError, match="at least 3 points"):
        sensor.calibrate(d[:2], f[:2])
    with pytest.raises(ValueError, match="at least 4 points"):
        sensor.calibrate(d[:3], f[:3], quadratic=True)
    with pytest.raises(ValueError, match="zero variance"):
        sensor.calibrate(np.full(100, 1e-5), f)
    with pytest.raises(ValueError, match="force_noise must be positive"):
        sensor.calibrate(d, f, force_noise=-1.0)
    with pytest.raises(ValueError, match="needs force_noise"):
        sensor.calibrate(d, f, displacement_noise=1e-8)
    with pytest.raises(ValueError, match="backend"):
        sensor.calibrate(d, f, backend="scipy")
    # wrong rank: the shape annotation (run-time checked in tests) or the host check rejects it
    with pytest.raises((ValueError, TypeError), match="1-D|displacement"):
        sensor.calibrate(d[None], f[None])


def test_calibrate_status_not_converged_and_not_moved():
    d, f = _line_data()
    r = sensor.calibrate(d, f, max_steps=1, throw=False)
    assert not bool(r.converged) and int(r.status_code) == 1
    assert "not converged" in r.status
    # no force at all: the null-model start is the solution; the status says it did not move
    z = sensor.calibrate(d, np.zeros_like(f))
    assert bool(z.converged) and not bool(z.ok) and "did not move" in z.status
    # a start at the optimum: same diagnosis
    best = sensor.calibrate(d, f, force_noise=SIGMA_F)
    again = sensor.calibrate(d, f, force_noise=SIGMA_F, k0=best.k, offset0=best.offset)
    assert "did not move" in again.status and float(again.k) == pytest.approx(float(best.k))


@pytest.mark.slow
def test_calibrate_throw_and_batched_status():
    d, f = _line_data()
    with pytest.raises(Exception, match="maximum number of steps"):
        sensor.calibrate(d, f, max_steps=1, throw=True)
    rb = jax.vmap(lambda ff: sensor.calibrate(d, ff, throw=False))(jnp.stack([f, 0 * f]))
    assert list(rb.status) == [sensor.STATUS_MESSAGES[0], sensor.STATUS_MESSAGES[3]]


def _protocol_fits(key, known):
    d = sim.simulate_calibration(key)
    S, C, N = d.displacement.shape
    r = jax.vmap(lambda dd, ff: sensor.calibrate(
        dd, ff, force_noise=d.force_noise if known else None,
        displacement_noise=d.displacement_noise if known else None, throw=False))(
        d.displacement.reshape(S * C, N), d.force.reshape(S * C, N))
    return jax.tree.map(lambda a: a.reshape((S, C) + a.shape[1:]), r), d.k_true


def _monte_carlo(known, n_seeds=200):
    keys = jax.random.split(jax.random.key(5), n_seeds)
    fits, k_true = jax.jit(jax.vmap(lambda k: _protocol_fits(k, known)))(keys)
    return jax.tree.map(np.asarray, fits), np.asarray(k_true)


@pytest.fixture(scope="module")
def monte_carlo_known():
    return _monte_carlo(True)


def test_simulated_calibration_recovers_k(monte_carlo_known):
    """Acceptance: 20 compressions × 3 sensors (k spread 1 N/m): mean k within ±0.5 N/m."""
    fits, k_true_all = monte_carlo_known
    k_true = k_true_all[0]
    assert np.mean(k_true) == pytest.approx(K_TRUE) and np.std(k_true, ddof=1) == pytest.approx(1)
    first = jax.tree.map(lambda a: a[0], fits)  # one protocol
    S, C = first.k.shape
    assert np.all(first.ok)
    agg = sensor.aggregate(first, np.repeat(np.arange(S), C).reshape(S, C))
    print(f"\nk = {agg.overall}; sensors {agg.between}")
    assert abs(agg.overall.mean - K_TRUE) <= 0.5
    assert agg.overall.n == 60 and agg.n_excluded == 0 and len(agg.groups) == 3
    for s, g in agg.groups.items():
        assert abs(g.mean - k_true[s]) < 0.5
    per_seed = fits.k.mean(axis=(1, 2))
    print(f"mean k of each of {len(per_seed)} protocols: max |error| "
          f"{np.abs(per_seed - K_TRUE).max():.3f} N/m")
    assert np.all(np.abs(per_seed - K_TRUE) <= 0.5)  # every one of the 200 protocols
    # the effective thickness: ≈ 5.2 % below the nominal 100 µm
    data = sim.simulate_calibration(jax.random.key(11))
    joint = sim.published_joint()
    th = jax.vmap(lambda dd, ff: sensor.fit_thickness(dd, ff, joint, force_noise=SIGMA_F,
                                                       throw=False))(
        data.displacement.reshape(S * C, -1), data.force.reshape(S * C, -1))
    assert np.all(np.asarray(th.ok))
    print(f"thickness {1e6 * float(jnp.mean(th.t)):.3f} µm, "
          f"{float(jnp.mean(th.thickness_difference)):+.2f} % of nominal")
    assert float(jnp.mean(th.thickness_difference)) == pytest.approx(-5.18, abs=0.02)
    assert float(jnp.mean(th.stiffness_difference)) == pytest.approx(-14.75, abs=0.1)


def _check_honest(fits, k_true, label):
    err = fits.k - k_true[:, :, None]
    se = fits.k_se
    assert fits.ok.all()
    ratio = se.mean() / err.std(ddof=1)
    coverage = np.mean(np.abs(err) <= se)
    print(f"\n{label}: SE ratio {ratio:.4f}, coverage {coverage:.4f}, "
          f"mean error {err.mean():+.4f} N/m over {err.size} fits")
    assert 0.85 <= ratio <= 1.15
    assert 0.63 <= coverage <= 0.73
    assert abs(err.mean()) < 0.05


def test_standard_errors_are_honest(monte_carlo_known):
    """Acceptance: over 200 seeds × 60 fits, mean SE / observed scatter in 0.85–1.15 and the 1σ
    interval covers the truth in 63–73 % of the fits (known reference and HP-code noise)."""
    _check_honest(*monte_carlo_known, "known noise")


@pytest.mark.slow
def test_standard_errors_are_honest_residual_estimate():
    """The same with the noise unknown: residual-based σ with dof correction."""
    _check_honest(*_monte_carlo(False), "residual estimate")


def _check_gradient(fn, f, name, idx=(0, 37, 71, 99), h=1e-6):
    g = np.asarray(jax.grad(fn)(jnp.asarray(f)))
    assert np.all(np.isfinite(g))
    fd = []
    for i in idx:
        e = np.zeros_like(f)
        e[i] = h
        fd.append((float(fn(jnp.asarray(f + e))) - float(fn(jnp.asarray(f - e)))) / (2 * h))
    fd = np.array(fd)
    rel = np.max(np.abs(g[list(idx)] - fd)) / np.max(np.abs(fd))
    print(f"\n{name}: max rel. error of the gradient vs central differences {rel:.2e}")
    assert rel <= 1e-6, name
    return g


def test_gradient_matches_finite_differences():
    """Acceptance: d k / d F_i through the implicit adjoint vs central differences (float64)."""
    d, f = _line_data()
    g = _check_gradient(lambda ff: sensor.calibrate(d, ff, force_noise=SIGMA_F).k, f, "known")
    # linear case: the exact least-squares gradient is the first row of the pseudo-inverse
    A = np.stack([d, np.ones_like(d)], 1)
    np.testing.assert_allclose(g, np.linalg.pinv(A)[0], rtol=1e-8, atol=1e-12)


@pytest.mark.slow
def test_gradient_matches_finite_differences_other_fits():
    d, f = _line_data()
    _check_gradient(
        lambda ff: sensor.calibrate(d, ff, force_noise=SIGMA_F, displacement_noise=60e-9).k,
        f, "errors in both variables",
    )
    # F is linear in (k, offset, q): no truncation error, so a larger step beats solver noise
    _check_gradient(lambda ff: sensor.calibrate(d, ff, quadratic=True, rtol=1e-13, atol=1e-13).k,
                    f, "quadratic", h=1e-4)
    _check_gradient(
        lambda ff: sensor.fit_thickness(d, ff, sim.published_joint(), rtol=1e-13, atol=1e-13).t,
        f, "thickness", h=1e-4,
    )


@pytest.mark.parametrize(
    "kw",
    [
        dict(force_noise=SIGMA_F),
        pytest.param(dict(), marks=pytest.mark.slow),
        pytest.param(dict(quadratic=True, force_noise=SIGMA_F), marks=pytest.mark.slow),
        pytest.param(dict(force_noise=SIGMA_F, displacement_noise=60e-9), marks=pytest.mark.slow),
    ],
)
def test_jaxopt_backend_agrees(kw):
    pytest.importorskip("jaxopt")
    d, f = _line_data()
    a = sensor.calibrate(d, f, **kw)
    b = sensor.calibrate(d, f, backend="jaxopt", **kw)
    assert b.status == "ok"
    for name in ("k", "offset", "k_se"):
        assert float(getattr(b, name)) == pytest.approx(float(getattr(a, name)), rel=1e-8), name


@pytest.mark.slow
def test_jaxopt_backend_agrees_thickness():
    pytest.importorskip("jaxopt")
    d, f = _line_data()
    ta = sensor.fit_thickness(d, f, sim.published_joint(), force_noise=SIGMA_F)
    tb = sensor.fit_thickness(d, f, sim.published_joint(), force_noise=SIGMA_F, backend="jaxopt")
    assert float(tb.t) == pytest.approx(float(ta.t), rel=1e-8)


def test_jaxopt_missing_gives_clear_import_error(monkeypatch):
    monkeypatch.setitem(sys.modules, "jaxopt", None)
    d, f = _line_data()
    with pytest.raises(ImportError, match=r"pip install 'hpjax\[jaxopt\]'"):
        sensor.calibrate(d, f, backend="jaxopt")


def test_aggregate_arrays_and_exclusion():
    a = sensor.aggregate(np.array([1.0, 2.0, 3.0, np.nan]), groups=[0, 0, 1, 1])
    assert a.overall.mean == 2.0 and a.overall.std == 1.0 and a.n_excluded == 1
    assert a.groups[0].mean == 1.5 and a.groups[1].n == 1
    assert a.between.mean == pytest.approx(2.25)
    with pytest.raises(ValueError, match="labels"):
        sensor.aggregate([1.0, 2.0], groups=[0])
