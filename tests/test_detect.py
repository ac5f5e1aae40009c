"""detect(): rendered scenes with known truth, real microscope images, and bad input."""

import numpy as np
import pytest
import stress
from skimage import filters
from skimage.io import imread

from hpjax import Camera, HPCode, Pose, detect, relative_pose, render_image
from hpjax.estimate import _detect
from hpjax.estimate._decode import sample_bilinear
from hpjax.estimate._finders import _fill_holes, _hull_pixels
from hpjax.estimate._gray import as_gray_image


def _angle_diff(a, b):
    return float(np.angle(np.exp(1j * (a - b))))


def _scene(codes, poses, shape=(512, 512), **camera):
    cam = Camera(shape, pixel_size=camera.pop("pixel_size", 1.0), psf_sigma=1.0, **camera)
    return np.array(render_image(codes, poses, cam))


@pytest.fixture(scope="module")
def ideal_case():
    """N = 33, 8 px period, 512×512, float64, no noise, σ = 1 px; poses within ±80 px."""
    rng = np.random.default_rng(7)
    code = HPCode(33, 8.0, marker_id=301)
    truths = [Pose(256 + rng.uniform(-80, 80), 256 + rng.uniform(-80, 80),
                   rng.uniform(-np.pi, np.pi)) for _ in range(3)]
    images = [_scene(code, t) for t in truths]
    found = [detect(im, period=8.0, snapshot=256) for im in images]
    return code, truths, found


def test_ideal_images(ideal_case):
    """Measured ≈ 2e-7 px, 1e-8 rad; acceptance 1e-4 px std / 3e-4 max, 5e-6 rad, 2e-4 size."""
    code, truths, found = ideal_case
    for truth, markers in zip(truths, found, strict=True):
        assert len(markers) == 1
        m = markers[0]
        assert m.status == "ok" and m.id == 301 and m.n_modules == 33
        assert m.polarity == "bright"
        assert abs(float(m.pose.x) - float(truth.x)) < 2e-5
        assert abs(float(m.pose.y) - float(truth.y)) < 2e-5
        assert abs(_angle_diff(float(m.pose.theta), float(truth.theta))) < 1e-6
        assert abs(m.pixel_size - 1.0) < 2e-4
        assert m.quality["id_confidence"] > 0.8 and m.quality["layout_match"] > 0.99


def test_marker_fields_and_relative_pose(ideal_case):
    code, truths, found = ideal_case
    m = found[0][0]
    row = m.as_dict()
    for key in ("id", "x", "y", "theta", "pixel_size", "x_phys", "y_phys", "status",
                "peak_power", "residual_rms", "non_orthogonality", "period_u", "period_v"):
        assert key in row
    assert m.physical_position == pytest.approx((float(m.pose.x) * m.pixel_size,
                                                 float(m.pose.y) * m.pixel_size))
    rel = relative_pose(m, m)
    assert float(rel.x) == 0 and float(rel.theta) == 0


def test_two_codes_same_id_dark_polarity_and_relative_pose():
    """Two codes with the same ID are both reported; dark dots; relative pose in code-1 axes."""
    code = HPCode(33, 6.0, marker_id=12)
    p1, p2 = Pose(150.4, 160.2, 0.1), Pose(370.7, 330.1, 0.1 + np.pi / 2)
    img = _scene([code, code], [p1, p2], background=3000.0, contrast=2000.0, polarity="dark")
    markers = detect(img, period=6.0)
    assert [m.id for m in markers] == [12, 12]
    assert all(m.status == "ok" and m.polarity == "dark" for m in markers)
    a, b = markers
    for m, t in ((a, p1), (b, p2)):
        assert abs(float(m.pose.x) - float(t.x)) < 1e-4
        assert abs(float(m.pose.y) - float(t.y)) < 1e-4
    rel = relative_pose(a, b)
    c, s = np.cos(0.1), np.sin(0.1)
    dx, dy = 370.7 - 150.4, 330.1 - 160.2  # px; pixel size 1 (physical units per px)
    assert float(rel.x) == pytest.approx(c * dx + s * dy, rel=1e-5)
    assert float(rel.y) == pytest.approx(-s * dx + c * dy, rel=1e-5)
    assert float(rel.theta) == pytest.approx(np.pi / 2, abs=1e-6)


