"""hpjax.refine: maximum-likelihood pose refinement against the renderer (optimistix LM)."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import hpjax
from hpjax.estimate._marker import Marker
from hpjax.estimate._refine import REFINE_STATUS, refine, refine_batch
from hpjax.estimate._refine_core import _TRACES
from hpjax.estimate._refine_core import GridCode as _GridCode
from hpjax.render._forward import noise_free_image

CODE = hpjax.HPCode(17, period=6.0)
TRUE = hpjax.Pose(40.3, 39.6, 0.1)
SHAPE = (80, 80)
CAM = hpjax.Camera(SHAPE, pixel_size=1.0, psf_sigma=1.0, background=0.2, contrast=0.6)


def _marker(pose, pixel_size=1.0, *, dx=0.05, dy=-0.05, dth=1e-3, ds=1e-3, **kw):
    """A hand-made marker: the true pose perturbed as a phase estimate would be."""
    start = hpjax.Pose(float(pose.x) + dx, float(pose.y) + dy, float(pose.theta) + dth)
    kw = {"id": 0, "n_modules": 17, "polarity": "bright", "period": 6.0} | kw
    return Marker(pose=start, pixel_size=pixel_size * (1 + ds), **kw)


@pytest.fixture(scope="module")
def clean_image():
    return hpjax.render_image(CODE, TRUE, CAM)


def _errors(mk, truth, pixel_size=1.0):
    return (float(mk.pose.x) - float(truth.x), float(mk.pose.y) - float(truth.y),
            float(mk.pose.theta) - float(truth.theta), mk.pixel_size / pixel_size - 1)


def test_noise_free_recovers_truth(clean_image):
    mk = _marker(TRUE, quality={"peak_power": 3.0})
    (out,) = refine(clean_image, [mk], CAM)
    q = out.quality
    assert q["refine_status"] == "converged"
    ex, ey, eth, es = _errors(out, TRUE)
    assert abs(ex) <= 1e-6 and abs(ey) <= 1e-6
    assert abs(eth) <= 1e-7
    assert abs(es) <= 1e-7
    assert q["background"] == pytest.approx(0.2, abs=1e-6)
    assert q["contrast"] == pytest.approx(0.6, abs=1e-6)
    assert q["psf_sigma"] == pytest.approx(1.0, abs=1e-6)
    assert q["refine_chi2"] < 1e-12  # unit weights: residual variance in DN²
    assert 1 <= q["refine_steps"] <= 50
    assert q["peak_power"] == 3.0  # earlier quality entries are kept
    assert out.status == "ok" and out.id == mk.id and out.period == mk.period
    assert mk.pose.x == pytest.approx(40.35)  # the input marker is not modified


def test_psf_sigma_misspecified_is_fitted(clean_image):
    cam = dataclasses.replace(CAM, psf_sigma=0.9)  # 10 % off
    (out,) = refine(clean_image, [_marker(TRUE)], cam)
    ex, ey, eth, es = _errors(out, TRUE)
    assert out.quality["refine_status"] == "converged"
    assert max(abs(ex), abs(ey)) <= 1e-4
    assert out.quality["psf_sigma"] == pytest.approx(1.0, abs=1e-5)


def test_pixel_aperture_mismatch_small_bias():
    # the image integrates the pixel aperture with 2×2 Gauss–Legendre nodes, the model with 4×4
    img = hpjax.render_image(CODE, TRUE, dataclasses.replace(CAM, quadrature=2))
    (out,) = refine(img, [_marker(TRUE)], CAM)
    ex, ey, eth, es = _errors(out, TRUE)
    assert out.quality["refine_status"] == "converged"
    assert max(abs(ex), abs(ey)) <= 1e-4
    assert abs(eth) <= 1e-5 and abs(es) <= 1e-5


def test_non_gaussian_psf_small_bias():
    # a PSF that is a mixture of two Gaussians (σ = 0.9, 1.1 px): not in the model family
    img = 0.5 * (hpjax.render_image(CODE, TRUE, dataclasses.replace(CAM, psf_sigma=0.9))
                 + hpjax.render_image(CODE, TRUE, dataclasses.replace(CAM, psf_sigma=1.1)))
    (out,) = refine(img, [_marker(TRUE)], CAM)
    ex, ey, eth, es = _errors(out, TRUE)
    assert out.quality["refine_status"] == "converged"
    assert max(abs(ex), abs(ey)) <= 1e-4
    assert out.quality["psf_sigma"] == pytest.approx(1.0, abs=0.05)


def test_noisy_image_weights_and_chi2(clean_image):
    cam = dataclasses.replace(CAM, read_noise=0.02)
    img = hpjax.render_image(CODE, TRUE, cam, key=jax.random.key(7))
    (out,) = refine(img, [_marker(TRUE)], cam)
    q = out.quality
    assert q["refine_status"] == "converged"
    assert q["refine_chi2"] == pytest.approx(1.0, abs=0.1)  # residuals / read noise
    ex, ey, eth, _ = _errors(out, TRUE)
    # within 5 standard errors, and the standard errors are near the bound (3.7e-3 px)
    assert abs(ex) < 5 * q["refine_std_x"] and abs(ey) < 5 * q["refine_std_y"]
    assert abs(eth) < 5 * q["refine_std_theta"]
    assert q["refine_std_x"] == pytest.approx(3.7e-3, rel=0.1)


def test_moved_too_far_keeps_start(clean_image):
    mk = _marker(TRUE, dx=2.5, dy=0.0)
    (out,) = refine(clean_image, [mk], CAM)
    assert out.quality["refine_status"] == "moved-too-far"
    assert out.quality["refine_moved"] > 1.0
    assert out.pose == mk.pose and out.pixel_size == mk.pixel_size


def test_non_finite_pixels(clean_image):
    mk = _marker(TRUE)
    # a few NaN pixels get zero weight
    (out,) = refine(clean_image.at[40, 40:43].set(jnp.nan), [mk], CAM)
    assert out.quality["refine_status"] == "converged"
    assert max(abs(e) for e in _errors(out, TRUE)[:2]) <= 1e-6
    # mostly NaN: reported, start kept
    (out,) = refine(clean_image.at[:60].set(jnp.nan), [mk], CAM)
    assert out.quality["refine_status"] == "non-finite"
    assert out.pose == mk.pose and np.isnan(out.quality["refine_std_x"])


def test_border_and_passthrough():
    pose = hpjax.Pose(12.0, 40.0, 0.05)  # code half-width 26 px: cut by the left border
    img = hpjax.render_image(CODE, pose, CAM)
    near = _marker(pose)
    weak = dataclasses.replace(_marker(pose), status="weak-signal")
    before = _TRACES[0]
    out = refine(img, [near, weak], CAM)
    assert out[0].quality["refine_status"] == "border"
    assert out[0].pose == near.pose and out[0].status == "ok"
    assert out[1] is weak  # not "ok": passed through unchanged
    assert _TRACES[0] == before  # nothing was fitted or compiled
    assert refine(img, [], CAM) == []
    # the same code reported twice: each copy masks the other, neither is fitted
    twice = refine(hpjax.render_image(CODE, TRUE, CAM), [_marker(TRUE), _marker(TRUE)], CAM)
    assert [m.quality["refine_status"] for m in twice] == ["overlap", "overlap"]
    assert _TRACES[0] == before


def test_two_code_scene_one_compilation():
    """Two codes (IDs 0 and 1, dark dots) in one image: one vmapped fit, one compilation."""
    codes = [hpjax.HPCode(17, 6.0, 0), hpjax.HPCode(17, 6.0, 1)]
    cam = hpjax.Camera((72, 128), psf_sigma=1.0, polarity="dark", background=0.8,
                       contrast=0.6)

    def run(poses, ds=1e-3):
        img = hpjax.render_image(codes, poses, cam)
        mks = [_marker(p, id=c.marker_id, polarity="dark", dx=0.04 * (-1) ** k, ds=ds)
               for k, (c, p) in enumerate(zip(codes, poses, strict=True))]
        return refine(img, mks, cam)

    before = _TRACES[0]
    poses = [hpjax.Pose(32.2, 36.1, 0.05), hpjax.Pose(95.4, 35.7, -0.08)]
    out = run(poses)
    assert _TRACES[0] == before + 1
    for mk, truth in zip(out, poses, strict=True):
        assert mk.quality["refine_status"] == "converged"
        ex, ey, eth, es = _errors(mk, truth)
        assert max(abs(ex), abs(ey)) <= 1e-6 and abs(es) <= 1e-7
    assert [m.id for m in out] == [0, 1]
    run([hpjax.Pose(31.9, 36.4, 0.03), hpjax.Pose(95.1, 36.0, -0.06)])  # new image, same sizes
    assert _TRACES[0] == before + 1
    # start pixel sizes a little different (as estimated frame by frame): same compilation
    run([hpjax.Pose(32.0, 36.2, 0.04), hpjax.Pose(95.2, 35.8, -0.07)], ds=1.3e-3)
    assert _TRACES[0] == before + 1
    # other angles (the crop is the code's diagonal): same compilation
    out = run([hpjax.Pose(32.1, 36.0, 0.1), hpjax.Pose(95.3, 35.9, -0.09)])
    assert _TRACES[0] == before + 1
    assert all(mk.quality["refine_status"] == "converged" for mk in out)


def test_unknown_id_is_masked():
    code = hpjax.HPCode(17, 6.0, 1)  # the image shows ID 1; the marker's ID is unknown (−1)
    img = hpjax.render_image(code, TRUE, CAM)
    (out,) = refine(img, [_marker(TRUE, id=-1)], CAM)
    ex, ey, _, es = _errors(out, TRUE)
    assert out.quality["refine_status"] == "converged"
    assert max(abs(ex), abs(ey)) <= 1e-6 and abs(es) <= 1e-7


def test_grid_code_matches_renderer():
    """The traced-grid code used inside the vmapped fit renders like the HPCode of that ID."""
    code = hpjax.HPCode(17, 6.0, 1)
    grid = _GridCode(17, 6.0, jnp.asarray(code.modules, float))
    pose = hpjax.Pose(jnp.asarray(40.3), jnp.asarray(39.6), jnp.asarray(0.1))
    ours = noise_free_image((grid,), (pose,), SHAPE, pixel_size=1.0, psf_sigma=1.0,
                            background=0.2, contrast=0.6, sign=1.0, quadrature=4, reaches=(None,))
    ref = hpjax.render_image(code, pose, CAM)
    np.testing.assert_allclose(ours, ref, rtol=0, atol=1e-12)


def test_host_boundary_errors(clean_image):
    with pytest.raises(ValueError, match="camera.shape"):
        refine(clean_image[:60], [_marker(TRUE)], CAM)
    with pytest.raises(ValueError, match="2-D"):
        refine(clean_image[None], [_marker(TRUE)], CAM)
    # the tests' run-time type checker (jaxtyping, a TypeError) may answer before refine does
    with pytest.raises((ValueError, TypeError), match="Marker"):
        refine(clean_image, [TRUE], CAM)
    with pytest.raises(ValueError, match="max_steps"):
        refine(clean_image, [_marker(TRUE)], CAM, max_steps=0)
    assert set(REFINE_STATUS) >= {"converged", "max-steps", "non-finite", "moved-too-far",
                                  "border"}


# -- finder-less patches (N < 17) and the batched core ----------------------------------------
PATCH = hpjax.DotPatch(9, 5.0)  # P = 5 dots per side: no finders, N < 17
PTRUE = hpjax.Pose(23.6, 24.2, 0.4)
PCAM = hpjax.Camera((48, 48), pixel_size=1.0, psf_sigma=1.0, background=100.0, contrast=200.0)


def test_finder_less_patch_via_codes():
    img = hpjax.render_image(PATCH, PTRUE, PCAM)
    mk = _marker(PTRUE, n_modules=9, period=5.0)
    (out,) = refine(img, [mk], PCAM, codes=[PATCH])
    assert out.quality["refine_status"] == "converged"
    ex, ey, eth, es = _errors(out, PTRUE)
    assert max(abs(ex), abs(ey)) <= 1e-6 and abs(eth) <= 1e-7 and abs(es) <= 1e-7
    assert out.quality["background"] == pytest.approx(100.0, abs=1e-4)
    assert out.quality["contrast"] == pytest.approx(200.0, abs=1e-4)
    before = _TRACES[0]
    (again,) = refine(img, [mk], PCAM, codes=PATCH)  # one layout for every marker: same fit
    assert _TRACES[0] == before and again.pose == out.pose
    with pytest.raises(ValueError, match="17"):  # without its layout an N = 9 marker is no code
        refine(img, [mk], PCAM)
    with pytest.raises(ValueError, match="layout has N = 9"):
        refine(img, [_marker(PTRUE)], PCAM, codes=[PATCH])
    with pytest.raises(ValueError, match="2 layouts for 1"):
        refine(img, [mk], PCAM, codes=[PATCH, PATCH])


def test_refine_batch_noisy_std_is_the_crlb():
    """The batched core on noisy 12-bit images: converged, errors within 4 standard errors, the
    standard errors equal to hpjax.crlb (the same model and parameters), and jit(vmap) of the
    one-image call gives the batched result."""
    cam = dataclasses.replace(PCAM, read_noise=20.0, bits=12)
    truth = hpjax.Pose(jnp.array([23.6, 24.3]), jnp.array([24.2, 23.9]), jnp.array([0.4, -1.2]))
    imgs = hpjax.render_image(PATCH, truth, cam, key=jax.random.key(3))
    start = hpjax.Pose(truth.x + 0.05, truth.y - 0.04, truth.theta + 2e-3)
    before = _TRACES[0]
    res = refine_batch(imgs, PATCH, start, 1.001, cam, fit_psf=False)
    assert _TRACES[0] == before + 1
    assert np.asarray(res.status).tolist() == [0, 0] and bool(np.all(res.ok))
    err = np.asarray(res.pose.as_array() - truth.as_array())
    std = np.asarray(res.std[:, :3])
    assert np.all(np.abs(err) < 4 * std)
    for k in range(2):  # the bound at the fitted parameters (pose, pixel size, levels)
        at = dataclasses.replace(cam, pixel_size=res.pixel_size[k], background=res.background[k],
                                 contrast=res.contrast[k])
        pose_k = hpjax.Pose(res.pose.x[k], res.pose.y[k], res.pose.theta[k])
        np.testing.assert_allclose(std[k], np.asarray(hpjax.crlb(PATCH, pose_k, at).std[:3]),
                                   rtol=1e-3)
    np.testing.assert_allclose(np.asarray(res.chi2), 1.0, atol=0.15)
    assert np.all(np.asarray(res.psf_sigma) == 1.0)  # fixed
    refine_batch(imgs + 1.0, PATCH, start, 1.001, cam, fit_psf=False)  # new data: no retrace
    assert _TRACES[0] == before + 1

    def one(img, x, y, th):
        r = refine_batch(img, PATCH, hpjax.Pose(x, y, th), 1.001, cam, fit_psf=False)
        return r.pose.as_array(), r.status

    pose, status = jax.jit(jax.vmap(one))(imgs, start.x, start.y, start.theta)
    # the same fit, compiled in another context: the float32 model's rounding (≈ 1e-6 σ) apart
    np.testing.assert_allclose(pose, res.pose.as_array(), rtol=0, atol=1e-7)
    assert np.asarray(status).tolist() == [0, 0]


def test_refine_result_repr_and_status_names(clean_image):
    res = refine_batch(clean_image, CODE, hpjax.Pose(40.35, 39.55, 0.101), 1.001, CAM)
    assert res.status_name == "converged"
    text = repr(res)
    assert text.startswith("RefineResult(status=converged, pose=Pose(x=40.3 px")
    assert "std_x=" in text and " px" in text and "rad" in text and "f64[" not in text
    assert REFINE_STATUS[int(hpjax.estimate.RefineStatus.noise_dominated._value)] == (
        "noise-dominated")


def test_refine_batch_host_errors():
    with pytest.raises(ValueError, match="camera.shape"):
        refine_batch(jnp.zeros((2, 40, 48)), PATCH, PTRUE, 1.0, PCAM)
    with pytest.raises(ValueError, match="batch"):
        refine_batch(jnp.zeros((1, 2, 48, 48)), PATCH, PTRUE, 1.0, PCAM)
    with pytest.raises((ValueError, TypeError), match="HPCode"):
        refine_batch(jnp.zeros((48, 48)), "patch", PTRUE, 1.0, PCAM)
    with pytest.raises(ValueError, match="max_steps"):
        refine_batch(jnp.zeros((48, 48)), PATCH, PTRUE, 1.0, PCAM, max_steps=0)


@pytest.mark.slow
def test_float32():
    cam = hpjax.Camera(SHAPE, psf_sigma=1.0, background=0.2, contrast=0.6, read_noise=0.02)
    img = hpjax.render_image(CODE, TRUE, cam, key=jax.random.key(1))
    ref = refine(img, [_marker(TRUE)], cam)[0]
    (out,) = refine(img.astype(jnp.float32), [_marker(TRUE)], cam)  # fitted in float64 (x64)
    assert out.quality["refine_status"] == "converged"
    assert abs(float(out.pose.x) - float(ref.pose.x)) < 1e-6
    with jax.enable_x64(False):  # float32 throughout
        cam32 = hpjax.Camera(SHAPE, psf_sigma=1.0, background=0.2, contrast=0.6)
        clean = hpjax.render_image(CODE, TRUE, cam32)
        noisy = clean + 0.02 * jax.random.normal(jax.random.key(1), SHAPE)
        assert clean.dtype == jnp.float32
        (ideal,) = refine(clean, [_marker(TRUE)], cam32)
        (noise,) = refine(noisy, [_marker(TRUE)], dataclasses.replace(cam32, read_noise=0.02))
    assert ideal.quality["refine_status"] == "converged"
    ex, ey, eth, es = _errors(ideal, TRUE)
    # float32 (resolution 4e-6 px at x = 40 px; tolerances floored at 3.5e-3): ≈ 2e-5 px
    assert max(abs(ex), abs(ey)) < 1e-4 and abs(es) < 1e-5
    assert noise.quality["refine_status"] == "converged"
    assert abs(float(noise.pose.x) - 40.3) < 0.02  # 5 × the bound
    print(f"\nfloat32 noise-free errors: x {ex:.1e} px, y {ey:.1e} px, θ {eth:.1e} rad, "
          f"s {es:.1e}; noisy: {noise.quality['refine_steps']} steps")


@pytest.mark.slow
def test_throw_and_max_steps(clean_image):
    mk = _marker(TRUE)
    (out,) = refine(clean_image, [mk], CAM, max_steps=1)
    assert out.quality["refine_status"] == "max-steps"
    with pytest.raises(RuntimeError, match="max-steps"):
        refine(clean_image, [mk], CAM, max_steps=1, throw=True)


def test_estimate_noise_gives_the_camera_for_refine():
    """The read noise measured on the image itself (substrate and flat code areas) is within
    5 % of the truth, and refine with that camera converges with χ²_red ≈ 1."""
    cam = dataclasses.replace(CAM, background=200.0, contrast=600.0, read_noise=5.0)
    img = hpjax.render_image(CODE, TRUE, cam, key=jax.random.key(11))
    mk = _marker(TRUE)
    ne = hpjax.estimate_noise(img, [mk])
    assert ne.read_noise == pytest.approx(5.0, rel=0.05) and ne.gain is None
    assert ne.n_pairs[0] > 1000 and "read_noise=" in str(ne)
    guess = ne.camera([mk], psf_sigma=1.0)
    assert guess.shape == SHAPE and guess.polarity == "bright"
    (out,) = refine(img, [mk], guess)
    assert out.quality["refine_status"] == "converged"
    assert out.quality["refine_chi2"] == pytest.approx(1.0, abs=0.15)
    with pytest.raises(TypeError, match="Marker"):
        hpjax.estimate_noise(img, [TRUE])


def test_estimate_noise_measures_the_gain_on_a_sample_of_a_large_frame():
    """Shot + read noise on a frame with more pixel pairs than the substrate measure keeps:
    the pairs are a row/column sample (at most MAX_PAIRS), the read noise and the gain within
    10 % of the truth (two levels, 8 px modules with flat interiors)."""
    from hpjax.estimate._noise import MAX_PAIRS

    code = hpjax.HPCode(33, 16.0, 3)
    cam = hpjax.Camera((512, 512), pixel_size=1.0, psf_sigma=1.0, background=200.0,
                       contrast=2000.0, read_noise=5.0, gain=2.0)
    truth = hpjax.Pose(256.4, 255.3, 0.2)
    img = hpjax.render_image(code, truth, cam, key=jax.random.key(4))
    ne = hpjax.estimate_noise(img, [_marker(truth, id=3, n_modules=33, period=16.0)])
    assert MAX_PAIRS / 2 < ne.n_pairs[0] <= MAX_PAIRS and ne.n_pairs[1] > 1000
    assert ne.read_noise == pytest.approx(5.0, rel=0.1)
    assert ne.gain == pytest.approx(2.0, rel=0.1)
    assert ne.levels == pytest.approx((200.0, 2200.0), rel=0.01)


def test_selected_pixels_keep_the_information():
    """Modules of 8 px: the fit uses the pixels near the module edges and one in 16 of the rest
    (about half of the modelled pixels; a third for the 16 px modules of bench/refine.py), and
    keeps ≥ 98 % of the whole image's Fisher
    information on x, y, θ and the pixel size ((bound / standard error)², the bound of
    hpjax.crlb with the levels and σ unknown)."""
    from hpjax.estimate._refine_pixels import fit_count, near_count

    code = hpjax.HPCode(17, 16.0, 1)
    cam = hpjax.Camera((224, 224), pixel_size=1.0, psf_sigma=1.0, background=100.0,
                       contrast=200.0, read_noise=10.0)
    truth = hpjax.Pose(112.3, 111.6, 0.3)
    img = hpjax.render_image(code, truth, cam, key=jax.random.key(5))
    mk = _marker(truth, id=1, period=16.0)
    n_near = near_count(code.size, 1.001 / 1.05, 1.2, (208, 208))  # as refine sizes them
    assert 0 < fit_count(code, 1.001 / 1.05, 1.2, n_near) < 0.6 * n_near
    (out,) = refine(img, [mk], cam)
    q = out.quality
    assert q["refine_status"] == "converged"
    at = dataclasses.replace(cam, pixel_size=out.pixel_size, background=q["background"],
                             contrast=q["contrast"], psf_sigma=q["psf_sigma"])
    bound = np.asarray(hpjax.crlb(code, out.pose, at,
                                  nuisance=("background", "contrast", "psf_sigma")).std[:4])
    std = np.array([q[f"refine_std_{k}"] for k in ("x", "y", "theta", "pixel_size")])
    assert np.all((bound / std) ** 2 >= 0.98), (bound / std) ** 2
    ex, ey, eth, _ = _errors(out, truth)
    assert max(abs(ex) / std[0], abs(ey) / std[1], abs(eth) / std[2]) < 5
