"""The per-frame measurement layer (windows, frame checks, statuses) and Pose transforms."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hpjax import Pose
from hpjax.estimate import (
    FRAME_STATUS_NAMES,
    FrameStatus,
    code_inside,
    cut_windows,
    first_failure,
    window_origins,
)


def test_relative_and_compose_are_inverse_and_closed_form():
    rng = np.random.default_rng(0)
    a = Pose(*rng.uniform(-50, 50, 2), rng.uniform(-np.pi, np.pi))
    b = Pose(*rng.uniform(-50, 50, 2), rng.uniform(-np.pi, np.pi))
    s = 1.7
    rel = a.relative(b, s)
    c, sn = np.cos(a.theta), np.sin(a.theta)
    dx, dy = b.x - a.x, b.y - a.y
    np.testing.assert_allclose([rel.x, rel.y], [(c * dx + sn * dy) * s, (-sn * dx + c * dy) * s],
                               rtol=1e-14)
    assert -np.pi < float(rel.theta) <= np.pi
    back = a.compose(rel, s)
    np.testing.assert_allclose([back.x, back.y], [b.x, b.y], atol=1e-12)
    np.testing.assert_allclose(np.angle(np.exp(1j * (float(back.theta) - b.theta))), 0.0,
                               atol=1e-14)
    # batched poses and jit
    batch = Pose(jnp.array([1.0, 2.0]), jnp.array([0.0, 3.0]), jnp.array([0.1, -0.2]))
    out = jax.jit(lambda p: Pose(0.0, 0.0, 0.0).relative(p))(batch)
    np.testing.assert_allclose(np.asarray(out.x), [1.0, 2.0])


def test_first_failure_takes_checks_in_priority_order():
    jump = jnp.array([False, True, True, False])
    out = jnp.array([False, False, True, False])
    status = first_failure([(out, FrameStatus.out_of_frame), (jump, FrameStatus.jump)])
    names = [FRAME_STATUS_NAMES[int(k)] for k in np.asarray(status)]
    assert names == ["ok", "jump", "out-of-frame", "ok"]
    assert FRAME_STATUS_NAMES[0] == "ok" and len(set(FRAME_STATUS_NAMES.values())) == 6


@pytest.mark.parametrize("theta", [0.0, np.pi / 4])
def test_code_inside_uses_the_rotated_extent(theta):
    # N = 33 at 8 px: half side (33/2 + 1)·4 = 70 px; at 45° the extent is 70·√2 ≈ 99 px
    half = 70.0 * (abs(np.cos(theta)) + abs(np.sin(theta)))
    shape = (400, 500)
    for x, inside in ((half, True), (half - 0.01, False), (499 - half, True),
                      (499 - half + 0.01, False)):
        pose = Pose(jnp.asarray(x), jnp.asarray(200.0), jnp.asarray(theta))
        assert bool(code_inside(pose, 8.0, 33, 1.0, shape)) is inside


def test_windows_are_centred_and_clamped_inside_the_frame():
    frame = jnp.arange(20 * 30, dtype=jnp.float64).reshape(20, 30)
    ox, oy = window_origins(jnp.array([10.4, 1.0, 29.0]), jnp.array([9.6, 0.0, 19.0]), 8,
                            frame.shape)
    assert np.asarray(ox).tolist() == [6, 0, 22] and np.asarray(oy).tolist() == [6, 0, 12]
    win = cut_windows(frame, ox, oy, 8)
    assert win.shape == (3, 8, 8)
    np.testing.assert_array_equal(np.asarray(win[0]), np.asarray(frame[6:14, 6:14]))
    np.testing.assert_array_equal(np.asarray(win[2]), np.asarray(frame[12:20, 22:30]))