def test_noisy_twelve_bit_image_is_detected():
    code = HPCode(33, 8.0, marker_id=77)
    truth = Pose(250.3, 262.8, -0.6)
    cam = Camera((512, 512), pixel_size=1.0, psf_sigma=1.0, background=1000.0, contrast=2000.0,
                 read_noise=650.0, bits=12)
    img = np.asarray(render_image(code, truth, cam, key=__import__("jax").random.key(3)))
    (m,) = detect(img.astype(np.uint16), period=8.0)
    assert m.status == "ok" and m.id == 77
    assert abs(float(m.pose.x) - float(truth.x)) < 0.1  # CRLB ≈ 0.016 px here
    assert abs(float(m.pose.y) - float(truth.y)) < 0.1
    # the last step: refined with the image's own noise model (σ ≈ 650 DN found)
    (r,) = detect(img.astype(np.uint16), period=8.0, refine="auto")
    assert r.quality["refine_status"] == "converged" and r.id == 77
    assert 0.5 < r.quality["refine_std_x"] / 0.016 < 2  # its standard error: the bound's size
    assert abs(float(r.pose.x) - float(truth.x)) < 0.08
    assert abs(float(r.pose.y) - float(truth.y)) < 0.08
    with pytest.raises(ValueError, match="refine must be"):
        detect(img, period=8.0, refine="yes")


def test_refine_auto_keeps_the_phase_estimate_of_a_noise_free_image(ideal_case):
    code, truths, found = ideal_case
    image = _scene(code, truths[0])
    (m,) = detect(image, period=8.0, snapshot=256, refine="auto")
    assert "refine_status" not in m.quality  # noise-free: nothing to gain
    assert m.pose == found[0][0].pose


def _qr_like(size=25, ppm=6, seed=0):
    """A plain QR-code-like bitmap: three finders, timing rows, random data modules."""
    grid = stress.qr_grid(size, np.random.default_rng(seed))
    img = np.kron(np.pad(grid, 4), np.ones((ppm, ppm)))
    return 255 * (1 - filters.gaussian(img, 1.0))


@pytest.mark.parametrize(
    "image",
    [
        np.zeros((200, 200)),
        np.random.default_rng(0).normal(100, 20, (300, 300)),
        _qr_like(),
        np.full((128, 128), 255, np.uint8),
        np.full((64, 64), np.nan),
        np.zeros((1, 1)),
        np.zeros((0, 5)),
    ],
    ids=["blank", "noise", "qr-code", "saturated", "nan", "1x1", "empty"],
)
def test_bad_images_give_no_markers(image):
    assert detect(image, period=8.0) == []


def test_code_near_the_border_is_measured_and_a_cut_one_reported():
    """Half a module of margin: measured "ok" on a snapshot padded past the frame (all four
    sides by quarter turns); its free corner cut by a module: status "border", pose still
    measured."""
    code = HPCode(33, 6.0, marker_id=3)
    # the code's left edge (x = 51 − 49.5 px) is half a module (1.5 px) inside the frame
    img = _scene(code, Pose(51.0, 160.0, 0.0), shape=(320, 320))
    for k in range(4):
        (m,) = detect(np.rot90(img, k), period=6.0)
        x, y = 51.0, 160.0
        for _ in range(k):
            x, y = y, 319 - x
        assert m.status == "ok" and m.id == 3, (k, m.status)
        assert abs(float(m.pose.x) - x) < 2e-3 and abs(float(m.pose.y) - y) < 2e-3
        assert m.quality["border_margin"] == pytest.approx(0.5, abs=0.02)
    # the free corner 1 module (3 px) past the right edge (θ = −45°)
    img = _scene(code, Pose(252.0, 160.0, -np.pi / 4), shape=(320, 320))
    (m,) = detect(img, period=6.0)
    assert m.status == "border" and m.quality["border_margin"] == pytest.approx(-1.0, abs=0.02)
    assert 0 < m.quality["cut_fraction"] < 0.01
    assert abs(float(m.pose.x) - 252.0) < 1e-3 and abs(float(m.pose.y) - 160.0) < 1e-3


