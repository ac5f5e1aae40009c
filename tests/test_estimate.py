"""The fine phase estimator on rendered snapshots with known truth."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import hpjax
from hpjax import Camera, HPCode, Pose, estimate_phase, render_image
from hpjax.estimate import STATUS_NAMES, EstimatorConfig

S = 128


def _batch(code, n, *, seed=0, psf=1.0, spread=3.0, size=S):
    cam = Camera((size, size), pixel_size=1.0, psf_sigma=psf)
    rng = np.random.default_rng(seed)
    xs = size / 2 + rng.uniform(-spread, spread, n)
    ys = size / 2 + rng.uniform(-spread, spread, n)
    th = rng.uniform(-np.pi, np.pi, n)
    imgs = render_image(code, Pose(jnp.asarray(xs), jnp.asarray(ys), jnp.asarray(th)), cam)
    rough = Pose(xs + rng.normal(0, 0.3, n), ys + rng.normal(0, 0.3, n),
                 th + rng.normal(0, 0.01, n))
    return imgs, rough, (xs, ys, th)


def _errors(est, truth, period):
    xs, ys, th = truth
    dx = np.asarray(est.pose.x) - xs
    dy = np.asarray(est.pose.y) - ys
    dth = np.angle(np.exp(1j * (np.asarray(est.pose.theta) - th)))
    dp = np.asarray(est.pixel_period) / period - 1
    return dx, dy, dth, dp


@pytest.fixture(scope="module")
def ideal():
    code = HPCode(33, 4.0, marker_id=5)
    imgs, rough, truth = _batch(code, 12)
    # the first 8 (one vmapped chunk of the estimator: one compilation)
    return (code, imgs[:8], Pose(rough.x[:8], rough.y[:8], rough.theta[:8]),
            tuple(a[:8] for a in truth))


def test_ideal_accuracy(ideal):
    """Ideal images at the smallest period, 4 px (S = 128): measured ≈ 4e-6 px std, 8e-6 px max
    (≈ 2e-7 px at 8 px, see test_detect); the acceptance bar is 1e-4 px std, 3e-4 px max."""
    code, imgs, rough, truth = ideal
    est = estimate_phase(imgs, rough, np.full(8, 4.0 * 1.04), n_modules=code.n_modules)
    assert np.all(np.asarray(est.status) == 0)
    dx, dy, dth, dp = _errors(est, truth, 4.0)
    assert np.std(dx) < 2e-5 and np.std(dy) < 2e-5
    assert np.max(np.abs(dx)) < 5e-5 and np.max(np.abs(dy)) < 5e-5
    assert np.std(dth) < 1e-6
    assert np.max(np.abs(dp)) < 1.2e-4  # measured 6.9e-5 (a common bias); acceptance 2e-4


@pytest.mark.parametrize("marker_id", [0, 511])
def test_asymmetric_content_does_not_bias(marker_id):
    """The corner finder and removed ID dots break the code's symmetry: the frequency passes
    alone are biased by ≈ 1e-4 px (8 px period); the symmetric passes remove that bias (left:
    3.2e-7 px max for ID 0, 1.05e-6 px for ID 511, whose ID row reaches the mask's outer tail)."""
    code = HPCode(33, 8.0, marker_id)
    imgs, rough, truth = _batch(code, 4, seed=3, size=256)
    dx, dy, *_ = _errors(estimate_phase(imgs, rough, np.full(4, 8.0), n_modules=33), truth, 8.0)
    one_pass = estimate_phase(imgs, rough, np.full(4, 8.0), n_modules=33,
                        config=EstimatorConfig(symmetric_passes=0))
    dx1, dy1, *_ = _errors(one_pass, truth, 8.0)
    assert np.max(np.abs(np.r_[dx, dy])) < 1.5e-6
    assert np.max(np.abs(np.r_[dx1, dy1])) > 30 * np.max(np.abs(np.r_[dx, dy]))


def test_smallest_period_symmetric_bias():
    """At the smallest period, 4 px (2 px modules), the sampled mask is least symmetric."""
    code = HPCode(33, 4.0, 511)
    imgs, rough, truth = _batch(code, 4, seed=3)
    dx, dy, *_ = _errors(estimate_phase(imgs, rough, np.full(4, 4.0), n_modules=33), truth, 4.0)
    # measured 6.6e-5 (7.1e-5 for ID 0); the acceptance bar, at 5 px and up, is 3e-4 max
    # (2.3e-5 measured at 5 px)
    assert np.max(np.abs(np.r_[dx, dy])) < 1e-4


def test_period_range():
    """Pixel periods from 4 px to S/4 px are measured (S = 128 here)."""
    for period, tol in ((4.0, 1e-4), (32.0, 1e-4)):
        code = HPCode(33, period)
        imgs, rough, truth = _batch(code, 2, seed=1)
        est = estimate_phase(imgs, rough, np.full(2, period * 0.9), n_modules=33)
        dx, dy, dth, dp = _errors(est, truth, period)
        assert np.all(np.asarray(est.status) == 0), period
        assert np.max(np.abs(np.r_[dx, dy])) < tol, (period, dx, dy)


def test_polarity_and_odd_centre():
    """Dark dots and N = 4k+3 (a gap at the centre) refer to the same centre."""
    for n in (33, 31):
        code = HPCode(n, 4.0)
        imgs, rough, truth = _batch(code, 4, seed=2)  # (N = 33: the batch of 4 of the others)
        bright = estimate_phase(imgs, rough, np.full(4, 4.0), n_modules=n)
        dark = estimate_phase(1.0 - imgs, rough, np.full(4, 4.0), n_modules=n, polarity="dark")
        for est in (bright, dark):
            dx, dy, *_ = _errors(est, truth, 4.0)
            assert np.max(np.abs(np.r_[dx, dy])) < 1.5e-4
        np.testing.assert_allclose(np.asarray(dark.pose.x), np.asarray(bright.pose.x), atol=1e-4)


def test_per_direction_figures(ideal):
    code, imgs, rough, truth = ideal
    est = estimate_phase(imgs[:4], Pose(rough.x[:4], rough.y[:4], rough.theta[:4]), np.full(4, 4.0),
                         n_modules=33)
    for name in ("period_u", "period_v"):
        np.testing.assert_allclose(np.asarray(getattr(est, name)), 4.0, rtol=3e-4)
    for name in ("theta_u", "theta_v"):
        np.testing.assert_allclose(np.angle(np.exp(1j * (np.asarray(getattr(est, name))
                                                         - truth[2][:4]))), 0, atol=5e-5)
    assert np.all(np.abs(np.asarray(est.non_orthogonality)) < 5e-5)
    assert np.all(np.asarray(est.peak_power) > 0.05)
    assert np.all(np.asarray(est.residual_rms) < 0.05)


def test_vmap_equals_single_and_jit(ideal):
    code, imgs, rough, truth = ideal
    r = Pose(rough.x[:4], rough.y[:4], rough.theta[:4])
    batch = estimate_phase(imgs[:4], r, np.full(4, 4.0), n_modules=33)
    one = estimate_phase(imgs[1], Pose(rough.x[1], rough.y[1], rough.theta[1]), 4.0, n_modules=33)
    np.testing.assert_allclose(float(one.pose.x), float(batch.pose.x[1]), atol=1e-9)
    np.testing.assert_allclose(float(one.pose.theta), float(batch.pose.theta[1]), atol=1e-11)
    looped = jax.vmap(
        lambda im, x, y, t: estimate_phase(im, Pose(x, y, t), 4.0, n_modules=33).pose.x)
    np.testing.assert_allclose(np.asarray(looped(imgs[:4], r.x, r.y, r.theta)),
                               np.asarray(batch.pose.x), atol=1e-9)


def _pose_of_pixels(ideal):
    """The pose (x, y, θ, period) of the first ideal snapshot as a function of its pixels, a
    direction in pixel space and its central finite difference."""
    code, imgs, rough, truth = ideal
    img = imgs[0]
    r = Pose(rough.x[0], rough.y[0], rough.theta[0])

    def f(im):
        e = estimate_phase(im, r, 4.0, n_modules=33)
        return jnp.stack([e.pose.x, e.pose.y, e.pose.theta, e.pixel_period])

    direction = jax.random.normal(jax.random.key(0), img.shape, img.dtype) * 1e-2
    eps = 1e-3
    fd = (f(img + eps * direction) - f(img - eps * direction)) / (2 * eps)
    return f, img, direction, fd


def test_gradient_wrt_pixels_matches_finite_differences(ideal):
    """The reverse-mode (vjp) derivative of the pose w.r.t. the pixels agrees with central
    finite differences (forward mode: the servo's gain slope, and the slow test below)."""
    f, img, direction, fd = _pose_of_pixels(ideal)
    grad_x = jax.grad(lambda im: f(im)[0])(img)
    assert np.all(np.isfinite(np.asarray(grad_x)))
    np.testing.assert_allclose(float(jnp.vdot(grad_x, direction)), float(fd[0]), rtol=1e-4,
                               atol=1e-9)


@pytest.mark.slow
def test_forward_derivative_wrt_pixels_matches_finite_differences(ideal):
    """The forward-mode (jvp) derivative of the whole pose agrees with finite differences."""
    f, img, direction, fd = _pose_of_pixels(ideal)
    _, tangent = jax.jvp(f, (img,), (direction,))
    np.testing.assert_allclose(np.asarray(tangent), np.asarray(fd), rtol=1e-4, atol=1e-9)


def test_float32(ideal):
    """float32 snapshots give float32 poses within ≈ 2e-5 px (documented figure)."""
    code, imgs, rough, truth = ideal
    est = estimate_phase(imgs[:4].astype(jnp.float32),
                   Pose(rough.x[:4], rough.y[:4], rough.theta[:4]), np.full(4, 4.0),
                   n_modules=33)
    assert est.pose.x.dtype == jnp.float32
    dx, dy, *_ = _errors(est, tuple(t[:4] for t in truth), 4.0)
    assert np.max(np.abs(np.r_[dx, dy])) < 1e-4


def test_bad_elements_get_a_status_not_an_exception(ideal):
    code, imgs, rough, truth = ideal
    bad = jnp.stack([imgs[0], jnp.zeros_like(imgs[0]), imgs[1].at[3, 3].set(jnp.nan),
                     jax.random.normal(jax.random.key(1), imgs[0].shape)])
    est = estimate_phase(bad, Pose(rough.x[:4], rough.y[:4], rough.theta[:4]), np.full(4, 4.0),
                   n_modules=33)
    status = [STATUS_NAMES[int(s)] for s in np.asarray(est.status)]
    assert status[0] == "ok"
    assert status[1] != "ok" and status[2] == "non-finite" and status[3] != "ok"


def test_input_validation():
    with pytest.raises(ValueError, match="snapshots"):
        estimate_phase(np.zeros((8, 9)), Pose(4.0, 4.0, 0.0), 4.0)
    with pytest.raises(ValueError, match="polarity"):
        estimate_phase(np.zeros((16, 16)), Pose(8.0, 8.0, 0.0), 4.0, polarity="grey")
    assert hpjax.EstimatorConfig is EstimatorConfig


def test_symmetric_pass_count_follows_periods_per_snapshot():
    """One symmetric pass where the snapshot spans ≥ 12 periods, two below or when the period
    is unknown; an explicit count is kept, and ``with_band_window`` fixes it for a jit."""
    from hpjax.estimate import with_band_window
    from hpjax.estimate._phase_config import symmetric_pass_count

    auto = EstimatorConfig()
    assert symmetric_pass_count(256, 8.0, auto) == 1  # 32 periods
    assert symmetric_pass_count(128, 32.0, auto) == 2  # 4 periods: a partly seen code
    assert symmetric_pass_count(256, None, auto) == 2
    assert symmetric_pass_count(256, 8.0, EstimatorConfig(symmetric_passes=2)) == 2
    fixed = with_band_window(auto, 256, 8.0)
    assert fixed.symmetric_passes == 1 and fixed.band_window is not None
    assert with_band_window(EstimatorConfig(symmetric_passes=0), 256, 8.0).symmetric_passes == 0


def test_patch_symmetric_mask_reaches_into_the_background():
    """``layout="patch"``: a negative ``symmetric_side_border`` moves the symmetric mask's 50 %
    edge out by that many modules on all four sides; the frequency passes' mask stays."""
    from hpjax.estimate._phase_masks import periodic_area_weight

    n = 9
    edge = jnp.asarray([n / 2])
    zero = jnp.zeros(1)
    for border, expect in ((0.0, n / 2), (-0.5, n / 2 + 0.5)):
        cfg = EstimatorConfig(layout="patch", symmetric_side_border=border)
        for u, v in ((jnp.asarray([expect]), zero), (zero, jnp.asarray([-expect]))):
            assert float(periodic_area_weight(u, v, cfg.mask(n), symmetric=True)[0]) == \
                pytest.approx(0.5, abs=1e-6)
        assert float(periodic_area_weight(edge, zero, cfg.mask(n))[0]) == \
            pytest.approx(0.5, abs=1e-6)


def test_first_pass_fundamentals_alone_same_poses(ideal):
    """The first frequency pass fits the fundamentals alone, from the central ±1 σ of the
    spectral windows, by default; fitting the diagonals too (``first_pass_diagonals``, for small
    noisy snapshots) or from the whole windows (``first_pass_sigmas=None``) gives the same
    poses on ideal images (the second pass fits all four from the whole windows either way)."""
    code, imgs, rough, truth = ideal
    r = Pose(rough.x[:4], rough.y[:4], rough.theta[:4])
    fast = estimate_phase(imgs[:4], r, np.full(4, 4.0), n_modules=33)
    for config in (EstimatorConfig(first_pass_diagonals=True),
                   EstimatorConfig(first_pass_sigmas=None)):
        full = estimate_phase(imgs[:4], r, np.full(4, 4.0), n_modules=33, config=config)
        np.testing.assert_allclose(np.asarray(fast.pose.x), np.asarray(full.pose.x), atol=2e-6)
        np.testing.assert_allclose(np.asarray(fast.pose.y), np.asarray(full.pose.y), atol=2e-6)
        np.testing.assert_allclose(np.asarray(fast.pose.theta), np.asarray(full.pose.theta),
                                   atol=2e-7)
    with pytest.raises(ValueError, match="first_pass_sigmas"):
        EstimatorConfig(first_pass_sigmas=0.0)


def test_symmetric_window_same_poses_and_its_period_limit(ideal):
    """With concrete periods the symmetric passes work on a window that holds their mask
    (112 px of S = 128 at 4 px): the same poses as on the whole snapshot; a window too small
    for the measured period flags the elements "period-range" instead of clipping the mask."""
    from hpjax.estimate import with_band_window
    from hpjax.estimate._phase_config import symmetric_window_limits, symmetric_window_size

    code, imgs, rough, truth = ideal
    auto = EstimatorConfig()
    assert symmetric_window_size(S, 4.0, 33, auto) == 112
    assert symmetric_window_size(S, None, 33, auto) == S  # unknown periods: the whole
    assert symmetric_window_size(256, 8.0, 33, auto) == 208
    assert symmetric_window_limits(256, 208, auto.mask(33)) == (pytest.approx(5.15, abs=0.01),
                                                                 False)
    assert with_band_window(auto, 256, 8.0, max_period=8.0).symmetric_window == 208
    assert with_band_window(auto, 256, 8.0).symmetric_window is None
    r = Pose(rough.x[:4], rough.y[:4], rough.theta[:4])
    window = estimate_phase(imgs[:4], r, np.full(4, 4.0), n_modules=33)
    whole = estimate_phase(imgs[:4], r, np.full(4, 4.0), n_modules=33,
                     config=EstimatorConfig(symmetric_window=S))
    for a, b in ((window.pose.x, whole.pose.x), (window.pose.y, whole.pose.y)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=0, atol=1e-9)
    small = estimate_phase(imgs[:4], r, np.full(4, 4.0), n_modules=33,
                     config=EstimatorConfig(symmetric_window=64))  # serves modules ≤ 1.4 px
    assert [STATUS_NAMES[int(k)] for k in np.asarray(small.status)] == ["period-range"] * 4
    with pytest.raises(ValueError, match="symmetric_window"):
        EstimatorConfig(symmetric_window=63)


@pytest.mark.parametrize("n_modules, module_px", [(17, 2.0), (33, 2.0), (33, 8.0)])
def test_symmetric_mask_matches_its_definition(n_modules, module_px):
    """The symmetric mask (one step per axis where its body and corner edges lie apart) equals
    the code square less the ID row's border and its mirror and less all four 8×8 corners, each
    edge a C³ septic step (numpy reference, four steps)."""
    from hpjax.estimate._phase_masks import edges_apart, periodic_area_weight
    from hpjax.layout import FINDER_SIZE

    cfg = EstimatorConfig()
    m = cfg.margins
    assert edges_apart(cfg.mask(n_modules))
    g = np.linspace(-n_modules / 2 - 2, n_modules / 2 + 2, 301)
    u, v = np.meshgrid(g, g)
    got = np.asarray(periodic_area_weight(jnp.asarray(u), jnp.asarray(v), cfg.mask(n_modules),
                                          symmetric=True, module_px=module_px))

    def septic(t):
        x = np.clip(t / 2.2584 + 0.5, 0, 1)
        return x**4 * (35 - 84 * x + 70 * x**2 - 20 * x**3)

    shrink = min(1.0, max(0.25, (n_modules - 17) / 16))
    tw, half = m.symmetric_taper * shrink, n_modules / 2
    inner_u = half - cfg.symmetric_side_border * shrink - tw / 2
    inner_v = half - (m.symmetric_border + m.blur / module_px) * shrink - tw / 2
    corner = m.symmetric_corner + m.symmetric_corner_blur / module_px
    edge = max(half - (FINDER_SIZE + 1) - corner * shrink - tw / 2, 1.0)  # finder + separator
    au, av = np.abs(u), np.abs(v)
    want = (septic((inner_u - au) / tw) * septic((inner_v - av) / tw)
            * (1 - septic((au - edge) / tw) * septic((av - edge) / tw)))
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-12)


