"""Fault cases at the public boundaries: each gives a correct result, a non-ok status, or a
one-line ValueError/TypeError (never a NaN image, a silent wrong number or a deep traceback)."""

import contextlib
import dataclasses
import warnings

import jax
import jax.numpy as jnp
import jaxtyping
import numpy as np
import pytest

import hpjax
from hpjax import sensor
from hpjax.estimate._marker import Marker
from hpjax.estimate._saturation import flag_saturated, full_scale_level

CODE = hpjax.HPCode(17, period=6.0)
TRUE = hpjax.Pose(40.3, 39.6, 0.1)
CAM = hpjax.Camera((80, 80), pixel_size=1.0, psf_sigma=1.0, background=0.2, contrast=0.6)
NOISY = dataclasses.replace(CAM, background=200.0, contrast=600.0, read_noise=5.0)


def _marker(n_modules=17, **kw):
    return Marker(id=0, pose=hpjax.Pose(40.35, 39.55, 0.101), pixel_size=1.001,
                  n_modules=n_modules, polarity="bright", period=6.0, **kw)


def _line(n=100):
    rng = np.random.default_rng(0)
    d = np.linspace(0.0, 20e-6, n)
    return d, 667.0 * d + 1e-3 + rng.normal(0.0, 0.27e-3, n)


# ---------------------------------------------------------------------------------------------
# one-line errors: (label, call, exception, message fragment)
def _detect(**kw):
    return lambda: hpjax.detect(np.zeros((32, 32)), **kw)


ERRORS = [
    # render / Camera / HPCode / Pose
    ("render NaN pose", lambda: hpjax.render_image(CODE, hpjax.Pose(np.nan, 40.0, 0.0), CAM),
     ValueError, "finite"),
    ("render inf pose", lambda: hpjax.render_image(CODE, hpjax.Pose(40.0, np.inf, 0.0), CAM),
     ValueError, "finite"),
    ("render empty pose batch",
     lambda: hpjax.render_image(CODE, hpjax.Pose(np.array([]), np.array([]), np.array([])), CAM),
     ValueError, "empty"),
    ("render 60000² image", lambda: hpjax.render_image(
        CODE, TRUE, hpjax.Camera((60000, 60000))), ValueError, "pixels"),
    ("render of a batch too large for memory", lambda: hpjax.render_image(
        CODE, hpjax.Pose(np.zeros(1 << 20), 0.0, 0.0), hpjax.Camera((2048, 2048))),
     ValueError, "memory"),
    ("Camera(read_noise=nan)", lambda: hpjax.Camera((8, 8), read_noise=np.nan), ValueError,
     "read_noise"),
    ("Camera(gain=0)", lambda: hpjax.Camera((8, 8), gain=0.0), ValueError, "gain"),
    ("Camera(pixel_size=inf)", lambda: hpjax.Camera((8, 8), pixel_size=np.inf), ValueError,
     "pixel_size"),
    ("Camera(contrast=nan)", lambda: hpjax.Camera((8, 8), contrast=np.nan), ValueError,
     "contrast"),
    ("Camera(full_well=0)", lambda: hpjax.Camera((8, 8), gain=1.0, full_well=0.0), ValueError,
     "full_well"),
    ("Camera((2.5, 3))", lambda: hpjax.Camera((2.5, 3)), TypeError, "integers"),
    ("Camera((64,))", lambda: hpjax.Camera((64,)), ValueError, "rows, cols"),
    ("Camera(bits=12.5)", lambda: hpjax.Camera((8, 8), bits=12.5), TypeError, "bits"),
    ("HPCode(200001)", lambda: hpjax.HPCode(200001, 6.0), ValueError, "8191"),
    ("DotPatch(200001)", lambda: hpjax.DotPatch(200001, 6.0), ValueError, "8191"),
    # crlb
    ("crlb of a code outside the image", lambda: hpjax.crlb(
        CODE, hpjax.Pose(500.0, 40.0, 0.0), dataclasses.replace(CAM, read_noise=0.02)),
     ValueError, "outside"),
    ("crlb with read_noise=1e-300",
     lambda: hpjax.crlb(CODE, TRUE, dataclasses.replace(CAM, read_noise=1e-300)), ValueError,
     "underflows"),
    ("crlb with a saturating full well", lambda: hpjax.crlb(
        CODE, TRUE, dataclasses.replace(CAM, read_noise=0.02, gain=1.0, full_well=0.1)),
     ValueError, "saturated"),
    ("crlb NaN pose", lambda: hpjax.crlb(CODE, hpjax.Pose(np.nan, 1.0, 0.0), NOISY),
     ValueError, "finite"),
    ("crlb without a Camera", lambda: hpjax.crlb(CODE, TRUE, None), TypeError, "Camera"),
    # refine
    ("refine of a complex image",
     lambda: hpjax.refine(np.zeros((80, 80), complex), [_marker()], CAM), TypeError, "real"),
    ("refine max_steps=0",
     lambda: hpjax.refine(np.zeros((80, 80)), [_marker()], CAM, max_steps=0), ValueError,
     "max_steps"),
    ("refine rtol=nan",
     lambda: hpjax.refine(np.zeros((80, 80)), [_marker()], CAM, rtol=np.nan), ValueError,
     "rtol"),
    ("refine_batch NaN start", lambda: hpjax.refine_batch(
        np.zeros((80, 80)), CODE, hpjax.Pose(np.nan, 1.0, 0.0), 1.0, CAM), ValueError, "finite"),
    # detect (argument checks, before any work)
    ("detect without period", lambda: hpjax.detect(np.zeros((32, 32))), TypeError, "period"),
    ("detect(period=True)", _detect(period=True), TypeError, "period"),
    ("detect(period='8')", _detect(period="8"), TypeError, "period"),
    ("detect(period=inf)", _detect(period=np.inf), ValueError, "period"),
    ("detect(min_layout_match=nan)", _detect(period=6.0, min_layout_match=np.nan), ValueError,
     "min_layout_match"),
    ("detect(min_layout_match=2)", _detect(period=6.0, min_layout_match=2.0), ValueError,
     "min_layout_match"),
    ("detect of a complex image", lambda: hpjax.detect(np.zeros((32, 32), complex), period=6.0),
     TypeError, "complex"),
    ("detect(n_modules=34) before reading the image",
     lambda: hpjax.detect(np.zeros((4, 4, 5)), period=6.0, n_modules=34), ValueError, "odd"),
    ("detect(snapshot=64.5)", _detect(period=6.0, snapshot=64.5), TypeError, "snapshot"),
    ("detect(downsample=0)", _detect(period=6.0, downsample=0), ValueError, "downsample"),
    # estimate_noise
    ("estimate_noise of a complex image",
     lambda: hpjax.estimate_noise(np.zeros((32, 32), complex)), TypeError, "complex"),
    ("estimate_noise psf_sigma=nan",
     lambda: hpjax.estimate_noise(np.zeros((32, 32)), psf_sigma=np.nan), ValueError,
     "psf_sigma"),
    # sensor.calibrate
    ("calibrate max_steps=0", lambda: sensor.calibrate(*_line(), max_steps=0), ValueError,
     "max_steps"),
    ("calibrate k0=nan", lambda: sensor.calibrate(*_line(), k0=np.nan), ValueError, "k0"),
    ("calibrate force_noise of 3 values for 100 points",
     lambda: sensor.calibrate(*_line(), force_noise=np.full(3, 1e-5)), ValueError,
     "force_noise"),
    ("calibrate rtol=-1", lambda: sensor.calibrate(*_line(), rtol=-1.0), ValueError, "rtol"),
]


