"""Acceptance tests of the HP-code layout: the module grid, IDs, geometry.

The expected N = 33 grid is written out here from the published layout (André et al., IEEE
T-ASE 2022), independently of
``hpjax.layout``'s helpers, and compared cell by cell.
"""

import math

import numpy as np
import pytest

from hpjax import HPCode

N = 33
FINDERS = {"corner": (0, 0), "right": (0, N - 7), "bottom": (N - 7, 0)}


def _expected_grid(n: int) -> np.ndarray:
    """The published layout, ID 0: dots at (even, even); three 7×7 finders (ring, gap ring,
    3×3 core)."""
    grid = np.zeros((n, n), bool)
    for r in range(n):
        for c in range(n):
            grid[r, c] = r % 2 == 0 and c % 2 == 0
    for r0, c0 in ((0, 0), (0, n - 7), (n - 7, 0)):
        for i in range(7):
            for j in range(7):
                ring = max(abs(i - 3), abs(j - 3))
                grid[r0 + i, c0 + j] = ring == 3 or ring <= 1
    return grid


def _runs(row) -> list[tuple[bool, int]]:
    runs = []
    for value in row:
        if runs and runs[-1][0] == bool(value):
            runs[-1] = (bool(value), runs[-1][1] + 1)
        else:
            runs.append((bool(value), 1))
    return runs


def test_grid_n33_id0_matches_design_cell_by_cell():
    code = HPCode(N, period=8.0)
    grid = code.modules
    assert grid.shape == (N, N) and grid.dtype == bool
    expected = _expected_grid(N)
    bad = np.argwhere(grid != expected)
    assert bad.size == 0, f"{len(bad)} modules differ from the layout, first at {bad[:5].tolist()}"


@pytest.mark.parametrize("name", list(FINDERS))
def test_finder_structure(name):
    r0, c0 = FINDERS[name]
    f = HPCode(N).modules[r0 : r0 + 7, c0 : c0 + 7]
    # outer ring dot-coloured, second ring background, 3×3 core dot-coloured
    ring = np.maximum(*np.meshgrid(np.abs(np.arange(7) - 3), np.abs(np.arange(7) - 3)))
    assert f[ring == 3].all()
    assert not f[ring == 2].any()
    assert f[ring <= 1].all()
    # 1:1:3:1:1 along the middle row and the middle column
    assert _runs(f[3]) == [(True, 1), (False, 1), (True, 3), (False, 1), (True, 1)]
    assert _runs(f[:, 3]) == [(True, 1), (False, 1), (True, 3), (False, 1), (True, 1)]


def test_separators_and_plain_corner():
    g = HPCode(N).modules
    # separators: the odd row/column next to each finder is background over the finder's span
    assert not g[7, 0:8].any() and not g[0:8, 7].any()  # corner
    assert not g[7, N - 8 :].any() and not g[0:8, N - 8].any()  # right
    assert not g[N - 8, 0:8].any() and not g[N - 8 :, 7].any()  # bottom
    # the bottom-right corner keeps plain dots
    br = g[N - 7 :, N - 7 :]
    r, c = np.indices(br.shape) + (N - 7)
    assert np.array_equal(br, (r % 2 == 0) & (c % 2 == 0))
    # every module with an odd row or column is background outside the finders
    r, c = np.indices((N, N))
    outside = np.ones((N, N), bool)
    for r0, c0 in FINDERS.values():
        outside[r0 : r0 + 7, c0 : c0 + 7] = False
    assert not g[outside & ((r % 2 == 1) | (c % 2 == 1))].any()
    assert g[outside & (r % 2 == 0) & (c % 2 == 0)].all()


def test_every_id_round_trips_n33():
    for marker_id in range(512):
        code = HPCode(N, period=8.0, marker_id=marker_id)
        back = HPCode.from_modules(code.modules, period=8.0)
        assert back.marker_id == marker_id
        assert back == code


