"""hpjax.bounds.crlb: the Cramér–Rao bound of the pose, and refine's efficiency against it."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import hpjax
from hpjax.bounds import CRLB, crlb
from hpjax.estimate._marker import Marker
from hpjax.estimate._refine import refine
from hpjax.render import expose

CODE = hpjax.HPCode(17, period=6.0)
POSE = hpjax.Pose(40.3, 39.6, 0.1)
CAM = hpjax.Camera((80, 80), pixel_size=1.0, psf_sigma=1.0, background=0.2, contrast=0.6,
                   read_noise=0.02)
ALL = ("background", "contrast", "psf_sigma")


def _assert_same_fisher(a, b, atol=1e-9):
    """Equal Fisher matrices, compared as correlation-like (diagonally scaled) matrices."""
    a, b = np.asarray(a), np.asarray(b)
    d = np.sqrt(np.diag(b))
    np.testing.assert_allclose(a / np.outer(d, d), b / np.outer(d, d), rtol=0, atol=atol)


def test_reference_case_and_structure():
    b = crlb(CODE, POSE, CAM)
    assert isinstance(b, CRLB)
    assert b.names == ("x", "y", "theta", "pixel_size", "background", "contrast")
    assert b.noise == "read"
    assert b.std.shape == (6,) and b.fisher.shape == (6, 6)
    # reference values of this case (read noise = contrast/30): regression guard
    np.testing.assert_allclose(b.std[:3], [3.7006e-3, 3.7004e-3, 1.7383e-4], rtol=1e-3)
    assert b.x == b.std[0] and b["theta"] == b.std[2] and b.pixel_size == b.std[3]
    np.testing.assert_allclose(b.covariance @ b.fisher, np.eye(6), atol=1e-8)


def test_fisher_symmetric_positive_definite():
    f = np.asarray(crlb(CODE, POSE, CAM, nuisance=ALL).fisher)
    np.testing.assert_array_equal(f, f.T)
    assert np.all(np.linalg.eigvalsh(f) > 0)


def test_scales_exactly_with_read_noise_and_contrast():
    b1 = crlb(CODE, POSE, CAM, nuisance=ALL)
    b2 = crlb(CODE, POSE, dataclasses.replace(CAM, read_noise=0.04), nuisance=ALL)
    np.testing.assert_allclose(b2.std, 2 * b1.std, rtol=1e-10)
    # contrast × 2: the bound on every parameter the image depends on through the contrast
    # halves; background and contrast (their own scale) keep their bounds
    b3 = crlb(CODE, POSE, dataclasses.replace(CAM, contrast=1.2), nuisance=ALL)
    k = np.array([0.5, 0.5, 0.5, 0.5, 1.0, 1.0, 0.5])
    np.testing.assert_allclose(b3.std, k * b1.std, rtol=1e-8)
    # read noise only: the background level does not matter
    b4 = crlb(CODE, POSE, dataclasses.replace(CAM, background=5.0), nuisance=ALL)
    np.testing.assert_allclose(b4.std, b1.std, rtol=1e-10)


def test_closed_form_background_entries():
    """∂μ/∂background = 1 and ∂μ/∂contrast = coverage: F_bb = N/σ², F_cc = Σ cov²/σ²."""
    b = crlb(CODE, POSE, CAM)
    cov = np.asarray(hpjax.render_image(CODE, POSE, dataclasses.replace(CAM, background=0.0,
                                                                   contrast=1.0)))
    var = 0.02**2
    f = np.asarray(b.fisher)
    assert f[4, 4] == pytest.approx(80 * 80 / var, rel=1e-12)
    assert f[4, 5] == pytest.approx(cov.sum() / var, rel=1e-10)
    assert f[5, 5] == pytest.approx((cov**2).sum() / var, rel=1e-10)


def test_fisher_matches_finite_differences_of_render():
    """An independent Jacobian: central differences of the public renderer."""
    b = crlb(CODE, POSE, CAM)
    p0 = np.array([40.3, 39.6, 0.1, 1.0, 0.2, 0.6])
    steps = np.array([1e-3, 1e-3, 1e-4, 1e-4, 1e-2, 1e-2])

    def image(p):
        cam = dataclasses.replace(CAM, pixel_size=p[3], background=p[4], contrast=p[5])
        return np.asarray(hpjax.render_image(CODE, hpjax.Pose(p[0], p[1], p[2]), cam)).ravel()

    cols = []
    for j, h in enumerate(steps):
        e = np.zeros(6)
        e[j] = h
        cols.append((image(p0 + e) - image(p0 - e)) / (2 * h))
    jac = np.stack(cols, axis=1)
    f_fd = jac.T @ jac / 0.02**2
    d = np.sqrt(np.diag(f_fd))
    np.testing.assert_allclose(np.asarray(b.fisher) / np.outer(d, d), f_fd / np.outer(d, d),
                               atol=2e-5)


def test_window_around_the_code_gives_the_whole_image_bound(monkeypatch):
    """The Fisher information summed over the window around a single code (plus the count of
    background pixels outside it) equals the sum over every pixel of the image: dark dots,
    shot noise, a full well, σ fitted, one code inside and one partly outside the frame."""
    import hpjax.bounds as bounds

    cam = dataclasses.replace(CAM, shape=(112, 128), polarity="dark", gain=50.0, full_well=30.0)
    pose = hpjax.Pose(np.array([60.5, 118.4]), np.array([55.0, 30.1]), np.array([0.2, 1.1]))
    reach = bounds.window_reach(CODE, cam.pixel_size, cam.psf_sigma)
    assert bounds._code_window(CODE, cam, reach) is not None  # the window path is taken
    windowed = crlb(CODE, pose, cam, nuisance=ALL)
    monkeypatch.setattr(bounds, "_code_window", lambda *args: None)
    whole = crlb(CODE, pose, cam, nuisance=ALL)
    for k in range(2):
        _assert_same_fisher(windowed.fisher[k], whole.fisher[k], atol=1e-12)


def test_nuisance_can_only_increase_the_bound():
    b0 = crlb(CODE, POSE, CAM, nuisance=())
    b1 = crlb(CODE, POSE, CAM, nuisance=("background", "contrast"))
    b2 = crlb(CODE, POSE, CAM, nuisance=ALL)
    assert b0.names == ("x", "y", "theta", "pixel_size")
    assert np.all(b0.std <= b1.std[:4] * (1 + 1e-12))
    assert np.all(b1.std <= b2.std[:6] * (1 + 1e-12))
    assert b2.std[3] > b0.std[3]  # the pixel size correlates with the PSF and contrast
    # the smaller model's Fisher matrix is a block of the larger one
    _assert_same_fisher(b0.fisher, b2.fisher[:4, :4])
    _assert_same_fisher(b1.fisher, b2.fisher[:6, :6])


def test_shot_noise_models():
    cam = dataclasses.replace(CAM, gain=2000.0, read_noise=0.005)  # 400–1600 e⁻ per pixel
    shot = crlb(CODE, POSE, cam, noise="shot")
    gauss = crlb(CODE, POSE, cam, noise="gaussian")
    assert crlb(CODE, POSE, cam).noise == "gaussian"  # auto, shot_noise="gaussian"
    poisson = dataclasses.replace(cam, shot_noise="poisson")
    assert crlb(CODE, POSE, poisson).noise == "shot"
    # the variance-derivative term adds information, a relative ≈ 1/(2·electrons) here
    assert np.all(gauss.std <= shot.std)
    np.testing.assert_allclose(gauss.std[:3], shot.std[:3], rtol=2e-3)
    # shot noise makes the background level matter
    brighter = crlb(CODE, POSE, dataclasses.replace(cam, background=0.8), noise="shot")
    assert np.all(brighter.std[:3] > shot.std[:3])
    # a huge gain removes the shot noise: back to the read-noise bound
    read = crlb(CODE, POSE, cam, noise="read")
    huge = crlb(CODE, POSE, dataclasses.replace(cam, gain=1e12), noise="shot")
    np.testing.assert_allclose(huge.std, read.std, rtol=1e-6)


def test_quantisation_variance():
    cam = dataclasses.replace(CAM, read_noise=0.5, contrast=100.0, background=50.0)
    b8 = crlb(CODE, POSE, dataclasses.replace(cam, bits=8))
    equiv = crlb(CODE, POSE, dataclasses.replace(cam, read_noise=np.sqrt(0.25 + 1 / 12)))
    np.testing.assert_allclose(b8.std, equiv.std, rtol=1e-10)
    off = crlb(CODE, POSE, dataclasses.replace(cam, bits=8), quantization=False)
    np.testing.assert_allclose(off.std, crlb(CODE, POSE, cam).std, rtol=1e-10)


def test_no_noise_and_bad_arguments_raise():
    quiet = dataclasses.replace(CAM, read_noise=0.0)
    with pytest.raises(ValueError, match="no noise"):
        crlb(CODE, POSE, quiet)
    with pytest.raises(ValueError, match="gain"):
        crlb(CODE, POSE, CAM, noise="shot")
    with pytest.raises(ValueError, match="infinite"):
        crlb(CODE, POSE, dataclasses.replace(quiet, gain=10.0, background=0.0))
    with pytest.raises(ValueError, match="nuisance"):
        crlb(CODE, POSE, CAM, nuisance=("gain",))
    with pytest.raises(ValueError, match="noise"):
        crlb(CODE, POSE, CAM, noise="thermal")
    with pytest.raises(ValueError, match="which"):
        crlb(CODE, POSE, CAM, which=1)
    with pytest.raises(ValueError, match="poses"):
        crlb([CODE, CODE], [POSE], CAM)


def test_scene_which_and_other_codes_as_nuisance():
    codes = [hpjax.HPCode(17, 6.0, 0), hpjax.HPCode(17, 6.0, 1)]
    poses = [hpjax.Pose(32.2, 36.1, 0.05), hpjax.Pose(95.4, 35.7, -0.08)]
    cam = dataclasses.replace(CAM, shape=(72, 128))
    b0 = crlb(codes, poses, cam, which=0)
    b1 = crlb(codes, poses, cam, which=1)
    assert b1.names[:4] == ("x", "y", "theta", "pixel_size")
    assert b1.names[6:] == ("x[0]", "y[0]", "theta[0]")
    # the same Fisher matrix, parameters permuted
    perm = [6, 7, 8, 3, 4, 5, 0, 1, 2]
    _assert_same_fisher(b1.fisher, b0.fisher[np.ix_(perm, perm)])
    np.testing.assert_allclose(b1.std, np.asarray(b0.std)[perm], rtol=1e-8)
    # codes apart: each code's bound is close to its bound alone in the image
    alone = crlb(codes[1], poses[1], cam)
    np.testing.assert_allclose(b1.std[:3], alone.std[:3], rtol=0.02)
    assert b1.std[3] < alone.std[3]  # the shared pixel size is measured by both codes


def test_batched_poses_and_vmap():
    xs = jnp.array([40.3, 40.55, 39.9])
    batch = crlb(CODE, hpjax.Pose(xs, jnp.full(3, 39.6), 0.1), CAM)
    assert batch.std.shape == (3, 6) and batch.fisher.shape == (3, 6, 6)
    one = crlb(CODE, hpjax.Pose(40.55, 39.6, 0.1), CAM)
    np.testing.assert_allclose(batch.std[1], one.std, rtol=1e-12)
    vm = jax.vmap(lambda x: crlb(CODE, hpjax.Pose(x, 39.6, 0.1), CAM).std)(xs)
    np.testing.assert_allclose(vm, batch.std, rtol=1e-12)
    # sub-pixel position changes the bound only slightly (no pixel locking in the model)
    assert float(jnp.ptp(batch.std[:, 0]) / batch.std[0, 0]) < 0.02


def test_float32():
    cam = hpjax.Camera((80, 80), pixel_size=np.float32(1.0), psf_sigma=np.float32(1.0),
                       background=np.float32(0.2), contrast=np.float32(0.6),
                       read_noise=np.float32(0.02))
    pose = hpjax.Pose(np.float32(40.3), np.float32(39.6), np.float32(0.1))
    b = crlb(CODE, pose, cam)
    assert b.std.dtype == jnp.float32
    np.testing.assert_allclose(b.std, crlb(CODE, POSE, CAM).std, rtol=1e-3)


def _fd_jacobian(cam, p0, steps):
    """Central differences of the public renderer in (x, y, θ, pixel_size, background,
    contrast): (pixels, 6), an independent Jacobian."""
    def image(p):
        c = dataclasses.replace(cam, pixel_size=p[3], background=p[4], contrast=p[5])
        return np.asarray(hpjax.render_image(CODE, hpjax.Pose(p[0], p[1], p[2]), c)).ravel()

    cols = []
    for j, h in enumerate(steps):
        e = np.zeros(6)
        e[j] = h
        cols.append((image(p0 + e) - image(p0 - e)) / (2 * h))
    return np.stack(cols, axis=1)


def test_pixel_weights():
    """Weights all ones: the plain bound; 0/1 weights: the Fisher information of the weighted
    pixels alone (against finite differences of the renderer on those pixels); F(w) + F(1 − w)
    = F; a batch with its own weights per pose; bad weights raise."""
    plain = crlb(CODE, POSE, CAM)
    ones = crlb(CODE, POSE, CAM, pixel_weights=np.ones((80, 80)))
    np.testing.assert_allclose(ones.std, plain.std, rtol=1e-12)
    np.testing.assert_allclose(ones.fisher, plain.fisher, rtol=1e-12)
    right = np.zeros((80, 80))
    right[:, 40:] = 1.0
    half = crlb(CODE, POSE, CAM, pixel_weights=right)
    jac = _fd_jacobian(CAM, np.array([40.3, 39.6, 0.1, 1.0, 0.2, 0.6]),
                       np.array([1e-3, 1e-3, 1e-4, 1e-4, 1e-2, 1e-2]))
    keep = right.ravel() > 0
    f_fd = jac[keep].T @ jac[keep] / 0.02**2
    _assert_same_fisher(half.fisher, f_fd, atol=2e-5)
    assert np.all(np.asarray(half.std[:3]) > 1.3 * np.asarray(plain.std[:3]))  # half the code
    other = crlb(CODE, POSE, CAM, pixel_weights=1.0 - right)
    _assert_same_fisher(np.asarray(half.fisher) + np.asarray(other.fisher), plain.fisher,
                        atol=1e-12)
    # a batch of poses, one weight map each (and one map for all)
    xs = jnp.array([40.3, 40.6])
    poses = hpjax.Pose(xs, jnp.full(2, 39.6), 0.1)
    both = crlb(CODE, poses, CAM, pixel_weights=np.stack([right, np.ones((80, 80))]))
    np.testing.assert_allclose(both.std[0], half.std, rtol=1e-10)
    np.testing.assert_allclose(both.std[1], crlb(CODE, hpjax.Pose(40.6, 39.6, 0.1), CAM).std,
                               rtol=1e-10)
    shared = crlb(CODE, poses, CAM, pixel_weights=right)
    np.testing.assert_allclose(shared.std[0], half.std, rtol=1e-10)
    for bad in (np.ones((80, 79)), np.ones((3, 80, 80)), -right, right * np.nan):
        with pytest.raises(ValueError, match="pixel_weights"):
            crlb(CODE, POSE if bad.ndim == 2 else poses, CAM, pixel_weights=bad)


# ------------------------------------------------------------------------------------------
# Monte Carlo: refine's ML estimate against the bound
# ------------------------------------------------------------------------------------------
def _monte_carlo(n_images, cam, seed):
    """Std of refine's x, y, θ over ``n_images`` noisy images of one pose."""
    marker = Marker(id=0, pose=hpjax.Pose(40.35, 39.55, 0.101), pixel_size=1.001,
                    n_modules=17, polarity="bright", period=6.0)
    clean = hpjax.render_image(CODE, POSE, cam)
    keys = jax.random.split(jax.random.key(seed), n_images)
    noisy = jax.vmap(lambda k: expose(clean, cam, k))(keys)
    est, status = [], []
    for img in noisy:
        (mk,) = refine(img, [marker], cam)
        status.append(mk.quality["refine_status"])
        est.append([float(mk.pose.x), float(mk.pose.y), float(mk.pose.theta)])
    assert set(status) == {"converged"}
    est = np.asarray(est)
    return est.std(axis=0, ddof=1), est.mean(axis=0) - [40.3, 39.6, 0.1]