def test_nan_pixels_and_rgb_input():
    code = HPCode(33, 6.0, marker_id=9)
    img = _scene(code, Pose(160.2, 158.9, 0.3), shape=(320, 320))
    img[5:9, 5:9] = np.nan
    assert [m.id for m in detect(img, period=6.0)] == [9]
    rgb = np.repeat(img[..., None], 3, axis=-1)
    assert [m.id for m in detect(np.nan_to_num(rgb), period=6.0)] == [9]


@pytest.mark.parametrize("bad", [np.zeros((4, 4, 5)), np.zeros((3, 3, 3, 3)), "image.png"])
def test_invalid_arrays_raise_value_error(bad):
    with pytest.raises((ValueError, TypeError)):
        detect(bad, period=8.0)


@pytest.mark.parametrize("period", [0.0, -1.0, float("nan")])
def test_invalid_period_raises(period):
    with pytest.raises(ValueError, match="period"):
        detect(np.zeros((32, 32)), period=period)


# -- large frames: the reduced (point-sampled) finder search ---------------------------------


def _pasted(codes, poses, shape, crop=400, background=300.0, contrast=1500.0):
    """Codes rendered (noise-free, σ 1.2 px, pixel size 1) on crops pasted into a flat frame."""
    cam = Camera((crop, crop), pixel_size=1.0, psf_sigma=1.2, background=0.0, contrast=contrast)
    img = np.full(shape, background)
    for code, p in zip(codes, poses, strict=True):
        ox, oy = round(float(p.x)) - crop // 2, round(float(p.y)) - crop // 2
        local = Pose(float(p.x) - ox, float(p.y) - oy, float(p.theta))
        img[oy : oy + crop, ox : ox + crop] += np.asarray(render_image(code, local, cam))
    return img


def _no_full_search(monkeypatch):
    def fail(*args, **kwargs):
        raise AssertionError("the full-resolution finder search ran")
    monkeypatch.setattr(_detect, "find_finders", fail)


def test_large_frame_uses_the_reduced_search(monkeypatch):
    """16 px period (8 px modules): found on every 3rd pixel, measured as on the full image."""
    poses = [Pose(420.3, 610.7, -1.52), Pose(1180.6, 700.2, 0.4)]
    codes = [HPCode(33, 16.0, 5), HPCode(33, 16.0, 6)]
    img = _pasted(codes, poses, (1200, 1500))
    full = detect(img, period=16.0, downsample=1)
    _no_full_search(monkeypatch)
    fast = detect(img, period=16.0)
    assert [m.id for m in fast] == [m.id for m in full] == [5, 6]
    for m, f, t in zip(fast, full, poses, strict=True):
        assert m.status == "ok" and m.n_modules == 33
        assert abs(float(m.pose.x) - float(t.x)) < 2e-4 and abs(float(m.pose.y) - float(t.y)) < 2e-4
        assert abs(float(m.pose.x) - float(f.pose.x)) < 1e-4
        assert abs(m.pixel_size - f.pixel_size) < 1e-5