def test_id_bit_positions():
    base = HPCode(N).modules
    assert base[0, 8 : N - 8 : 2].all()  # ID 0: every dot present
    for b in range(9):
        g = HPCode(N, marker_id=1 << b).modules
        diff = np.argwhere(g != base)
        assert diff.tolist() == [[0, N - 9 - 2 * b]], b  # bit b is the row-0 dot at N−9−2b
        assert not g[0, N - 9 - 2 * b]  # removed dot = 1
    g = HPCode(N, marker_id=0b101100110).modules
    bits = [int(not g[0, N - 9 - 2 * b]) for b in range(9)]
    assert sum(bit << b for b, bit in enumerate(bits)) == 0b101100110


# Wrongly typed arguments: HPCode raises ValueError itself, but under the tests' run-time type
# checker (conftest.py) the annotation check fires first with a TypeCheckError (a TypeError).
WRONG_TYPE = (ValueError, TypeError)


# N must be odd and ≥ 17 (4k+1 as published; 4k+3 codes such as N = 39 exist too and are
# accepted by hpjax.layout, so 31 is not a bad N any more).
@pytest.mark.parametrize("n", [16, 32, 34, 13, 15, 1, 0, -3, True])
def test_bad_n_modules(n):
    with pytest.raises(ValueError):
        HPCode(n)


@pytest.mark.parametrize("n", ["33", 33.0, None])
def test_bad_n_modules_type(n):
    with pytest.raises(WRONG_TYPE):
        HPCode(n)


@pytest.mark.parametrize(("n", "marker_id"), [(33, 512), (33, -1), (17, 2), (37, 2048), (33, True)])
def test_id_does_not_fit(n, marker_id):
    with pytest.raises(ValueError):
        HPCode(n, marker_id=marker_id)


def test_id_wrong_type():
    with pytest.raises(WRONG_TYPE):
        HPCode(33, marker_id=1.0)


@pytest.mark.parametrize("period", [0.0, -1.0, -0.0, math.nan, math.inf, -math.inf])
def test_bad_period(period):
    with pytest.raises(ValueError):
        HPCode(33, period=period)


@pytest.mark.parametrize("period", ["abc", None])
def test_bad_period_type(period):
    with pytest.raises(WRONG_TYPE):
        HPCode(33, period=period)


@pytest.mark.parametrize(("n", "n_periods", "id_bits"), [(17, 9, 1), (33, 17, 9), (37, 19, 11)])
def test_counts(n, n_periods, id_bits):
    code = HPCode(n, period=2.0)
    assert code.n_periods == n_periods
    assert code.id_bits == id_bits
    assert code.modules[0::2, 0::2].shape == (n_periods, n_periods)
    HPCode(n, marker_id=2**id_bits - 1)  # the largest ID fits


@pytest.mark.parametrize("n", [17, 33, 37])
def test_code_frame_coordinates(n):
    lam = 8.0
    code = HPCode(n, period=lam)
    half = (n - 1) // 2
    u, v = code.module_centres()
    assert u.shape == v.shape == (n, n)
    assert u[half, half] == 0.0 and v[half, half] == 0.0  # central module at the origin
    assert code.modules[half, half]  # … and it is a dot
    r, c = np.indices((n, n))
    np.testing.assert_allclose(u, (c - half) * lam / 2, atol=1e-12)  # +u along columns
    np.testing.assert_allclose(v, (r - half) * lam / 2, atol=1e-12)  # +v along rows
    f = code.finder_centres()
    e = (n - 7) / 2 * lam / 2
    np.testing.assert_allclose(f["corner"], (-e, -e), atol=1e-12)
    np.testing.assert_allclose(f["right"], (e, -e), atol=1e-12)
    np.testing.assert_allclose(f["bottom"], (-e, e), atol=1e-12)
    dots = code.dot_centres()
    assert dots.shape == (int(code.modules.sum()), 2)
    np.testing.assert_allclose(np.sort(dots[:, 0] + 1j * dots[:, 1]),
                               np.sort(u[code.modules] + 1j * v[code.modules]))
    assert any(np.allclose(d, 0.0) for d in dots)
    ids = code.id_bit_centres()
    assert ids.shape == (code.id_bits, 2)
    for b, (ub, vb) in enumerate(ids):
        assert ub == pytest.approx((n - 9 - 2 * b - half) * lam / 2)
        assert vb == pytest.approx(-half * lam / 2)
    assert code.module_size == lam / 2 and code.size == pytest.approx(n * lam / 2)