def test_status_vocabulary_and_readable_results(ideal):
    """Statuses are an eqx.Enumeration; the codes, names and a result's repr agree."""
    from hpjax.estimate import EstimateStatus, PhaseEstimate

    assert STATUS_NAMES == {0: "ok", 1: "weak-signal", 2: "fit-residual", 3: "non-finite",
                            4: "period-range", 5: "bad-polarity"}
    assert EstimateStatus[EstimateStatus.bad_polarity] == "bad-polarity"
    code, imgs, rough, truth = ideal
    r = Pose(rough.x[:4], rough.y[:4], rough.theta[:4])
    est = estimate_phase(imgs[:4], r, np.full(4, 4.0), n_modules=33)
    assert isinstance(est, PhaseEstimate)
    assert list(est.status_names) == ["ok"] * 4 and bool(np.all(est.ok))
    one = jax.tree_util.tree_map(lambda a: a[1], est)
    text = repr(one)
    assert text.startswith("PhaseEstimate(x=") and "status='ok'" in text
    for value, unit in ((one.pose.x, "px"), (one.pose.y, "px"), (one.pose.theta, "rad"),
                        (one.pixel_period, "px")):
        assert f"{float(value):.6f} {unit}" in text
    assert "'ok', 'ok', 'ok', 'ok'" in repr(est)


