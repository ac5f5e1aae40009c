"""Benchmark: peak memory of a large render → estimate sweep (hpjax.sharded_map, chunked).

``python bench/sweep_memory.py`` renders ``--n`` (default 10 000) noisy 12-bit images of
``HPCode(17, 4.0)`` (64×64 px, float64, pixel size 1, σ_PSF = 1 px, one quadrature node per
pixel, read noise 8 DN, random sub-pixel position and angle: small and cheap, as the point is
the memory) and measures each with :func:`hpjax.estimate_phase`, all inside
:func:`hpjax.sharded_map` (``--chunk`` images per ``lax.map`` step per device), so only the
poses (inputs) and the estimates (outputs) exist for the whole sweep, never the images. It
prints the peak resident memory of the process (``resource.getrusage``, ``ru_maxrss``) after a
warm-up sweep of ``--chunk`` images (imports, compilation) and after the full sweep, the
memory the images alone would take if held at once, and the time per image. No thresholds
(the aim is < 2 GB).
"""

from __future__ import annotations

import argparse
import resource
import sys
import time

import jax

jax.config.update("jax_enable_x64", True)  # a script may: the sweep runs in float64

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import hpjax  # noqa: E402

SIZE = 64
N_MODULES = 17
PERIOD = 4.0
CAMERA = dict(pixel_size=1.0, psf_sigma=1.0, background=600.0, contrast=2000.0,
              read_noise=8.0, bits=12, quadrature=1)


def peak_rss_mb() -> float:
    """Peak resident memory of this process so far (MB; ru_maxrss is kB on Linux)."""
    scale = 1.0 if sys.platform == "darwin" else 1024.0  # bytes on macOS
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * scale / 2**20


def sweep_inputs(n: int, seed: int = 0):
    """Truth and rough poses (px, rad) and noise keys for ``n`` images."""
    rng = np.random.default_rng(seed)
    c = (SIZE - 1) / 2
    truth = np.stack([c + rng.uniform(-1, 1, n), c + rng.uniform(-1, 1, n),
                      rng.uniform(-np.pi, np.pi, n)], axis=-1)
    rough = truth + rng.normal(0.0, [0.1, 0.1, 2e-3], truth.shape)
    keys = jax.random.split(jax.random.key(seed), n)
    return truth, rough, keys


def one_image(args):
    """Render one noisy image and measure it: estimated (x, y, θ) (px, rad) and status."""
    truth, rough, key = args
    code = hpjax.HPCode(N_MODULES, PERIOD)
    camera = hpjax.Camera((SIZE, SIZE), **CAMERA)
    img = hpjax.render_image(code, hpjax.Pose(*truth), camera, key=key)
    e = hpjax.estimate_phase(img, hpjax.Pose(*rough), PERIOD, n_modules=N_MODULES)
    return jnp.stack([e.pose.x, e.pose.y, e.pose.theta]), e.status


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=10_000, help="images in the sweep")
    parser.add_argument("--chunk", type=int, default=16, help="images per lax.map step")
    parser.add_argument("--devices", type=int, default=None,
                        help="devices to shard over (default 1; on a CPU, N CPU devices are "
                             "set up)")
    args = parser.parse_args(argv)
    if args.devices:
        hpjax.set_cpu_devices(args.devices)
    mesh = hpjax.device_mesh(args.devices or 1)
    print(f"hpjax {hpjax.__version__}, jax {jax.__version__}, {mesh.devices.size} device(s) "
          f"{list(mesh.devices.flat)}")
    print(f"render → estimate sweep: HPCode({N_MODULES}, {PERIOD:g}) on {SIZE}×{SIZE} px float64, "
          f"12-bit + read noise; chunk {args.chunk} images per device")
    start_rss = peak_rss_mb()
    truth, rough, keys = sweep_inputs(args.n)
    t = time.perf_counter()
    w = args.chunk * mesh.devices.size
    hpjax.sharded_map(one_image, (truth[:w], rough[:w], keys[:w]), mesh=mesh, chunk=args.chunk)
    t_warm = time.perf_counter() - t
    warm_rss = peak_rss_mb()
    t = time.perf_counter()
    est, status = hpjax.sharded_map(one_image, (truth, rough, keys), mesh=mesh,
                                    chunk=args.chunk)
    t_sweep = time.perf_counter() - t
    peak = peak_rss_mb()
    ok = status == 0
    err = np.hypot(*(est[ok, :2] - truth[ok, :2]).T)
    held = args.n * SIZE * SIZE * 8 / 2**20
    print(f"{'images':>7} {'s':>7} {'ms/image':>9} {'peak RSS MB':>12} {'ok':>11} "
          f"{'median err px':>13}")
    print(f"{w:>7} {t_warm:7.1f} {1e3 * t_warm / w:9.2f} {warm_rss:12.0f} {'':>11} {'':>13}"
          "   (warm-up: imports + compilation)")
    print(f"{args.n:>7} {t_sweep:7.1f} {1e3 * t_sweep / args.n:9.2f} {peak:12.0f} "
          f"{int(ok.sum()):>5}/{args.n:<5} {float(np.median(err)) if ok.any() else np.nan:13.1e}")
    print(f"peak memory of the {args.n}-image sweep: {peak:.0f} MB (before JAX started "
          f"{start_rss:.0f} MB; the {args.n} images alone would take {held:.0f} MB, float64)")


if __name__ == "__main__":
    main()