def _corrupt(r, c):
    g = np.array(HPCode(N).modules)
    g[r, c] = ~g[r, c]
    return g


@pytest.mark.parametrize(
    "bitmap",
    [
        _corrupt(3, 3),  # finder core
        _corrupt(1, 1),  # finder gap ring
        _corrupt(0, N - 1),  # right finder ring
        _corrupt(N - 1, 0),  # bottom finder ring
        _corrupt(16, 16),  # central dot missing
        _corrupt(N - 1, N - 1),  # bottom-right plain dot missing
        _corrupt(15, 15),  # background module lit
        _corrupt(7, 3),  # separator lit
        _corrupt(1, 10),  # next to an ID dot
        np.ones((N, N), bool),
        np.zeros((N, N), bool),
        np.zeros((31, 31), bool),
        np.zeros((33, 31), bool),
        np.zeros(33, bool),
    ],
)
def test_from_modules_rejects_corrupted(bitmap):
    with pytest.raises(ValueError):
        HPCode.from_modules(bitmap)


def test_from_modules_accepts_non_bool_and_modules_read_only():
    code = HPCode(N, period=8.0, marker_id=300)
    assert HPCode.from_modules(code.modules.astype(np.uint8) * 255, period=8.0) == code
    with pytest.raises(ValueError):
        code.modules[0, 0] = False  # the cached grid is shared: it must not be writable
    assert HPCode(N, marker_id=300).modules[0, 0]


# -- DotPatch: the finder-less periodic area ---------------------------------------------------
def test_dot_patch_grid_cell_by_cell():
    from hpjax import DotPatch

    for n in (3, 9, 11, 33):
        p = DotPatch(n, 5.0)
        expected = np.array([[r % 2 == 0 and c % 2 == 0 for c in range(n)] for r in range(n)])
        assert p.modules.shape == (n, n) and p.modules.dtype == bool
        assert (p.modules == expected).all()
        assert p.n_periods == (n + 1) // 2 and p.modules.sum() == ((n + 1) // 2) ** 2
        assert p.id_bits == 0 and p.marker_id == 0 and p.finder_centres() == {}
        assert p.id_bit_centres().shape == (0, 2) and p.periodic_mask().all()
        assert p.size == pytest.approx(n * 2.5) and p.module_size == 2.5
    assert DotPatch.from_periods(5, 2.0) == DotPatch(9, 2.0)
    assert DotPatch(11, 1.0).centre_phase == pytest.approx(math.pi)  # N = 4k+3: central gap
    assert DotPatch(9, 1.0).centre_phase == 0.0
    # a layout of its own: not equal to the HP code of the same N, hashable (a jit static)
    assert DotPatch(33, 1.0) != HPCode(33, 1.0) and len({DotPatch(9), DotPatch(9)}) == 1
    with pytest.raises(ValueError):
        DotPatch(9).modules[0, 0] = False  # read-only
    u, v = DotPatch(9, 4.0).dot_centres().T  # the code frame: centred on the central dot
    assert np.allclose([u.mean(), v.mean()], 0.0) and np.allclose(sorted(set(u)),
                                                                   [-8, -4, 0, 4, 8])


@pytest.mark.parametrize("n", [8, 2, 1, 0, -3, True, 9.0, "9"])
def test_dot_patch_bad_n(n):
    from hpjax import DotPatch

    with pytest.raises(WRONG_TYPE):
        DotPatch(n, 1.0)