def test_noisy_large_frame_uses_block_means(monkeypatch):
    """Read noise 300 DN on a 1500 DN contrast: the 3×3 block means still show both codes."""
    from hpjax.estimate._finders import coarse_codes_reduced
    poses = [Pose(420.3, 610.7, 0.3), Pose(1180.6, 700.2, -2.0)]
    codes = [HPCode(33, 16.0, 1), HPCode(33, 16.0, 2)]
    img = _pasted(codes, poses, (1200, 1500))
    img += np.random.default_rng(0).normal(0.0, 300.0, img.shape)
    found, _ = coarse_codes_reduced(img, 3, average=True)
    assert len(found) == 2
    _no_full_search(monkeypatch)
    markers = detect(img, period=16.0)
    assert [m.id for m in markers] == [1, 2] and all(m.ok for m in markers)
    for m, t in zip(markers, poses, strict=True):
        assert abs(float(m.pose.x) - float(t.x)) < 0.05 and abs(float(m.pose.y) - float(t.y)) < 0.05


def test_small_modules_fall_back_to_the_full_search(monkeypatch):
    """6 px period (3 px modules, 1.5 samples at factor 2): the reduced search is not trusted."""
    calls = []
    full_search = _detect.find_finders
    monkeypatch.setattr(_detect, "find_finders",
                        lambda *a, **k: calls.append(1) or full_search(*a, **k))
    img = _pasted([HPCode(33, 6.0, 9)], [Pose(400.4, 390.8, 0.7)], (800, 800), crop=300)
    markers = detect(img, period=6.0)
    assert [m.id for m in markers] == [9] and markers[0].ok
    assert calls  # the full search ran


def test_large_frame_with_nan_pixels_in_a_code():
    """A NaN inside a snapshot of the fast path: measured on the cleaned image instead."""
    img = _pasted([HPCode(33, 20.0, 3)], [Pose(410.2, 395.6, 0.2)], (800, 820), crop=500)
    img[380:383, 470:472] = np.nan
    markers = detect(img, period=20.0)
    assert [m.id for m in markers] == [3] and markers[0].ok
    assert abs(float(markers[0].pose.x) - 410.2) < 0.05


def test_region_helpers_match_regionprops():
    """_fill_holes / _hull_pixels give regionprops' image_filled, Euler number, area_convex."""
    from skimage import measure
    rng = np.random.default_rng(3)
    n = 0
    for _ in range(20):
        blobs = filters.gaussian(rng.random((50, 50)), rng.uniform(1.0, 3.0)) > 0.5
        for p in measure.regionprops(measure.label(blobs, connectivity=2)):
            filled, holes = _fill_holes(p.image)
            assert np.array_equal(filled, p.image_filled)
            assert 1 - holes == p.euler_number
            assert _hull_pixels(filled) == p.area_convex
            n += 1
    assert n > 50


def test_sample_bilinear():
    img = np.arange(20.0).reshape(4, 5) ** 1.5
    x, y = np.array([0.0, 1.25, 4.0, 3.5, -0.1]), np.array([0.0, 2.5, 3.0, 0.75, 1.0])
    v = sample_bilinear(img, x, y)
    x0, y0 = np.floor(x[:4]).astype(int), np.floor(y[:4]).astype(int)
    x1, y1 = np.minimum(x0 + 1, 4), np.minimum(y0 + 1, 3)
    fx, fy = x[:4] - x0, y[:4] - y0
    ref = (img[y0, x0] * (1 - fx) * (1 - fy) + img[y0, x1] * fx * (1 - fy)
           + img[y1, x0] * (1 - fx) * fy + img[y1, x1] * fx * fy)
    np.testing.assert_allclose(v[:4], ref, rtol=1e-12)
    assert np.isnan(v[4])


# -- real microscope images (../shared/data) ------------------------------------------------

REAL = {
    # file: (period, N, pixel size (µm/px), ids)
    "HPCodeImage_20um.png": (20.0, 39, 2.40, [0, 1]),
    "Image96.png": (15.5, 33, 1.04, [0, 1]),
    "code31.jpg": (15.5, 37, 15.5 / 7.5, [0, 1, 2]),
}


