"""Acceptance tests of the differentiable renderer.

Small codes (N = 17, λ = 6 px at pixel size 1: modules of 3 px, a 51 px code) on small images,
with few distinct compilations, so the whole file runs in well under a minute on two cores.
"""

import contextlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hpjax import Camera, DotPatch, HPCode, Pose, render_image
from hpjax.render import _forward as _optics

CODE = HPCode(17, period=6.0)
CODE_B = HPCode(17, period=6.0, marker_id=1)


def _pose(x, y, theta, dtype=jnp.float64) -> Pose:
    return Pose(jnp.asarray(x, dtype), jnp.asarray(y, dtype), jnp.asarray(theta, dtype))


@contextlib.contextmanager
def count_compiles():
    """Count XLA backend compilations (a list whose length is the count) inside the block."""
    events = []

    def listener(event, duration, **kwargs):
        if event == "/jax/core/compile/backend_compile_duration":
            events.append(duration)

    jax.monitoring.register_event_duration_secs_listener(listener)
    try:
        yield events
    finally:
        jax.monitoring.unregister_event_duration_listener(listener)


# --------------------------------------------------------------------------------------------
# (a) fidelity of the pixel integral against a converged Gauss–Legendre reference


def _random_poses(seed: int, n: int = 2, centre: float = 23.5) -> Pose:
    rng = np.random.default_rng(seed)
    return _pose(centre + rng.uniform(-1, 1, n), centre + rng.uniform(-1, 1, n),
                 rng.uniform(-np.pi, np.pi, n))


@pytest.mark.parametrize("sigma", [0.5, 1.0, 2.0])
def test_fidelity_default_quadrature(sigma):
    """Default Gauss–Legendre order against a converged reference of the same model.

    The reference is the 16-point rule; it is converged to round-off, which is checked against
    24 points at σ = 0.5 px, the hardest case (the integrand is smoother for larger σ).
    """
    background, contrast = 10.0, 250.0
    poses = _random_poses(int(sigma * 10))

    def image(**kw):
        cam = Camera((48, 48), pixel_size=1.0, psf_sigma=sigma, background=background,
                     contrast=contrast, **kw)
        return np.asarray(render_image(CODE, poses, cam))

    ref = image(quadrature=16)
    if sigma == 0.5:
        assert np.abs(image(quadrature=24) - ref).max() / contrast <= 1e-10
    err = np.abs(image() - ref).max() / contrast  # default quadrature
    assert err <= 1e-5, f"σ = {sigma} px: default quadrature error {err:.2e} of the contrast"
    assert ref.min() >= background - 1e-9 and ref.max() <= background + contrast + 1e-9


@pytest.mark.parametrize("sigma", [0.5, 2.0])
def test_local_window_equals_whole_grid(sigma):
    reach = _optics.window_reach(CODE, 1.0, sigma)
    assert reach is not None and _optics.window_edges(CODE, reach) < CODE.n_modules
    rows, cols = np.mgrid[0:64, 0:64]
    px = jnp.asarray(cols.ravel(), jnp.float64)
    py = jnp.asarray(rows.ravel(), jnp.float64)
    pose = _pose(31.8, 30.9, 0.7)
    cov = jax.jit(
        lambda p, hw: _optics.code_coverage(CODE, p, 1.0, sigma, px, py, 4, hw),
        static_argnums=1,
    )
    local, whole = cov(pose, reach), cov(pose, None)
    assert float(jnp.abs(local - whole).max()) <= 1e-9
    assert float(whole.max()) > 0.9  # the pixels do see the dots


class _DensePatch(DotPatch):
    """A dot patch summed as a general grid (no grid factors): the reference for the
    separable path."""

    def grid_factors(self):
        return None


def _kernel_jacobian(code, sigma, q0, order=3):
    """Coverage of ``code`` on a 40×40 pixel grid as a function of (x, y, θ, pixel size, σ,
    pixel-centre shift), and its forward-mode Jacobian at ``q0``."""
    rows, cols = np.mgrid[0:40, 0:40]
    px = jnp.asarray(cols.ravel(), jnp.float64)
    py = jnp.asarray(rows.ravel(), jnp.float64)
    reach = _optics.window_reach(code, 1.0, sigma)

    def f(q):
        return _optics.code_coverage(code, _pose(q[0], q[1], q[2]), q[3], q[4], px + q[5], py,
                                     order, reach)

    return f, jax.jit(jax.jacfwd(f))(q0)