def test_status_limits_are_applied(ideal):
    """``min_peak`` and ``max_residual`` set the "weak-signal" and "fit-residual" statuses (the
    ideal snapshots' peak power is ≈ 0.1–0.3 and their residual ≈ 1e-3 rad)."""
    code, imgs, rough, truth = ideal
    r = Pose(rough.x[:4], rough.y[:4], rough.theta[:4])
    base = estimate_phase(imgs[:4], r, np.full(4, 4.0), n_modules=33)
    for config, name in ((EstimatorConfig(min_peak=0.99), "weak-signal"),
                         (EstimatorConfig(max_residual=1e-9), "fit-residual")):
        est = estimate_phase(imgs[:4], r, np.full(4, 4.0), n_modules=33, config=config)
        assert list(est.status_names) == [name] * 4
        # the limits change only the status, not the numbers
        np.testing.assert_array_equal(np.asarray(est.pose.x), np.asarray(base.pose.x))


@pytest.mark.parametrize("polarity", [0.0, 2.0, np.nan, np.array([1.0, 0.0, 1.0, 1.0]), "grey"])
def test_polarity_is_checked_at_the_boundary(ideal, polarity):
    """A polarity other than "bright"/"dark"/±1 is refused before any work (0.0 used to be
    taken as dark and returned status ok with x 4.6 px off)."""
    code, imgs, rough, truth = ideal
    r = Pose(rough.x[:4], rough.y[:4], rough.theta[:4])
    with pytest.raises(ValueError, match="polarity must be 'bright', 'dark', \\+1 or -1"):
        estimate_phase(imgs[:4], r, np.full(4, 4.0), n_modules=33, polarity=polarity)