def _check_efficiency(cam, n_images, max_ratio, min_ratio, noise, seed):
    bound = crlb(CODE, POSE, cam, nuisance=ALL, noise=noise).std[:3]
    std, bias = _monte_carlo(n_images, cam, seed)
    ratio = std / np.asarray(bound)
    print(f"\nMC {n_images} images: std/CRLB (x, y, θ) = {np.round(ratio, 3)}, "
          f"bias/CRLB = {np.round(bias / np.asarray(bound), 2)}")
    assert np.all(ratio <= max_ratio)
    assert np.all(ratio >= min_ratio)  # nor is the bound beaten beyond the MC error
    # no bias beyond the Monte-Carlo error (4 standard errors of the mean)
    assert np.all(np.abs(bias) <= 4 * std / np.sqrt(n_images))


def test_refine_reaches_bound_small_monte_carlo():
    """30 images, ≤ 1.3 × the bound (the std of a 30-sample std is ≈ 13 %).

    The pixel aperture is sampled at its centre (quadrature=1) in the image, the model and the
    bound alike: the same imaging model throughout, and 5× cheaper than the default 4×4 nodes.
    """
    _check_efficiency(dataclasses.replace(CAM, quadrature=1), 30, 1.3, 0.6, "read", seed=0)


@pytest.mark.slow
def test_refine_reaches_bound_monte_carlo():
    """Acceptance: ≥ 100 noisy images, std of x, y, θ after refine ≤ 1.1 × the CRLB."""
    _check_efficiency(CAM, 400, 1.1, 0.9, "read", seed=1)


@pytest.mark.slow
def test_refine_reaches_bound_with_shot_noise():
    cam = dataclasses.replace(CAM, gain=2000.0, read_noise=0.005, quadrature=2)
    _check_efficiency(cam, 200, 1.15, 0.85, "gaussian", seed=2)


def test_repr_shows_values_and_units():
    text = repr(crlb(CODE, POSE, CAM))
    std = np.asarray(crlb(CODE, POSE, CAM).std)
    assert text.startswith("CRLB(std: x=") and "noise='read'" in text
    assert f"x={std[0]:.4g} px" in text and f"theta={std[2]:.4g} rad" in text
    assert "background=" in text and " DN" in text and "units/px" in text
    batch = repr(crlb(CODE, hpjax.Pose(np.array([40.3, 40.4]), 39.6, 0.1), CAM))
    assert "x=[" in batch and "batch=(2,)" in batch and "f64[" not in batch