@contextlib.contextmanager
def _as_users_see_it():
    """Without the tests' run-time type checker (which would answer wrong types first)."""
    jaxtyping.config.update("jaxtyping_disable", True)
    try:
        yield
    finally:
        jaxtyping.config.update("jaxtyping_disable", False)


@pytest.mark.parametrize("label, call, error, fragment", ERRORS, ids=[e[0] for e in ERRORS])
def test_one_line_error(label, call, error, fragment):
    with _as_users_see_it(), pytest.raises(error, match=fragment) as info:
        call()
    assert "\n" not in str(info.value), label


# ---------------------------------------------------------------------------------------------
# correct or documented answers


def test_scalar_position_with_batched_angle_broadcasts():
    """Pose(95., 96., [.1, .2]): a batch of two poses, each as rendered on its own."""
    cam = hpjax.Camera((64, 64), psf_sigma=1.0)
    imgs = hpjax.render_image(CODE, hpjax.Pose(32.0, 31.0, np.array([0.1, 0.2])), cam)
    assert imgs.shape == (2, 64, 64)
    for k, th in enumerate((0.1, 0.2)):
        one = hpjax.render_image(CODE, hpjax.Pose(32.0, 31.0, th), cam)
        np.testing.assert_allclose(imgs[k], one, rtol=0, atol=1e-12)


def test_crlb_batch_with_a_pose_outside_is_inf_not_nan():
    cam = dataclasses.replace(CAM, read_noise=0.02)
    both = hpjax.crlb(CODE, hpjax.Pose(np.array([40.3, 500.0]), 39.6, 0.1), cam)
    one = hpjax.crlb(CODE, TRUE, cam)
    np.testing.assert_allclose(both.std[0], one.std, rtol=1e-10)
    assert np.all(np.isinf(np.asarray(both.std[1, :3])))
    assert not np.any(np.isnan(np.asarray(both.std)))


@pytest.fixture(scope="module")
def noisy_image():
    return hpjax.render_image(CODE, TRUE, NOISY, key=jax.random.key(4))


def _refine_status(image, camera, **kw):
    (out,) = hpjax.refine(image, [_marker(**kw)], camera)
    return out


def test_refine_good_fit_converges(noisy_image):
    out = _refine_status(noisy_image, NOISY)
    assert out.quality["refine_status"] == "converged"
    assert 0.7 < out.quality["refine_chi2"] < 1.4