def test_traced_polarity_gets_a_status(ideal):
    """Inside a jit the polarity is traced: a sign other than ±1 gives "bad-polarity", ±1 the
    same poses as outside."""
    from hpjax.estimate import with_band_window

    code, imgs, rough, truth = ideal
    r = Pose(rough.x[:4], rough.y[:4], rough.theta[:4])
    config = with_band_window(EstimatorConfig(), S, 4.0, max_period=4.0)
    run = jax.jit(lambda im, ro, sign: estimate_phase(im, ro, np.full(4, 4.0), n_modules=33,
                                                      polarity=sign, config=config))
    est = run(imgs[:4], r, jnp.asarray([1.0, 0.0, 1.0, jnp.nan]))
    assert list(est.status_names) == ["ok", "bad-polarity", "ok", "bad-polarity"]
    outside = estimate_phase(imgs[:4], r, np.full(4, 4.0), n_modules=33)
    np.testing.assert_allclose(np.asarray(est.pose.x)[[0, 2]], np.asarray(outside.pose.x)[[0, 2]],
                               rtol=0, atol=1e-9)


@pytest.mark.parametrize("n_modules, layout", [(34, "hp"), (15, "hp"), (16, "hp"),
                                               (True, "hp"), (8, "patch"), (1, "patch")])