def _real(data_dir, name):
    return as_gray_image(imread(data_dir / name))


@pytest.mark.parametrize("name", list(REAL))
def test_real_images(data_dir, name):
    period, n, pixel_size, ids = REAL[name]
    markers = detect(_real(data_dir, name), period=period)
    assert sorted(m.id for m in markers) == ids  # every code, no false marker
    for m in markers:
        assert m.status == "ok" and m.n_modules == n
        assert m.pixel_size == pytest.approx(pixel_size, rel=0.01)


def _check_transformed(data_dir, name, quarter_turns):
    period = REAL[name][0]
    img = _real(data_dir, name)
    base = {m.id: m for m in detect(img, period=period)}
    inverted = {m.id: m for m in detect(img.max() - img, period=period)}
    for i, m in base.items():
        assert abs(float(inverted[i].pose.x) - float(m.pose.x)) < 0.02
        assert abs(float(inverted[i].pose.y) - float(m.pose.y)) < 0.02
    for k in quarter_turns:
        rotated = {m.id: m for m in detect(np.rot90(img, k), period=period)}
        for i, m in base.items():
            x, y = float(m.pose.x), float(m.pose.y)
            rows, cols = img.shape
            # np.rot90 (counter-clockwise on screen): (x, y) → (y, cols − 1 − x), shape swaps
            for _ in range(k):
                x, y = y, (cols - 1) - x
                rows, cols = cols, rows
            r = rotated[i]
            assert abs(float(r.pose.x) - x) < 0.02 and abs(float(r.pose.y) - y) < 0.02
            assert abs(_angle_diff(float(r.pose.theta), float(m.pose.theta) - k * np.pi / 2)) < 1e-4


def test_real_image_inversion_and_rotation_small(data_dir):
    _check_transformed(data_dir, "HPCodeImage_20um.png", [1, 2, 3])


@pytest.mark.slow
@pytest.mark.parametrize("name", ["Image96.png", "code31.jpg"])
def test_real_image_inversion_and_rotation_large(data_dir, name):
    _check_transformed(data_dir, name, [1, 2, 3])


# -- noisy small frames: the vectorised finder search and the ID's error probability ---------


def _noisy_frame(seed, size=384):
    """12-bit frame, read noise 650 DN, contrast 2000 DN, N = 33, 8 px period, random pose
    and ID (the noisy acceptance set)."""
    import jax
    rng = np.random.default_rng(1000 + seed)
    marker_id = int(rng.integers(0, 2**9))
    truth = Pose(size / 2 + rng.uniform(-30, 30), size / 2 + rng.uniform(-30, 30),
                 rng.uniform(-np.pi, np.pi))
    cam = Camera((size, size), pixel_size=1.0, psf_sigma=1.0, background=1000.0,
                 contrast=2000.0, read_noise=650.0, bits=12)
    img = render_image(HPCode(33, 8.0, marker_id), truth, cam, key=jax.random.key(seed))
    return np.asarray(img), truth, marker_id


def _noisy_set(seeds):
    """Counts over noisy frames: located, ok with the right ID, ok with a wrong ID."""
    located = right = wrong = 0
    for seed in seeds:
        img, truth, marker_id = _noisy_frame(seed)
        markers = detect(img, period=8.0)
        near = [m for m in markers if np.hypot(float(m.pose.x) - float(truth.x),
                                               float(m.pose.y) - float(truth.y)) < 0.5]
        located += bool(near)
        right += any(m.ok and m.id == marker_id for m in near)
        wrong += any(m.ok and m.id != marker_id for m in markers)
    return located, right, wrong