REFINE_FAULTS = [
    ("camera noise 1e6 DN", lambda img: (img, dataclasses.replace(NOISY, read_noise=1e6), {}),
     "noise-dominated"),
    ("wrong N (17 refined as 21)", lambda img: (img, NOISY, {"n_modules": 21}),
     ("model-mismatch", "moved-too-far")),
    ("illumination ramp", lambda img: (img + jnp.linspace(0.0, 150.0, 80)[None, :], NOISY, {}),
     "model-mismatch"),
    ("saturated 12-bit code", lambda img: (
        hpjax.render_image(CODE, TRUE, dataclasses.replace(NOISY, contrast=20000.0, bits=12),
                           key=jax.random.key(5)),
        dataclasses.replace(NOISY, contrast=20000.0, bits=12), {}), "saturated"),
]


@pytest.mark.parametrize("label, case, status", REFINE_FAULTS, ids=[c[0] for c in REFINE_FAULTS])
def test_refine_honest_status(noisy_image, label, case, status):
    image, camera, kw = case(noisy_image)
    mk = _marker(**kw)
    (out,) = hpjax.refine(image, [mk], camera)
    assert out.quality["refine_status"] in np.atleast_1d(status), label
    assert out.pose == mk.pose  # the start is kept: no silently worse pose
    assert np.isnan(out.quality["refine_std_x"])


def test_refine_batch_status_names(noisy_image):
    res = hpjax.refine_batch(noisy_image, CODE, TRUE, 1.0, dataclasses.replace(NOISY,
                                                                            read_noise=1e6))
    assert res.status_name == "noise-dominated" and not bool(res.ok)


def test_detect_reports_saturation():
    """A clipped 12-bit code (contrast 20000 DN at 4095): detect says "saturated"."""
    cam = hpjax.Camera((96, 96), pixel_size=0.75, psf_sigma=1.0, background=300.0,
                       contrast=20000.0, bits=12)
    img = np.asarray(hpjax.render_image(CODE, hpjax.Pose(48.2, 47.7, 0.05), cam))
    markers = hpjax.detect(img, period=6.0)
    assert [m.status for m in markers] == ["saturated"]
    assert markers[0].quality["saturated_fraction"] > 0.1
    clean = np.asarray(hpjax.render_image(CODE, hpjax.Pose(48.2, 47.7, 0.05),
                                          dataclasses.replace(cam, contrast=2000.0)))
    assert [m.status for m in hpjax.detect(clean, period=6.0)] == ["ok"]


def test_flag_saturated_needs_a_full_scale():
    """An image whose maximum is not a full scale (2**b − 1) is never flagged."""
    img = np.full((80, 80), 2500.0)
    mk = _marker()
    (kept,) = flag_saturated(img, [mk])
    assert kept.status == mk.status and kept.quality["saturated_fraction"] == 0.0
    # the code's pixels 1 DN below a full scale that another object reaches: not clipped
    img = np.full((80, 80), 4094.0)
    img[:3, :3] = 4095.0
    (kept,) = flag_saturated(img, [mk])
    assert kept.status == mk.status and kept.quality["saturated_fraction"] == 0.0
    (flagged,) = flag_saturated(np.full((80, 80), 4095.0), [mk])
    assert flagged.status == "saturated" and flagged.quality["saturated_fraction"] == 1.0
    # non-finite pixels do not hide the full scale, nor make one
    for bad in (np.nan, np.inf, -np.inf):
        img = np.full((80, 80), 4095.0)
        img[3, 5] = bad
        assert full_scale_level(img) == 4095.0
    assert full_scale_level(np.full((4, 4), np.nan)) is None
    assert full_scale_level(np.full((4, 4), np.inf)) is None


@pytest.mark.parametrize("scale", [1e300, 1e-150, 1e-6])
def test_calibrate_any_unit_same_relative_answer(scale):
    d, f = _line()
    ref = sensor.calibrate(d, f)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # implausible units are warned about
        r = sensor.calibrate(d * scale, f)
    assert r.status == "ok"
    assert float(r.k) * scale == pytest.approx(float(ref.k), rel=1e-9)
    assert float(r.k_se) * scale == pytest.approx(float(ref.k_se), rel=1e-9)
    # the intercept to 1e-7 of its standard error (it is near 0 in units of the slope's)
    assert float(r.offset) == pytest.approx(float(ref.offset), rel=1e-9,
                                            abs=1e-7 * float(ref.offset_se))


def test_calibrate_vmapped_constant_displacement_is_not_ok():
    d, f = _line()
    rows = jnp.stack([jnp.asarray(d), jnp.full(d.shape, 1e-5)])
    r = jax.vmap(lambda dd: sensor.calibrate(dd, jnp.asarray(f), throw=False))(rows)
    assert np.asarray(r.ok).tolist() == [True, False]
    assert r.status[1].startswith("singular") and int(r.status_code[1]) == 4


def test_calibrate_micrometres_warn():
    d, f = _line()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        r = sensor.calibrate(d * 1e6, f)  # µm given where m are expected
    messages = [str(w.message) for w in caught if w.category is UserWarning]
    assert any("µm" in m for m in messages) and any("plausible range" in m for m in messages)
    assert float(r.k) == pytest.approx(667e-6, rel=0.05)  # the fit itself is right in N/µm
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        sensor.calibrate(d, f)  # SI data: no warning