@pytest.mark.parametrize("code", [DotPatch(9, 5.0), CODE_B], ids=["patch", "hp-code"])
def test_kernel_derivatives_in_closed_form(code):
    """The kernel's closed-form JVPs (pose, pixel size, σ, pixel centres) match central
    differences, and so do their own derivatives (the CRLB's gradient differentiates them)."""
    q0 = jnp.asarray([19.6, 20.3, 0.4, 1.0, 1.1, 0.0])
    f, jac = _kernel_jacobian(code, 1.1, q0)
    f = jax.jit(f)  # one compilation for the 12 differences
    steps = np.array([1e-5, 1e-5, 1e-6, 1e-6, 1e-5, 1e-5])
    for j, h in enumerate(steps):
        e = jnp.zeros(6).at[j].set(h)
        fd = (f(q0 + e) - f(q0 - e)) / (2 * h)
        assert float(jnp.abs(jac[:, j] - fd).max()) <= 1e-5 * float(jnp.abs(fd).max()) + 1e-9, j
    # second order: ∂/∂θ of Σ (∂cov/∂x)², against a central difference of the Jacobian
    squares = jax.jit(lambda q: jnp.sum(jax.jacfwd(f)(q)[:, 0] ** 2))
    g = jax.jit(jax.grad(squares))(q0)[2]
    e = jnp.zeros(6).at[2].set(1e-5)
    fd = (squares(q0 + e) - squares(q0 - e)) / 2e-5
    assert abs(float(g - fd)) <= 1e-5 * abs(float(fd))


def test_separable_patch_equals_general_grid():
    """A dot patch's product of 1-D sums equals the general k×k sum: values and Jacobian."""
    q0 = jnp.asarray([19.6, 20.3, -2.2, 1.0, 1.0, 0.0])
    patch, dense = DotPatch(13, 5.0), _DensePatch(13, 5.0)
    assert patch.grid_factors() is not None and dense.grid_factors() is None
    (f_sep, j_sep), (f_gen, j_gen) = (_kernel_jacobian(c, 1.0, q0) for c in (patch, dense))
    assert float(jnp.abs(jax.jit(f_sep)(q0) - jax.jit(f_gen)(q0)).max()) <= 1e-14
    assert float(jnp.abs(j_sep - j_gen).max()) <= 1e-12 * float(jnp.abs(j_gen).max())


def test_pixel_aligned_pose_compiled_equals_whole_grid():
    """A pose that puts window starts exactly on module edges (3 px modules, R = 2.5 modules,
    a0 − R an integer): the compiled kernel must pick one window per pixel for all its uses
    (fused multiply-adds once made the weights and the erf edges disagree by a module)."""
    code = HPCode(33, 6.0, marker_id=3)
    reach = _optics.window_reach(code, 1.0, 1.0)
    assert reach == 2.5
    rows, cols = np.mgrid[140:180, 0:40]
    px = jnp.asarray(cols.ravel(), jnp.float64)
    py = jnp.asarray(rows.ravel(), jnp.float64)
    cov = jax.jit(lambda p, r: _optics.code_coverage(code, p, 1.0, 1.0, px, py, 4, r),
                  static_argnums=1)
    pose = _pose(51.0, 160.0, 0.0)
    assert float(jnp.abs(cov(pose, reach) - cov(pose, None)).max()) <= 1e-9


def test_render_window_equals_whole_grid_path():
    """``render`` under a trace of psf_sigma (as under grad) uses the whole grid: same image."""
    pose = _pose(23.7, 24.2, 0.3)
    cam = lambda s: Camera((48, 48), pixel_size=1.0, psf_sigma=s, contrast=100.0)
    local = render_image(CODE, pose, cam(1.0))
    whole = jax.jit(lambda s: render_image(CODE, pose, cam(s)))(1.0)
    assert float(jnp.abs(local - whole).max()) / 100.0 <= 1e-9