def test_n_modules_is_checked(n_modules, layout):
    """N must be an odd integer ≥ 17 for an HP code (≥ 3 for a dot patch): refused before any
    work, also for a caller's own jit (N is static)."""
    from hpjax.estimate._phase import _estimate_batch

    config = EstimatorConfig(layout=layout)
    snaps = np.zeros((1, 64, 64))
    with pytest.raises(ValueError, match="n_modules must be"):
        estimate_phase(snaps, Pose(32.0, 32.0, 0.0), 4.0, n_modules=n_modules, config=config)
    with pytest.raises(ValueError, match="n_modules must be"):
        rough = Pose(jnp.full(1, 32.0), jnp.full(1, 32.0), jnp.zeros(1))
        _estimate_batch(jnp.asarray(snaps), rough, jnp.full(1, 4.0), jnp.ones(1), n_modules,
                        config)


def test_config_checks():
    for bad in (dict(layout="grid"), dict(passes=0), dict(iterations=0), dict(band_window=4)):
        with pytest.raises(ValueError, match="EstimatorConfig"):
            EstimatorConfig(**bad)


def _illumination(images, kind, direction, span):
    """Images (contrast 1, substrate 0) under an additive ramp of 1.5 contrasts (3000 DN at
    2000 DN contrast) or a gain 0.5 → 1 over a 512 px frame, along x, y or the diagonal;
    ``span`` the images' share of that frame. A substrate of 0.5 makes the gain act on a
    background as well as on the code."""
    t = np.arange(images.shape[-1]) / (images.shape[-1] - 1) * span
    f = {"x": t[None, :], "y": t[:, None], "diagonal": (t[None, :] + t[:, None]) / 2}[direction]
    base = np.asarray(images) + 0.5
    return base + 1.5 * f if kind == "ramp" else base * (0.5 + 0.5 * f)


