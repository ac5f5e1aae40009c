"""detect() on stress images (tests/stress.py): every code found, no false marker."""

import numpy as np
import pytest
import stress


def _check(kind, seed, quarter_turns):
    from hpjax import detect
    img, truths = stress.stress_frame(kind, seed, quarter_turns=quarter_turns)
    markers = detect(img, period=stress.PERIOD)
    assert len(markers) == len(truths), (kind, seed, quarter_turns, markers)  # no false marker
    for t in truths:
        (m,) = [m for m in markers if np.hypot(float(m.pose.x) - float(t.pose.x),
                                               float(m.pose.y) - float(t.pose.y)) < 0.5]
        assert t.margin >= 0.5
        # fully inside with ≥ 0.5 module of margin: measured, ID read
        assert m.status == "ok" and m.id == t.marker_id, (kind, seed, quarter_turns, m.status)
        assert m.n_modules == stress.N
        # pose within 0.1 px (measured ≤ 0.04 px; scratches and ramps bias the estimator most)
        assert abs(float(m.pose.x) - float(t.pose.x)) < 0.1
        assert abs(float(m.pose.y) - float(t.pose.y)) < 0.1


# the border and plain-QR cases are in tests/test_detect.py too; here by default: one frame
@pytest.mark.parametrize("kind, quarter_turns", [
    ("occluded-finder", 1),
    pytest.param("border", 3, marks=pytest.mark.slow),
    pytest.param("qr-decoy", 0, marks=pytest.mark.slow)])
def test_stress_quick(kind, quarter_turns):
    """One frame of the hardest classes: a finder occluded (two finders and the lattice), a
    code half a module from the border, a plain QR code (no marker)."""
    _check(kind, 0, quarter_turns)


def test_two_finders_found_before_the_smoothing_retries_are_paired():
    """A noisy frame whose third finder two scratches cross: the smoothed retries find no
    triple, and the two finders of the first search (not of the last retry) still give the
    code with its lattice."""
    _check("scratches", 1, 0)


@pytest.mark.slow
@pytest.mark.parametrize("kind", stress.CLASSES)
def test_stress_all_classes(kind):
    """Every defect class, three frames each in all four quarter turns."""
    for seed in range(3):
        for k in range(4):
            _check(kind, seed, k)


def test_stress_truth_follows_the_quarter_turns():
    """The generator's turned truth: the turned frame's code sits where its truth says (the
    dot-coloured level there, a removed-dot-free centre module of an N = 33 code)."""
    img0, (t0,) = stress.stress_frame("clean", 5)
    for k in range(1, 4):
        img, (t,) = stress.stress_frame("clean", 5, quarter_turns=k)
        assert np.array_equal(img, np.rot90(img0, k))
        r, c = int(round(float(t.pose.y))), int(round(float(t.pose.x)))
        r0, c0 = int(round(float(t0.pose.y))), int(round(float(t0.pose.x)))
        assert img[r, c] == pytest.approx(img0[r0, c0], abs=1.0)
        assert stress._margin(float(t.pose.x), float(t.pose.y), float(t.pose.theta),
                              img.shape) == pytest.approx(t0.margin)