def test_code_windows_give_the_whole_image(monkeypatch):
    """Each code rendered only on the window around it (outside, its coverage is exactly 0)
    gives the image of the whole-frame evaluation bit for bit: one code inside, one partly
    outside the frame, in a pose batch, and the same pose gradient."""
    import hpjax.render._render as rendering

    cam = Camera((96, 160), pixel_size=1.0, psf_sigma=1.0, background=10.0, contrast=100.0)
    poses = [Pose(jnp.array([40.3, 47.9]), jnp.array([45.2, 51.6]), jnp.array([0.3, -2.0])),
             Pose(jnp.array([150.2, 118.0]), jnp.array([12.7, 90.4]), jnp.array([1.1, 0.4]))]
    codes = [CODE, CODE_B]
    reaches = [_optics.window_reach(c, 1.0, 1.0) for c in codes]
    side = _optics.code_window(CODE, 1.0, reaches[0])
    assert side < 96 and rendering.image_windows(codes, 1.0, reaches, cam.shape) == (
        (side, side),) * 2

    def loss(x):
        return jnp.sum(render_image(CODE, Pose(x, 45.2, 0.3), cam) ** 2)

    windowed = render_image(codes, poses, cam)
    grad = jax.grad(loss)(40.3)
    monkeypatch.setattr(rendering, "image_windows", lambda c, *args: (None,) * len(c))
    # the same sums (the unrolled kernel's vector and scalar loops may round them 1 ulp apart)
    np.testing.assert_allclose(render_image(codes, poses, cam), windowed, rtol=4e-16, atol=0)
    # (a small difference of large sums over the pixels, accumulated in another order)
    np.testing.assert_allclose(jax.grad(loss)(40.3), grad, rtol=1e-8)


# --------------------------------------------------------------------------------------------
# (b) no pixel locking: moments of the image follow sub-pixel translations and rotations

HALF_SIDE = CODE.size / 2  # px at pixel size 1


def _moments(imgs):
    """Intensity-weighted centroid (px) and principal-axis angle (rad) of each image."""
    rows, cols = np.mgrid[0 : imgs.shape[1], 0 : imgs.shape[2]]
    m = imgs.sum(axis=(1, 2))
    cx = (imgs * cols).sum(axis=(1, 2)) / m
    cy = (imgs * rows).sum(axis=(1, 2)) / m
    dx = cols[None] - cx[:, None, None]
    dy = rows[None] - cy[:, None, None]
    mu20 = (imgs * dx * dx).sum(axis=(1, 2))
    mu02 = (imgs * dy * dy).sum(axis=(1, 2))
    mu11 = (imgs * dx * dy).sum(axis=(1, 2))
    return cx, cy, 0.5 * np.arctan2(2 * mu11, mu20 - mu02)


def _linear_residual(t, y):
    return np.abs(y - np.polyval(np.polyfit(t, y, 1), t)).max()