@pytest.mark.parametrize("kind", ["ramp", "gain"])
def test_illumination_does_not_bias_the_centre(ideal, kind):
    """An additive ramp (3000 DN over 512 px at 2000 DN contrast) or a gain 0.5 → 1 over 512 px,
    along x, y or the diagonal, moved the centre by up to 9.8e-3 px (ramp) and 4.4e-3 px (gain)
    at 4 px periods, S = 128 (odd about the centre, they leak into the symmetric passes'
    phases); the symmetric passes now fit them out under their mask: measured within 1.7e-7 px
    of the ideal images' poses, θ unchanged (the frequency passes see no ramp: ≤ 2.9e-6 rad)."""
    code, imgs, rough, truth = ideal
    r = Pose(rough.x[:4], rough.y[:4], rough.theta[:4])
    t4 = tuple(t[:4] for t in truth)
    base = estimate_phase(imgs[:4], r, np.full(4, 4.0), n_modules=33)
    for direction in ("x", "y", "diagonal"):
        lit = _illumination(imgs[:4], kind, direction, (S - 1) / 511)
        est = estimate_phase(lit, r, np.full(4, 4.0), n_modules=33)
        assert list(est.status_names) == ["ok"] * 4, direction
        dx, dy, dth, _ = _errors(est, t4, 4.0)
        assert np.max(np.hypot(dx, dy)) < 2e-3, direction  # the acceptance bound
        # against the ideal images' poses (their own error is ≈ 1e-5 px at 4 px)
        shift = np.hypot(np.asarray(est.pose.x - base.pose.x),
                         np.asarray(est.pose.y - base.pose.y))
        assert np.max(shift) < 1e-6, (direction, shift)
        assert np.max(np.abs(dth)) < 1e-5, direction


