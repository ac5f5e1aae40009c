"""Acceptance sweeps of the measurement accuracy (slow: `pytest -m slow`), plus small default
versions that catch regressions.

Ideal images: hpjax renderer, 512×512, snapshot 256, float64, no noise, σ_PSF = 1 px, poses within
±80 px of the centre, θ uniform. Noisy images: 12-bit, read noise σ = 650 DN, contrast 2000 DN.
"""

import jax
import numpy as np
import pytest

from hpjax import Camera, HPCode, Pose, crlb, detect, refine, render_image


def _poses(n, seed):
    rng = np.random.default_rng(seed)
    return [Pose(256 + rng.uniform(-80, 80), 256 + rng.uniform(-80, 80),
                 rng.uniform(-np.pi, np.pi)) for _ in range(n)]


def _err(m, t):
    return (float(m.pose.x) - float(t.x), float(m.pose.y) - float(t.y),
            float(np.angle(np.exp(1j * (float(m.pose.theta) - float(t.theta))))))


def _ideal_sweep(n_modules, period, n, seed=0, marker_id=0, n_refine=0):
    code = HPCode(n_modules, period, marker_id)
    cam = Camera((512, 512), pixel_size=1.0, psf_sigma=1.0)
    errs, sizes, refined_sizes, found = [], [], [], 0
    for i, t in enumerate(_poses(n, seed)):
        img = np.asarray(render_image(code, t, cam))
        markers = [m for m in detect(img, period=period, snapshot=256) if m.status == "ok"]
        if len(markers) == 1 and markers[0].id == marker_id:
            found += 1
            errs.append(_err(markers[0], t))
            sizes.append(markers[0].pixel_size - 1.0)
            if i < n_refine:
                refined_sizes.append(refine(img, markers, cam)[0].pixel_size - 1.0)
    return found, np.array(errs), np.array(sizes), np.array(refined_sizes)


@pytest.mark.slow
@pytest.mark.parametrize("n_modules, period", [(33, 8.0), (37, 8.0), (33, 12.0), (33, 5.0)])
def test_ideal_images_200_poses(n_modules, period):
    found, e, sizes, refined = _ideal_sweep(n_modules, period, 200, marker_id=5, n_refine=10)
    assert found == 200
    assert np.all(e[:, :2].std(0) <= 1e-4) and np.abs(e[:, :2]).max() <= 3e-4
    assert e[:, 2].std() <= 5e-6
    assert np.abs(sizes).max() <= 2e-4
    assert np.abs(refined).max() <= 1e-5


def test_ideal_images_few_poses():
    found, e, sizes, _ = _ideal_sweep(33, 8.0, 4, seed=1, marker_id=300)
    assert found == 4
    assert np.abs(e[:, :2]).max() <= 1e-5 and np.abs(e[:, 2]).max() <= 1e-6
    assert np.abs(sizes).max() <= 1e-4


def _noisy_sweep(n, seed, with_refine):
    """Std of the detect (and refine) errors over the CRLB, the count of images whose code was
    measured (a marker within 1 px of the truth, its pose measured: ok or id-uncertain) and the
    count of those with a wrong ID reported ok (at σ = 650 DN and 4 px modules an ID bit has
    an SNR of only ≈ 4: such IDs are id-uncertain). The bound is the mean over the first 6
    measured poses (it varies by ≈ 1e-4 with the pose: the code is well inside the frame)."""
    code = HPCode(33, 8.0, 5)
    cam = Camera((512, 512), pixel_size=1.0, psf_sigma=1.0, background=1000.0,
                 contrast=2000.0, read_noise=650.0, bits=12)
    errs, errs_refined, measured, wrong_id = [], [], [], 0
    for i, t in enumerate(_poses(n, seed)):
        img = np.asarray(render_image(code, t, cam, key=jax.random.key(seed * 10000 + i)))
        near = [m for m in detect(img, period=8.0) if m.status in ("ok", "id-uncertain")
                and np.hypot(float(m.pose.x) - float(t.x), float(m.pose.y) - float(t.y)) < 1.0]
        if len(near) != 1:
            continue
        wrong_id += near[0].ok and near[0].id != 5  # an ID reported ok yet wrong
        errs.append(_err(near[0], t))
        measured.append(t)
        if with_refine:
            errs_refined.append(_err(refine(img, near, cam)[0], t))
    first = measured[:6]
    batch = Pose(*(np.array([float(getattr(t, f)) for t in first]) for f in ("x", "y", "theta")))
    bound = np.asarray(crlb(code, batch, cam).std[:, :3]).mean(axis=0)
    ratio = np.array(errs).std(0) / bound
    ratio_refined = np.array(errs_refined).std(0) / bound if with_refine else None
    return ratio, ratio_refined, len(errs), wrong_id


@pytest.mark.slow
def test_noisy_images_against_the_crlb():
    """detect ≤ 1.4× the CRLB in x, y and ≤ 1.8× in θ; refine ≤ 1.1× (200 images)."""
    ratio, ratio_refined, found, wrong_id = _noisy_sweep(200, seed=1, with_refine=True)
    assert found >= 196 and wrong_id <= 3, (found, wrong_id)  # measured 200 and 0
    assert np.all(ratio[:2] <= 1.4) and ratio[2] <= 1.8, ratio
    assert np.all(ratio_refined <= 1.1), ratio_refined


def test_noisy_images_against_the_crlb_small():
    """24 images: the std estimates are good to ≈ 15 %, so the bar is loose (regressions)."""
    ratio, _, found, wrong_id = _noisy_sweep(24, seed=2, with_refine=False)
    assert found == 24 and wrong_id == 0
    assert np.all(ratio[:2] <= 1.8) and ratio[2] <= 2.4, ratio