@pytest.mark.parametrize(("sigma", "size", "th0"), [(0.5, 64, 0.05), (1.0, 72, 0.1)])
def test_no_pixel_locking(sigma, size, th0):
    """Translate by δ ∈ [0, 1] px (21 steps) in x, then y; rotate by ±0.014 rad about the centre.

    The code (and its blur) lies wholly inside the image, so the centroid of the
    background-subtracted image must move exactly by δ, and under rotation the centroid turns
    about the code origin and the principal axis of the second central moments (the image
    weighted by (x − c)(y − c)) turns by the same angle. The axis residual is reported as the
    displacement it means at the code's edge (half side, 25.5 px). At σ = 0.5 px the moments
    themselves alias slightly (≈ 3e-5 px on the axis, the same with a converged 12-point pixel
    integral): a property of sampling, not of the renderer, still inside the 1e-4 px budget.
    """
    x0, y0 = size / 2 - 0.63, size / 2 - 0.19
    background = 100.0
    d = np.linspace(0.0, 1.0, 21)
    dth = np.linspace(-0.014, 0.014, 21)
    one = np.ones_like(d)
    poses = _pose(
        np.concatenate([x0 + d, x0 * one, x0 * one]),
        np.concatenate([y0 * one, y0 + d, y0 * one]),
        np.concatenate([th0 * one, th0 * one, th0 + dth]),
    )
    cam = Camera((size, size), pixel_size=1.0, psf_sigma=sigma, background=background,
                 contrast=500.0)
    imgs = np.asarray(render_image(CODE, poses, cam)) - background
    # nothing of the code reaches the image border
    assert np.abs(imgs[:, [0, -1], :]).max() < 1e-6 and np.abs(imgs[:, :, [0, -1]]).max() < 1e-6
    cx, cy, phi = _moments(imgs)
    tx, ty, tr = slice(0, 21), slice(21, 42), slice(42, 63)
    # translation: the centroid moves by exactly δ, linearly
    assert np.abs(cx[tx] - cx[0] - d).max() <= 1e-4
    assert np.abs(cy[ty] - cy[0] - d).max() <= 1e-4
    assert _linear_residual(d, cx[tx]) <= 1e-4 and _linear_residual(d, cy[ty]) <= 1e-4
    assert np.ptp(cy[tx]) <= 1e-4 and np.ptp(cx[ty]) <= 1e-4
    # rotation about the code origin: the centroid offset turns by Δθ …
    r0 = np.array([cx[tr][10] - x0, cy[tr][10] - y0])
    assert np.hypot(*r0) > 1.0  # the centroid is off the origin (finders), so this means something
    c, s = np.cos(dth), np.sin(dth)
    pred_x = x0 + c * r0[0] - s * r0[1]
    pred_y = y0 + s * r0[0] + c * r0[1]
    assert np.hypot(cx[tr] - pred_x, cy[tr] - pred_y).max() <= 1e-4
    # … and so does the principal axis of the second moments
    dphi = phi[tr] - phi[tr][10] - dth
    assert np.abs(dphi).max() * HALF_SIDE <= 1e-4
    assert _linear_residual(dth, phi[tr]) * HALF_SIDE <= 1e-4


# --------------------------------------------------------------------------------------------
# (c) gradients against central finite differences, forward mode, straight-through rounding

GRAD_SHAPE = (48, 48)
PARAMS = {"x": 23.7, "y": 23.2, "theta": 0.3, "pixel_size": 1.1, "psf_sigma": 1.2,
          "contrast": 800.0}
FD_STEP = {"x": 1e-4, "y": 1e-4, "theta": 1e-5, "pixel_size": 1e-5, "psf_sigma": 1e-4,
           "contrast": 1e-2}
WEIGHTS = np.random.default_rng(7).normal(size=GRAD_SHAPE)


def _loss(p, bits=None):
    cam = Camera(GRAD_SHAPE, pixel_size=p["pixel_size"], psf_sigma=p["psf_sigma"],
                 background=100.0, contrast=p["contrast"], bits=bits)
    img = render_image(CODE, Pose(p["x"], p["y"], p["theta"]), cam)
    return jnp.sum(img * WEIGHTS)


@pytest.fixture(scope="module")
def params():
    return {k: jnp.asarray(v, jnp.float64) for k, v in PARAMS.items()}


@pytest.fixture(scope="module")
def grads(params):
    return jax.jit(jax.grad(_loss))(params)


def test_grad_matches_finite_differences(params, grads):
    f = jax.jit(_loss)
    for name, step in FD_STEP.items():
        hi = dict(params, **{name: params[name] + step})
        lo = dict(params, **{name: params[name] - step})
        fd = (float(f(hi)) - float(f(lo))) / (2 * step)
        g = float(grads[name])
        assert np.isfinite(g)
        assert abs(fd) > 1e-3, f"∂L/∂{name} is too small to test: {fd}"
        rel = abs(g - fd) / abs(fd)
        assert rel <= 1e-5, f"∂L/∂{name}: grad {g:.10g}, finite difference {fd:.10g}, rel {rel:.1e}"


def test_jacfwd_agrees_with_grad(params, grads):
    fwd = jax.jit(jax.jacfwd(_loss))(params)
    for name in PARAMS:
        assert np.isfinite(float(fwd[name]))
        assert float(fwd[name]) == pytest.approx(float(grads[name]), rel=1e-10, abs=1e-12)


def test_quantised_gradient_is_straight_through(params, grads):
    g12 = jax.jit(jax.grad(lambda p: _loss(p, bits=12)))(params)
    for name in PARAMS:
        assert float(g12[name]) == pytest.approx(float(grads[name]), rel=1e-12, abs=1e-12)