@pytest.mark.slow
def test_illumination_detect_on_a_frame():
    """detect on a noise-free 512² frame (N = 33, 8 px, 1000 DN substrate, 2000 DN contrast)
    under a diagonal ramp 0 → 3000 DN and a diagonal gain 0.5 → 1: the centre within 2e-3 px
    (it was 9.3e-3 and 3.5e-3 px off; ≤ 1.2e-7 px now). Slow: ≈ 27 s on a loaded 2-core
    machine, most of it detect's compilations at 512²."""
    code = HPCode(33, 8.0, 300)
    cam = Camera((512, 512), pixel_size=1.0, psf_sigma=1.0, background=1000.0, contrast=2000.0)
    truth = Pose(251.3, 262.7, 0.4)
    img = np.asarray(render_image(code, truth, cam))
    t = np.arange(512) / 511
    f = (t[None, :] + t[:, None]) / 2
    for label, lit in (("ramp", img + 3000.0 * f), ("gain", img * (0.5 + 0.5 * f))):
        (m,) = [m for m in hpjax.detect(lit, period=8.0, snapshot=256) if m.status == "ok"]
        assert m.id == 300, label
        err = np.hypot(float(m.pose.x) - truth.x, float(m.pose.y) - truth.y)
        assert err < 2e-3, (label, err)
        assert err < 2e-5, (label, err)  # regression bar (measured ≤ 1e-6 px)
        assert abs(float(m.pose.theta) - truth.theta) < 1e-5, label