def test_dot_patch_rejects_id_and_bad_period_and_bitmaps():
    from hpjax import DotPatch

    with pytest.raises(ValueError, match="ID"):
        DotPatch(9, 1.0, 1)
    with pytest.raises(ValueError, match="ID"):
        DotPatch(9, 1.0).with_id(1)
    for period in (0.0, -1.0, math.nan, "abc"):
        with pytest.raises(WRONG_TYPE):
            DotPatch(9, period)
    with pytest.raises(ValueError):
        DotPatch.from_periods(1)
    p = DotPatch(9, 3.0)
    assert DotPatch.from_modules(p.modules.astype(int), 3.0) == p
    bad = p.modules.copy()
    bad[4, 4] = False
    with pytest.raises(ValueError, match="row 4, col 4"):
        DotPatch.from_modules(bad)
    with pytest.raises(ValueError):
        DotPatch.from_modules(HPCode(17).modules)  # finders are not a dot patch
    from hpjax.mask import code_to_svg

    assert "<rect" in code_to_svg(p)  # exports like an HP code


def test_dot_patch_renders_mass_and_centroid():
    """Rendered through hpjax.render: the image's sum is the dots' area (PSF and pixel
    integration conserve mass) and its centroid is the pose (the patch is centro-symmetric)."""
    import jax.numpy as jnp

    import hpjax

    p = hpjax.DotPatch(9, 5.0)  # 25 dots of 2.5 × 2.5 px at pixel size 1
    cam = hpjax.Camera((48, 48), pixel_size=1.0, psf_sigma=1.0, contrast=1.0)
    pose = hpjax.Pose(23.37, 24.81, 0.3)
    img = np.asarray(hpjax.render_image(p, pose, cam))
    assert img.sum() == pytest.approx(25 * 2.5**2, rel=1e-9)
    yy, xx = np.indices(img.shape)
    assert (xx * img).sum() / img.sum() == pytest.approx(23.37, abs=1e-9)
    assert (yy * img).sum() / img.sum() == pytest.approx(24.81, abs=1e-9)
    assert float(jnp.max(jnp.abs(hpjax.render_image(p, pose, cam) - img))) == 0.0


def test_dot_patch_crlb_matches_finite_difference_fisher():
    """hpjax.crlb of a patch equals the bound from a finite-difference Jacobian of rendered
    images (read noise σ: F = JᵀJ/σ², parameters x, y, θ, pixel size, background, contrast)."""
    import dataclasses

    import hpjax

    p = hpjax.DotPatch(9, 5.0)
    cam = hpjax.Camera((48, 48), pixel_size=1.0, psf_sigma=1.0, background=100.0,
                       contrast=200.0, read_noise=20.0)
    x, y, th = 23.6, 24.2, 0.4
    h = 1e-4

    def img(x=x, y=y, th=th, **kw):
        pose = hpjax.Pose(x, y, th)
        return np.asarray(hpjax.render_image(p, pose, dataclasses.replace(cam, **kw)))

    cols = [(img(x=x + h) - img(x=x - h)) / (2 * h), (img(y=y + h) - img(y=y - h)) / (2 * h),
            (img(th=th + h) - img(th=th - h)) / (2 * h),
            (img(pixel_size=1 + h) - img(pixel_size=1 - h)) / (2 * h),
            np.ones(cam.shape), (img() - 100.0) / 200.0]
    jac = np.stack([c.ravel() for c in cols], axis=1)
    std = np.sqrt(np.diag(np.linalg.inv(jac.T @ jac / 20.0**2)))
    bound = hpjax.crlb(p, hpjax.Pose(x, y, th), cam)
    assert bound.names[:6] == ("x", "y", "theta", "pixel_size", "background", "contrast")
    np.testing.assert_allclose(np.asarray(bound.std[:6]), std, rtol=1e-5)