def test_noisy_gradient_is_finite():
    """Reparameterised shot noise: no NaN where the signal is zero (pixels far from the code)."""
    cam = Camera((48, 48), pixel_size=1.0, psf_sigma=1.0, contrast=800.0, gain=2.0,
                 read_noise=3.0)
    key = jax.random.key(3)
    y, theta = jnp.asarray(24.3), jnp.asarray(0.2)

    def loss(x):
        return jnp.sum(render_image(CODE, Pose(x, y, theta), cam, key) * WEIGHTS)

    x = jnp.asarray(-10.4)  # the code covers the left half of the image only
    ideal = render_image(CODE, Pose(x, y, theta), Camera((48, 48), pixel_size=1.0, psf_sigma=1.0))
    assert float(jnp.min(ideal)) == 0.0 and float(jnp.max(ideal)) > 0.9
    g = float(jax.grad(loss)(x))
    assert np.isfinite(g) and g != 0.0
    assert float(jax.jacfwd(loss)(x)) == pytest.approx(g, rel=1e-10)


# --------------------------------------------------------------------------------------------
# (d) sensor noise model on a flat field

FAR = _pose(-1e4, -1e4, 0.0)  # a code far outside the image: background only
FLAT = {"background": 1000.0, "gain": 2.0, "read_noise": 5.0, "quadrature": 1}
FLAT_VAR = 5.0**2 + 1000.0 / 2.0  # read σ² + signal/gain (DN²)


def _flat(shape=(1000, 1000), seed=0, **kw):
    cam = Camera(shape, pixel_size=1.0, **{**FLAT, **kw})
    return np.asarray(render_image(CODE, FAR, cam, key=jax.random.key(seed)))


def _check_mean_var(img, mean, var):
    n = img.size
    assert abs(img.mean() - mean) <= 0.02 * mean
    assert abs(img.mean() - mean) <= 5 * np.sqrt(var / n)  # much tighter than 2 %
    assert abs(img.var() - var) <= 0.02 * var


@pytest.mark.parametrize("shot_noise", ["gaussian", "poisson"])
def test_flat_field_mean_and_variance(shot_noise):
    img = _flat(shot_noise=shot_noise)
    assert img.shape == (1000, 1000) and img.dtype == np.float64
    _check_mean_var(img, 1000.0, FLAT_VAR)
    if shot_noise == "poisson":  # exact sampling: whole electrons, without read noise
        img = _flat(shot_noise="poisson", read_noise=0.0, seed=5)
        assert np.array_equal(img * 2.0, np.round(img * 2.0))
        _check_mean_var(img, 1000.0, 1000.0 / 2.0)


def test_flat_field_quantised_12_bits():
    img = _flat(bits=12, seed=1)
    assert np.array_equal(img, np.round(img))
    assert img.min() >= 0 and img.max() <= 4095
    _check_mean_var(img, 1000.0, FLAT_VAR + 1.0 / 12.0)  # + rounding noise


def test_quantised_8_bits_clips_to_full_scale():
    img = _flat((200, 200), bits=8, background=250.0, seed=2)
    assert np.array_equal(img, np.round(img))
    assert img.min() >= 0 and img.max() == 255
    std = np.sqrt(25.0 + 250.0 / 2.0)
    expected = 0.5 * jax.scipy.special.erfc((254.5 - 250.0) / std / np.sqrt(2.0))
    assert np.mean(img == 255) == pytest.approx(float(expected), abs=0.01)
    low = _flat((200, 200), bits=8, background=3.0, seed=3)
    assert low.min() == 0 and low.max() <= 255 and np.array_equal(low, np.round(low))


def test_full_well_saturation():
    # full well 1500 e⁻ at 2 e⁻/DN: 750 DN
    img = _flat((200, 200), background=740.0, full_well=1500.0, seed=4)
    assert img.max() == 750.0
    std = np.sqrt(25.0 + 740.0 / 2.0)
    expected = 0.5 * jax.scipy.special.erfc(10.0 / std / np.sqrt(2.0))
    assert np.mean(img == 750.0) == pytest.approx(float(expected), abs=0.01)


