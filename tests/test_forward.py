"""The forward model's fast paths: erf, the closed-form Jacobian, the fit's float32 sums, the
renderer's float64 sums, the quadrature order sized to the PSF."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import special

import hpjax
from hpjax.render._fit_kernel import fit_coverage, fit_pixels, window_coverage
from hpjax.render._forward import (
    aperture_error,
    code_coverage,
    coverage_at,
    coverage_jacobian,
    erf_and_gauss,
    noise_free_image,
    quadrature_order,
    window_reach,
)


def test_erf_matches_scipy():
    z = np.concatenate([np.linspace(-9.0, 9.0, 200_001), [np.inf, -np.inf, 0.0, 35.0, -40.0]])
    e, g = jax.jit(erf_and_gauss)(jnp.asarray(z))
    np.testing.assert_allclose(np.asarray(e), special.erf(z), rtol=0, atol=1e-15)
    np.testing.assert_allclose(np.asarray(g), np.exp(-z * z), rtol=1e-15, atol=0)
    assert np.isnan(np.asarray(erf_and_gauss(jnp.asarray([np.nan]))[0])).all()


@pytest.mark.parametrize("code", [hpjax.HPCode(17, 6.0, 1), hpjax.DotPatch(9, 5.0)])
def test_closed_form_jacobian_is_autodiff(code):
    """coverage_jacobian's (x, y, θ, s, σ) columns equal jacfwd of the coverage (float64), and
    the float32 sums stay within 5e-7 (value) and 1e-6 (derivatives) of a unit contrast."""
    yy, xx = np.mgrid[:48, :48]
    px, py = jnp.asarray(xx.ravel(), float), jnp.asarray(yy.ravel(), float)
    p0 = jnp.array([24.3, 23.6, 0.4, 1.01, 1.1])

    def cov(p):
        return code_coverage(code, hpjax.Pose(p[0], p[1], p[2]), p[3], p[4], px, py, 3, 2.25)

    ref, ref_jac = jax.jit(cov)(p0), jax.jit(jax.jacfwd(cov))(p0)
    pose = hpjax.Pose(p0[0], p0[1], p0[2])
    val, jac = jax.jit(coverage_jacobian, static_argnums=(0, 6, 7))(code, pose, p0[3], p0[4],
                                                                    px, py, 3, 2.25)
    np.testing.assert_allclose(val, ref, rtol=0, atol=1e-14)
    np.testing.assert_allclose(jac, ref_jac, rtol=0, atol=1e-13 * float(jnp.abs(ref_jac).max()))
    val32, jac32 = jax.jit(coverage_at, static_argnums=(0, 6, 7, 8, 9, 10))(
        code, pose, p0[3], p0[4], px, py, 3, 2.25, 1000, True, True)  # in chunks too
    assert float(jnp.abs(val32 - ref).max()) < 5e-7
    assert float(jnp.abs(jac32 - ref_jac).max()) < 1e-6 * float(jnp.abs(ref_jac).max())


def test_quadrature_order_meets_its_bound():
    """The order chosen for σ = 1 px (fitted from 1/1.2 px) renders within 1e-5 of the contrast
    of an 8-point rule; one order less would not."""
    assert quadrature_order(1 / 1.2, 4) == 3 and quadrature_order(0.5, 4) == 4
    assert aperture_error(2, 1 / 1.2) > 1e-5 >= aperture_error(3, 1 / 1.2)
    code, pose = hpjax.HPCode(17, 6.0, 1), hpjax.Pose(24.3, 23.6, 0.4)

    @functools.partial(jax.jit, static_argnums=0)
    def image(order):
        return noise_free_image((code,), (pose,), (48, 48), pixel_size=1.0, psf_sigma=1 / 1.2,
                                background=0.0, contrast=1.0, sign=1.0, quadrature=order,
                                reaches=(2.25,))

    fine = image(8)
    assert float(jnp.abs(image(3) - fine).max()) <= 1e-5
    assert float(jnp.abs(image(2) - fine).max()) > 1e-5


@pytest.mark.parametrize("code", [hpjax.HPCode(17, 6.0, 1), hpjax.DotPatch(9, 5.0)])
def test_fit_kernel_is_the_general_path(code):
    """The refinement's kernel (window placed at a start pose, float32 sums unrolled over edges
    and nodes) gives the general kernel's coverage and (x, y, θ, s, σ) derivatives at a pose
    moved from the start (0.6 px, 3 mrad, 0.2 % in scale, σ 1.1 px), within the float32 sums'
    rounding (5e-7 of a unit contrast, 1e-6 of the largest derivative), also through the
    computation boundary of computed_once."""
    yy, xx = np.mgrid[:48, :48]
    px, py = jnp.asarray(xx.ravel(), float), jnp.asarray(yy.ravel(), float)
    start, s0 = hpjax.Pose(jnp.asarray(24.3), jnp.asarray(23.6), jnp.asarray(0.4)), 1.01
    pose = hpjax.Pose(jnp.asarray(24.8), jnp.asarray(23.3), jnp.asarray(0.403))
    s1, sigma = 1.012, 1.1
    ref, ref_jac = jax.jit(coverage_jacobian, static_argnums=(0, 6, 7))(code, pose, s1, sigma,
                                                                        px, py, 3, None)
    reach = window_reach(code, 1.05 * s0, 1.2, margin_px=1.0)

    @jax.jit
    def fit(px, py, one):
        fp = fit_pixels(code, start, jnp.asarray(s0), px, py, reach)
        return fit_coverage(code, fp, start, jnp.asarray(s0), pose, jnp.asarray(s1),
                            jnp.asarray(sigma), 3, True, one)

    for one in (None, jnp.asarray(1)):
        val, cols = fit(px, py, one)
        assert val.dtype == jnp.float32
        assert float(jnp.abs(val - ref).max()) < 5e-7
        jac = jnp.stack(cols, axis=-1)
        assert float(jnp.abs(jac - ref_jac).max()) < 1e-6 * float(jnp.abs(ref_jac).max())


@pytest.mark.parametrize("code", [hpjax.HPCode(17, 6.0, 1), hpjax.DotPatch(9, 5.0)])
def test_render_kernel_is_the_general_kernel(code):
    """The renderer's kernel (window_coverage: the fit kernel's sums in float64, windows placed
    at the pose) gives the general kernel's coverage to float64 rounding, also for an ID's
    traced grid, and its closed-form JVP bit for bit."""
    yy, xx = np.mgrid[:48, :48]
    px, py = jnp.asarray(xx.ravel(), float), jnp.asarray(yy.ravel(), float)
    reach = window_reach(code, 1.01, 1.1)
    grid = None if code.grid_factors() is not None else jnp.asarray(code.modules, float)

    def general(p):
        return code_coverage(code, hpjax.Pose(p[0], p[1], p[2]), p[3], p[4], px, py, 4, reach,
                             modules=grid)

    def render(p):
        return window_coverage(code, hpjax.Pose(p[0], p[1], p[2]), p[3], p[4], px, py, 4, reach,
                               grid)

    p0 = jnp.array([24.3, 23.6, 0.4, 1.01, 1.1])
    ref, val = jax.jit(general)(p0), jax.jit(render)(p0)
    assert val.dtype == jnp.float64 and float(ref.max()) > 0.5
    np.testing.assert_allclose(val, ref, rtol=0, atol=4e-15)
    t = jnp.array([0.3, -0.2, 0.01, 1e-3, 0.05])
    _, ref_t = jax.jit(lambda p: jax.jvp(general, (p,), (t,)))(p0)
    _, tan = jax.jit(lambda p: jax.jvp(render, (p,), (t,)))(p0)
    np.testing.assert_array_equal(tan, ref_t)