def test_noisy_small_frames(monkeypatch):
    """Every code located with no labelling search (the ring-model scan finds it), ok with
    the right ID; the ID's error probability reported. The found code's own finders make no
    two-finder hypotheses (each would cost an estimate, and a compilation per N)."""
    from hpjax.estimate._finder_scan import Pyramid, scan_finders
    from hpjax.estimate._finders import group_triples
    img, truth, marker_id = _noisy_frame(0)
    (code,) = group_triples(scan_finders(Pyramid.of(img)))
    assert code.n_modules == 33 and abs(code.module - 4.0) < 0.2
    assert abs(code.x - float(truth.x)) < 1.0 and abs(code.y - float(truth.y)) < 1.0
    assert abs(_angle_diff(code.theta, float(truth.theta))) < 0.03
    paired = []
    pair_codes = _detect.pair_codes
    monkeypatch.setattr(_detect, "pair_codes", lambda fs, **kw: paired.extend(fs)
                        or pair_codes(fs, **kw))
    (m,) = detect(img, period=8.0)
    assert not np.any(_detect._within_code(m, [f.x for f in paired], [f.y for f in paired]))
    assert np.all(_detect._within_code(m, [f.x for f in code.finders],
                                       [f.y for f in code.finders]))
    assert m.ok and m.id == marker_id and 0 <= m.quality["id_error_probability"] < 1e-2
    assert 100 < m.quality["module_noise"] < 250  # ≈ 650 DN / 4 px over a 4 px module
    assert _noisy_set(range(1, 7)) == (6, 6, 0)


@pytest.mark.slow  # 1000 renders and detections
def test_noisy_small_frames_acceptance():
    """1000 noisy frames: every code located, ≥ 98 % ok with the right ID, no wrong ID ok
    (measured: 1000 located, 994 ok with the right ID, 6 id-uncertain with the right ID and
    error probabilities 0.011–0.091, none wrong)."""
    n = 1000
    located, right, wrong = _noisy_set(range(n))
    assert located == n and right >= 0.98 * n and wrong == 0


def test_an_unreadable_id_bit_gives_id_uncertain():
    """An ID bit painted midway between a dot and a gap: the pose is measured, the status is
    id-uncertain with an error probability near ½; the clean code reads ok."""
    code = HPCode(33, 8.0, marker_id=0)
    truth = Pose(256.3, 250.8, 0.0)
    cam = dict(background=1000.0, contrast=2000.0, read_noise=100.0, bits=12)
    import jax
    img = np.array(render_image(code, truth, Camera((512, 512), pixel_size=1.0,
                                                    psf_sigma=1.0, **cam),
                                key=jax.random.key(1)))
    (m,) = detect(img, period=8.0)
    assert m.ok and m.id == 0 and m.quality["id_error_probability"] < 1e-6
    col = 33 - 9  # bit 0, in row 0: a dot (ID 0); module centre in image px (θ = 0)
    cx, cy = 256.3 + (col - 16) * 4.0, 250.8 - 16 * 4.0
    from hpjax.estimate._decode import module_levels
    lv = module_levels(img, 33, 256.3, 250.8, 0.0, 4.0, extent=1.0)
    dot, gap = lv[0, col], lv[0, col - 1]  # the module's level → midway: scale the dot
    r0, c0 = int(round(cy - 3)), int(round(cx - 3))  # the module and its blur
    img[r0 : r0 + 6, c0 : c0 + 6] = 1000.0 + (img[r0 : r0 + 6, c0 : c0 + 6] - 1000.0) * (
        (0.5 * (dot + gap) - 1000.0) / (dot - 1000.0))
    (m,) = detect(img, period=8.0)
    assert m.status == "id-uncertain" and m.quality["id_error_probability"] > 0.05
    assert abs(float(m.pose.x) - 256.3) < 0.05 and abs(float(m.pose.y) - 250.8) < 0.05