def test_noise_only_with_key_and_reproducible():
    pose = _pose(23.6, 24.1, 0.2)
    noisy = Camera((48, 48), pixel_size=1.0, background=50.0, contrast=400.0, gain=2.0,
                   read_noise=3.0)
    ideal = Camera((48, 48), pixel_size=1.0, psf_sigma=1.0, background=50.0, contrast=400.0)
    clean = render_image(CODE, pose, noisy)
    assert np.array_equal(np.asarray(clean), np.asarray(render_image(CODE, pose, ideal)))
    k1, k2 = jax.random.key(1), jax.random.key(2)
    a, b = render_image(CODE, pose, noisy, k1), render_image(CODE, pose, noisy, key=k1)
    assert np.array_equal(np.asarray(a), np.asarray(b))
    c = np.asarray(render_image(CODE, pose, noisy, k2))
    assert np.mean(np.asarray(a) != c) > 0.99
    raw = np.asarray(render_image(CODE, pose, noisy, jax.random.PRNGKey(1)))  # legacy keys work too
    assert not np.array_equal(raw, np.asarray(clean))
    # a batch drawn with one key gets different noise in every image
    batch = np.asarray(render_image(CODE, _pose([23.6, 23.6], [24.1, 24.1], [0.2, 0.2]), noisy, k1))
    assert batch.shape == (2, 48, 48) and np.mean(batch[0] != batch[1]) > 0.99


# --------------------------------------------------------------------------------------------
# (e) vmap over poses, one compilation; batched poses


def test_codes_differing_in_id_share_one_compilation():
    """The module grid is an input of the compiled renderer: another ID, no compilation; each
    image that of its own code (its modules read back from the rendered image)."""
    cam = Camera((64, 64), pixel_size=1.0, psf_sigma=0.8, contrast=100.0)
    pose = _pose(32.2, 31.9, 0.0)
    render_image(HPCode(21, 4.0, 0), pose, cam).block_until_ready()
    with count_compiles() as compiled:
        imgs = {i: np.asarray(render_image(HPCode(21, 4.0, i), pose, cam)) for i in (1, 5, 7)}
    assert len(compiled) == 0
    centre = np.rint(2.0 * (np.arange(21) - 10)).astype(int)  # 2 px modules, centres (px)
    for i, img in imgs.items():
        levels = img[np.rint(31.9 + centre).astype(int)][:, np.rint(32.2 + centre).astype(int)]
        assert np.array_equal(levels > 50.0, HPCode(21, 4.0, i).modules), i


def test_vmap_equals_loop_in_one_compilation():
    cam = Camera((40, 44), pixel_size=1.0, psf_sigma=0.6, background=20.0, contrast=300.0)
    rng = np.random.default_rng(11)
    xs = 21.5 + rng.uniform(-3, 3, 64)
    ys = 19.5 + rng.uniform(-3, 3, 64)
    ths = rng.uniform(-np.pi, np.pi, 64)
    poses = _pose(xs, ys, ths)
    with count_compiles() as compiled:
        batch = jax.vmap(lambda p: render_image(CODE, p, cam))(poses)
        batch.block_until_ready()
    assert len(compiled) == 1
    assert batch.shape == (64, 40, 44)
    with count_compiles() as compiled:  # Python floats: still one compilation for all 64
        loop = np.stack([np.asarray(render_image(CODE, Pose(float(x), float(y), float(t)), cam))
                         for x, y, t in zip(xs, ys, ths, strict=True)])
    assert len(compiled) == 1
    assert np.abs(np.asarray(batch) - loop).max() / 300.0 <= 1e-14  # rounding: ~30 ulps
    batched = render_image(CODE, poses, cam)  # Pose fields of shape (B,)
    assert batched.shape == (64, 40, 44)
    # the batched path splits the pixels into smaller chunks (memory): a few ulps apart
    assert np.abs(np.asarray(batched) - np.asarray(batch)).max() / 300.0 <= 1e-12
    with count_compiles() as compiled:  # new values, same shapes: no new compilation
        render_image(CODE, _pose(xs + 0.1, ys, ths), cam).block_until_ready()
    assert len(compiled) == 0


# --------------------------------------------------------------------------------------------
# (f) scenes, polarity, float32


def _two_code_camera(**kw):
    return Camera((48, 80), pixel_size=2.0, psf_sigma=0.5, **kw)


