"""Benchmark: render a batch of noisy 12-bit images, against a batched FFT of the same size.

``python bench/render.py`` renders a batch of 64 images of 512×512 px of ``HPCode(33, 8.0)`` at
pixel size 1 (σ_PSF = 1 px, shot and read noise, 12-bit quantisation) with one compiled call of
``hpjax.render_image`` on a batched pose, and times a batched 2-D complex FFT of the same shape
in the
same run, in float32 and float64. It prints images per second and the ratio of the two times
(render / FFT), which carries over between machines better than the raw times. No thresholds.

Both functions are jit-compiled ahead of time (``lower().compile()``) so that no timed call
compiles; the FFT is also warmed up by one call, and each figure is the best of several calls.
A render call is long on a CPU (tens of seconds for the full batch), so the render repeats stop
early once ``--budget`` seconds are spent on one dtype (at least one timed call each), which
keeps the whole run under about three minutes on two cores.
"""

from __future__ import annotations

import argparse
import time

import jax

jax.config.update("jax_enable_x64", True)  # a script may: float64 is measured as well

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import hpjax  # noqa: E402


def _best(fn, args_for, repeats: int, budget: float):
    """Best wall time (s) over up to ``repeats`` calls (stopping once ``budget`` s are spent),
    the number of calls, and the last output."""
    times = []
    start = time.perf_counter()
    for i in range(repeats):
        args = args_for(i)
        t = time.perf_counter()
        out = jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t)
        if time.perf_counter() - start > budget:
            break
    return min(times), len(times), out


def bench(dtype, batch: int, size: int, repeats: int, budget: float) -> dict:
    dt = jnp.dtype(dtype)
    f = lambda v: jnp.asarray(v, dt)
    code = hpjax.HPCode(33, period=8.0)
    camera = hpjax.Camera((size, size), pixel_size=f(1.0), psf_sigma=f(1.0), background=f(100.0),
                          contrast=f(1000.0), gain=f(2.0), read_noise=f(5.0), bits=12)
    rng = np.random.default_rng(0)
    centre = (size - 1) / 2
    poses = hpjax.Pose(f(centre + rng.uniform(-5, 5, batch)), f(centre + rng.uniform(-5, 5, batch)),
                       f(rng.uniform(-np.pi, np.pi, batch)))
    keys = [jax.random.key(i) for i in range(repeats)]

    t = time.perf_counter()
    render = jax.jit(lambda p, k: hpjax.render_image(code, p, camera, k))
    render = render.lower(poses, keys[0]).compile()
    compile_render = time.perf_counter() - t
    t_render, n_render, images = _best(render, lambda i: (poses, keys[i]), repeats, budget)
    images = np.asarray(images)
    assert images.shape == (batch, size, size) and images.dtype == dt
    assert np.array_equal(images, np.round(images)) and images.max() <= 4095

    cdt = jnp.complex64 if dt == jnp.float32 else jnp.complex128
    z = jax.random.normal(jax.random.key(1), (batch, size, size), dt).astype(cdt)
    fft = jax.jit(lambda a: jnp.fft.fft2(a)).lower(z).compile()
    jax.block_until_ready(fft(z))  # warm-up
    t_fft, n_fft, _ = _best(fft, lambda i: (z,), max(repeats, 5), budget)
    return {"dtype": dt.name, "render": t_render, "n_render": n_render, "fft": t_fft,
            "n_fft": n_fft, "compile": compile_render, "batch": batch}


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch", type=int, default=64)
    parser.add_argument("--size", type=int, default=512)
    parser.add_argument("--repeats", type=int, default=3, help="timed calls at most (best kept)")
    parser.add_argument("--budget", type=float, default=30.0,
                        help="seconds of render repeats per dtype before stopping early")
    parser.add_argument("--dtypes", default="float32,float64")
    args = parser.parse_args(argv)
    print(f"hpjax {hpjax.__version__}, jax {jax.__version__}, devices {jax.devices()}")
    print(f"batch of {args.batch} × {args.size}×{args.size} px, HPCode(33, 8.0), pixel size 1, "
          "σ 1 px, shot + read noise, 12 bits; vs a batched complex FFT of the same shape")
    print(f"{'dtype':8} {'render s':>9} {'images/s':>9} {'fft s':>9} {'render/fft':>11} "
          f"{'compile s':>10} {'repeats':>8}")
    for name in args.dtypes.split(","):
        r = bench(name.strip(), args.batch, args.size, args.repeats, args.budget)
        print(f"{r['dtype']:8} {r['render']:9.3f} {r['batch'] / r['render']:9.2f} "
              f"{r['fft']:9.4f} {r['render'] / r['fft']:11.1f} {r['compile']:10.2f} "
              f"{r['n_render']:>4}/{r['n_fft']}", flush=True)


if __name__ == "__main__":
    main()
