"""Scale-out over devices: hpjax.sharded_map, estimate_sharded, sizing --devices."""

import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import hpjax
from hpjax_studies import sizing

ROOT = Path(__file__).resolve().parents[1]


def _toy(args):
    x, key = args
    f = jnp.fft.fft2(x)
    return {"s": jnp.sum(jnp.abs(f) ** 2) + jax.random.normal(key, ()), "row": f[0].real}


@pytest.fixture(scope="module")
def toy_inputs():
    x = np.random.default_rng(0).standard_normal((11, 8, 8))
    return x, jax.random.split(jax.random.key(1), 11)


def test_four_devices_configured():
    assert len(jax.devices()) >= 4  # tests/conftest.py: jax_num_cpu_devices = 4


@pytest.mark.parametrize("devices", [2, 4])
def test_sharded_map_identical_to_one_device(toy_inputs, devices):
    one = hpjax.sharded_map(_toy, toy_inputs, devices=1, chunk=3)
    many = hpjax.sharded_map(_toy, toy_inputs, devices=devices, chunk=3)
    streamed = hpjax.sharded_map(_toy, toy_inputs, devices=devices, chunk=3, block=5)
    for out in (many, streamed):
        assert out["s"].shape == (11,) and out["row"].shape == (11, 8)
        for k in one:
            assert isinstance(out[k], np.ndarray)
            np.testing.assert_array_equal(out[k], one[k])
    x, keys = toy_inputs
    np.testing.assert_allclose(one["row"], np.fft.fft2(x)[:, 0].real, atol=1e-12)


def test_sharded_map_spmd(toy_inputs):
    exact = hpjax.sharded_map(_toy, toy_inputs, devices=1, chunk=3)
    two = hpjax.sharded_map(_toy, toy_inputs, devices=2, chunk=3, spmd=True)
    four = hpjax.sharded_map(_toy, toy_inputs, mesh=hpjax.device_mesh(4), chunk=3, spmd=True)
    for k in exact:
        np.testing.assert_allclose(two[k], exact[k], rtol=1e-12)
        np.testing.assert_array_equal(two[k], four[k])


def test_device_mesh_and_errors(toy_inputs):
    mesh = hpjax.device_mesh(2)
    assert mesh.axis_names == ("batch",) and mesh.devices.size == 2
    assert hpjax.device_mesh(mesh) is mesh
    assert hpjax.device_mesh(jax.devices()[1:3]).devices.size == 2
    with pytest.raises(ValueError, match="devices requested"):
        hpjax.device_mesh(len(jax.devices()) + 1)
    with pytest.raises(ValueError, match="already initialised"):
        hpjax.set_cpu_devices(len(jax.devices()) + 1)
    hpjax.set_cpu_devices(2)  # enough devices exist: nothing to do
    with pytest.raises(ValueError, match="same leading batch axis"):
        hpjax.sharded_map(_toy, (toy_inputs[0][:3], toy_inputs[1]))


def test_estimate_sharded_matches_estimate():
    code = hpjax.HPCode(33, 4.0)
    camera = hpjax.Camera((96, 96), pixel_size=1.0, psf_sigma=1.0)
    truth = hpjax.Pose(jnp.array([47.3, 48.1, 47.8]), jnp.array([48.2, 47.6, 47.9]),
                       jnp.array([0.1, -0.7, 2.5]))
    snaps = np.asarray(hpjax.render_image(code, truth, camera))
    rough = hpjax.Pose(truth.x + 0.1, truth.y - 0.1, truth.theta + 2e-3)
    ref = hpjax.estimate_phase(snaps, rough, 4.0, n_modules=33)
    one = hpjax.estimate_sharded(snaps, rough, 4.0, n_modules=33, devices=1, chunk=2)
    four = hpjax.estimate_sharded(snaps, rough, 4.0, n_modules=33, devices=2, chunk=2)
    for a, b, c in zip(jax.tree.leaves(ref), jax.tree.leaves(one), jax.tree.leaves(four),
                       strict=True):
        np.testing.assert_array_equal(b, c)
        np.testing.assert_allclose(b, np.asarray(a), rtol=1e-9, atol=1e-9)
    assert np.all(one.status == 0)
    np.testing.assert_allclose(one.pose.x, truth.x, atol=1e-3)


@pytest.mark.slow  # two sizing runs, ≈ a minute on 2 cores
def test_sizing_sharded_identical():
    """A tiny sizing config: 4 devices give exactly one device's numbers."""
    cfg = sizing.Config(periods=(5,), n_poses=6, n_crlb=1, n_refine=0, batch_size=2)
    one = sizing.run(cfg, progress=False)
    four = sizing.run(cfg, progress=False, devices=4)
    for name in ("err_perfect", "err_noisy", "ok_noisy", "crlb"):
        np.testing.assert_array_equal(getattr(four, name), getattr(one, name))
    assert sizing.table(four) == sizing.table(one)


def test_study_mesh_sets_up_cpu_devices():
    """--devices N on a CPU: N CPU devices exist when JAX starts in a fresh process."""
    code = ("from hpjax_studies._common import study_mesh; import jax; m = study_mesh(3); "
            "print(m.devices.size, len(jax.devices()))")
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True,
                         text=True, timeout=120, env={"JAX_PLATFORMS": "cpu", **_env()})
    assert out.returncode == 0, out.stderr
    assert out.stdout.split()[-2:] == ["3", "3"]


def _env():
    import os

    env = dict(os.environ)
    env.pop("XLA_FLAGS", None)
    return env


def test_cli_study_devices_too_many(capsys, tmp_path):
    """More devices than exist: exit status 2 and a one-line reason, before any computation."""
    from hpjax.cli import main

    assert main(["study", "sizing", "--quick", "--devices", "64", "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("hpjax: error:") and "64 devices" in err and "\n" not in err