def test_two_code_scene_is_sum_of_coverages():
    pa, pb = _pose(20.2, 23.7, 0.2), _pose(58.6, 24.1, -0.4)
    camera = _two_code_camera(background=10.0, contrast=300.0)
    scene = render_image([CODE, CODE_B], [pa, pb], camera)
    cov_a = render_image(CODE, pa, _two_code_camera())
    cov_b = render_image(CODE_B, pb, _two_code_camera())
    assert float(cov_a.max()) > 0.9 and float(cov_b.max()) > 0.9
    expected = 10.0 + 300.0 * (cov_a + cov_b)
    assert float(jnp.abs(scene - expected).max()) <= 1e-9
    # a tuple works as well as a list
    same = render_image((CODE, CODE_B), (pa, pb), _two_code_camera(background=10.0, contrast=300.0))
    assert float(jnp.abs(same - scene).max()) == 0.0


def test_dark_polarity():
    pose = _pose(20.2, 23.7, 0.2)
    cov = render_image(CODE, pose, _two_code_camera())
    dark = render_image(CODE, pose, _two_code_camera(polarity="dark", background=400.0,
                                               contrast=300.0))
    assert float(jnp.abs(dark - (400.0 - 300.0 * cov)).max()) <= 1e-9


def test_float32():
    f32 = jnp.float32
    kw = {"background": 10.0, "contrast": 250.0}
    cam32 = Camera((48, 48), pixel_size=f32(1.0), psf_sigma=f32(1.0),
                   **{k: f32(v) for k, v in kw.items()})
    cam64 = Camera((48, 48), pixel_size=1.0, psf_sigma=1.0, **kw)
    img32 = render_image(CODE, _pose(23.3, 24.6, 0.4, f32), cam32)
    img64 = render_image(CODE, _pose(23.3, 24.6, 0.4), cam64)
    assert img32.dtype == jnp.float32 and img64.dtype == jnp.float64
    err = float(jnp.abs(img32.astype(jnp.float64) - img64).max()) / 250.0
    assert err <= 1e-5
    noisy = Camera((48, 48), pixel_size=f32(1.0), psf_sigma=f32(1.0), background=f32(10.0),
                   contrast=f32(250.0), gain=f32(2.0), read_noise=f32(3.0), bits=12)
    img = render_image(CODE, _pose(23.3, 24.6, 0.4, f32), noisy, jax.random.key(0))
    assert img.dtype == jnp.float32
    g = jax.grad(lambda x: jnp.sum(render_image(CODE, Pose(x, f32(24.6), f32(0.4)), cam32)
                                   * WEIGHTS.astype(np.float32)))(f32(23.3))
    assert g.dtype == jnp.float32 and np.isfinite(float(g))


# --------------------------------------------------------------------------------------------
# (g) bad input


def test_bad_input():
    cam = Camera((32, 32))
    p = _pose(16.0, 16.0, 0.0)
    with pytest.raises(ValueError):
        render_image([CODE, CODE_B], [p], cam)
    with pytest.raises(ValueError):
        render_image([CODE], [p, p], cam)
    with pytest.raises(ValueError):
        render_image([], [], cam)
    for bad in (0.0, -1.0, float("nan")):
        with pytest.raises(ValueError):
            Camera((32, 32), pixel_size=bad)
        with pytest.raises(ValueError):
            Camera((32, 32), psf_sigma=bad)
    for polarity in ("grey", "Bright", ""):
        with pytest.raises(ValueError):
            Camera((32, 32), polarity=polarity)
    with pytest.raises(ValueError):
        Camera((32, 32), shot_noise="uniform")
    with pytest.raises(ValueError):
        Camera((32, 32), read_noise=-1.0)
    with pytest.raises(ValueError):
        Camera((32, 32), full_well=1000.0)  # needs a gain
    with pytest.raises(ValueError):
        Camera((0, 32))


def test_pose_repr_shows_values_and_units():
    assert repr(Pose(1.5, 2.25, 0.125)) == "Pose(x=1.5 px, y=2.25 px, theta=0.125 rad)"
    text = repr(Pose(np.array([1.0, 2.5]), np.array([3.0, 4.0]), np.array([0.1, 0.2])))
    assert text == "Pose(x=[1. , 2.5] px, y=[3., 4.] px, theta=[0.1, 0.2] rad)"
    assert Pose(np.zeros(3), 1.0, 0.0).shape == (3,)