@pytest.mark.parametrize("defect", ["dead", "hot", "nan"])
def test_pixel_defects_keep_the_code(defect):
    """0.3 % dead (0) or hot (4095 DN) pixels, or 1 % NaN pixels, over a noise-free 512²
    frame: the code measured within 2e-3 px (measured ≈ 5e-4 px)."""
    truth = Pose(256.3, 250.8, 0.35)
    img = _scene(HPCode(33, 8.0, 5), truth, background=1000.0, contrast=2000.0)
    rng = np.random.default_rng(0)
    fraction, value = {"dead": (0.003, 0.0), "hot": (0.003, 4095.0), "nan": (0.01, np.nan)}[defect]
    img.ravel()[rng.choice(img.size, int(fraction * img.size), replace=False)] = value
    (m,) = detect(img, period=8.0)
    assert m.ok and m.id == 5
    assert abs(float(m.pose.x) - 256.3) < 2e-3 and abs(float(m.pose.y) - 250.8) < 2e-3


def test_repair_pixels_leaves_a_clean_image_alone():
    img = _scene(HPCode(33, 8.0, 5), Pose(256.3, 250.8, 0.35), background=1000.0,
                 contrast=2000.0)
    assert _detect.repair_pixels(img) is img
    bad = img.copy()
    bad[100, 200] = 0.0
    bad[300:303, 300:303] = np.nan
    fixed = _detect.repair_pixels(bad, ~np.isfinite(bad))
    assert np.isfinite(fixed).all()
    assert abs(fixed[100, 200] - img[100, 200]) < 0.1 * np.ptp(img)
    mask = np.ones(img.shape, bool)
    mask[100, 200] = False
    mask[300:303, 300:303] = False
    assert np.array_equal(fixed[mask], img[mask])


def test_impulses_are_those_of_the_neighbour_extrema():
    """detect's impulse test (pixels beyond their 8 neighbours' range by a step, and off the
    quadratic through them by a step) equals the one from scipy's ring-footprint minimum and
    maximum filters and a correlation (mode "nearest"), edges, single rows and columns, and a
    pixel exactly one step below its neighbours included."""
    from scipy import ndimage

    ring = np.ones((3, 3), bool)
    ring[1, 1] = False
    quadratic = np.array([[-0.25, 0.5, -0.25], [0.5, 0.0, 0.5], [-0.25, 0.5, -0.25]])
    rng = np.random.default_rng(3)
    cases = [np.full((5, 5), 100.0)]
    cases[0][2, 2] = 90.0
    for shape in [(1, 1), (1, 9), (7, 1), (2, 3), (31, 24)]:
        img = np.rint(rng.normal(size=shape) * 50 + 2000)
        img.ravel()[rng.integers(0, img.size, 3)] = [0.0, 4095.0, 1000.0]
        cases.append(img)
    for img in cases:
        for step in (2.0, 10.0, 300.0):
            want = ((img < ndimage.minimum_filter(img, footprint=ring, mode="nearest") - step)
                    | (img > ndimage.maximum_filter(img, footprint=ring, mode="nearest") + step))
            want &= np.abs(img - ndimage.correlate(img, quadratic, mode="nearest")) > step
            np.testing.assert_array_equal(_detect._impulses(img, step), want)


@pytest.mark.parametrize("period", [4.0, 5.0])
def test_blurred_small_dots_are_no_impulses(period):
    """Dots of 2 and 2.5 px (σ_PSF 1 px) stand above their 8 neighbours by ≈ 0.45 of the
    image's 1–99 % range, more than the repair's step: none is taken for a hot pixel (each
    repaired one moved the pose by ≈ 1e-3 px), while a dead pixel among them still is."""
    img = _scene(HPCode(33, period, 5), Pose(128.3, 127.6, 0.7), shape=(256, 256))
    assert _detect.repair_pixels(img) is img
    bad = img.copy()
    row, col = np.unravel_index(np.argmax(img), img.shape)  # on a dot's peak
    bad[row, col] = 0.0
    fixed = _detect.repair_pixels(bad)
    assert abs(fixed[row, col] - img[row, col]) < 0.2 * np.ptp(img)
