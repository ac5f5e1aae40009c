"""hpjax.plot: the marker overlay and the track figure; Marker.corners against the layout."""

import math

import numpy as np
import pytest
from matplotlib.figure import Figure

import hpjax
from hpjax import Camera, HPCode, Marker, Pose, render_image


def _marker(x=60.3, y=52.7, theta=0.3, pixel_size=0.8, status="ok"):
    return Marker(id=5, pose=Pose(x, y, theta), pixel_size=pixel_size, n_modules=33,
                  polarity="bright", period=4.0, status=status)


def test_corners_follow_the_pose_convention():
    """Corner finder, right finder, free corner, bottom finder at (u, v) = (∓, ∓)·N·λ/4,
    mapped by [x, y] + R(θ)·[u, v]/s; the sides are N modules long (in px)."""
    m = _marker()
    corners = m.corners
    half = 33 * 4.0 / 4
    c, s = math.cos(0.3), math.sin(0.3)
    for (u, v), (x, y) in zip([(-half, -half), (half, -half), (half, half), (-half, half)],
                              corners, strict=True):
        assert x == pytest.approx(60.3 + (c * u - s * v) / 0.8, abs=1e-12)
        assert y == pytest.approx(52.7 + (s * u + c * v) / 0.8, abs=1e-12)
    side = 33 * (4.0 / 2) / 0.8  # px
    sides = np.linalg.norm(np.diff(m.outline, axis=0), axis=1)
    np.testing.assert_allclose(sides, side, rtol=1e-12)
    # +u (corner → right finder) points along θ
    d = corners[1] - corners[0]
    assert math.atan2(d[1], d[0]) == pytest.approx(0.3, abs=1e-12)


def test_corners_on_a_rendered_code():
    """The outline of a rendered code: inside it the image holds the code (dots and finders),
    one module outside it only substrate."""
    code = HPCode(33, 4.0, 5)
    cam = Camera((120, 120), pixel_size=1.0, psf_sigma=0.5)
    pose = Pose(60.3, 58.6, 0.2)
    image = np.asarray(render_image(code, pose, cam))
    m = Marker(id=5, pose=pose, pixel_size=1.0, n_modules=33, polarity="bright", period=4.0)
    centre = np.array([60.3, 58.6])
    for corner in m.corners:
        out = corner + (corner - centre) / np.linalg.norm(corner - centre) * 2.5  # 1.25 modules
        inside = corner - (corner - centre) / np.linalg.norm(corner - centre) * 1.5
        assert image[int(round(out[1])), int(round(out[0]))] < 0.05
        is_free = np.allclose(corner, m.corners[2])  # the free corner holds a plain dot
        if not is_free:  # the finders' outer rings cover their corners
            assert image[int(round(inside[1])), int(round(inside[0]))] > 0.5


def test_overlay_returns_a_full_resolution_figure(tmp_path):
    image = np.random.default_rng(0).integers(0, 4096, (96, 150)).astype(np.uint16)
    markers = [_marker(), _marker(x=20.0, y=30.0, status="border"),
               _marker(x=np.nan, status="weak-signal")]
    fig = hpjax.plot.overlay(image, markers, title="test")
    assert isinstance(fig, Figure)
    path = tmp_path / "o.png"
    fig.savefig(path)
    drawn = hpjax.io.read_image(path, gray=False)
    assert drawn.shape[:2] == (96, 150)
    ax = fig.axes[0]
    # the first marker's outline is drawn where Marker.outline says, in cyan; the border one
    # in orange; the non-finite one is skipped
    lines = [ln for ln in ax.lines if len(ln.get_xdata()) == 5]
    assert len(lines) == 2
    np.testing.assert_allclose(np.c_[lines[0].get_xdata(), lines[0].get_ydata()],
                               markers[0].outline)
    assert lines[0].get_color() == "cyan" and lines[1].get_color() == "orange"
    texts = [t.get_text() for t in ax.texts]
    assert any("ID 5  ok" in t and "(60.300, 52.700) px" in t for t in texts)
    assert any("border" in t for t in texts) and "test" in texts
    preview = hpjax.plot.overlay(image, markers, max_side=75)
    assert tuple(round(v * preview.dpi) for v in preview.get_size_inches()) == (75, 48)
    with pytest.raises(ValueError, match="H×W"):
        hpjax.plot.overlay(np.zeros(5), markers)


def test_track_rows_figure():
    rows = []
    for f in range(4):
        rows.append(dict(frame=f, id=1, status="ok", x=10.0 + f, y=5.0, theta=0.1, ref_id=None,
                         rel_u=None, rel_v=None, rel_theta=None))
        rows.append(dict(frame=f, id=2, status="ok" if f != 2 else "jump", x=50.0, y=6.0 - f,
                         theta=0.2, ref_id=1, rel_u=40.0 - f, rel_v=1.0, rel_theta=0.1))
    fig = hpjax.plot.track_rows(rows, title="run")
    assert isinstance(fig, Figure)
    axes = fig.axes
    assert [ax.get_ylabel() for ax in axes[3:5]] == ["rel u (µm)", "rel v (µm)"]
    dx = axes[0].lines[0]
    np.testing.assert_allclose(dx.get_ydata(), [0, 1, 2, 3])  # change from the first frame
    rel_u = axes[3].lines[0]
    np.testing.assert_allclose(rel_u.get_xdata(), [0, 1, 3])  # frame 2 not ok
    assert any(ln.get_label() == "problem frame" for ln in axes[0].lines)
