"""Benchmark: the fine phase estimator on a batch of snapshots, against one 2-D FFT.

``python bench/estimate.py`` times ``hpjax.estimate_phase`` (jit-compiled ahead of time) on a batch
of 64 snapshots of ``HPCode(33, 8.0)`` at S = 256 and S = 512 px, in float32 and float64, and
one 2-D complex FFT of a single S×S array (complex64 / complex128) in the same run. It prints
snapshots per second and the ratios *time per snapshot / one FFT* ("snap/fft", the FFT of one
array alone, in cache) and *time per snapshot / one FFT inside a batch* ("snap/bfft": per array
of a jit-compiled FFT of the whole (64, S, S) stack, which does not fit in cache — the FFT of a
snapshot as it costs in the estimator's setting), the spectral window W (bins) the
estimator inverse-transforms around each peak and its number of symmetric passes ("sym";
``--symmetric-passes auto,2`` times the automatic choice and two passes in one run). Ratios
carry over between machines better than the raw times. No thresholds.

The snapshots are rendered once (4 noise-free 512×512 poses, pixel size 1, σ_PSF = 1 px; the
S = 256 ones are their central crops), then tiled to the batch with independent shot + read
noise (gain 2 e⁻/DN, 8 DN, 12-bit rounding) drawn with numpy; the rough poses are the truth
perturbed by 0.1 px, 0.01 rad and 2 % of the period, as from a coarse detection.

Both functions are compiled ahead of time (``lower().compile()``), so no timed call compiles.
The FFT is warmed up by one call and its figure is the best of many calls (at least 5, for
1 s). The estimator's figure is the best of up to ``--repeats`` calls, stopping early when
the next call would overrun ``--budget`` (seconds per configuration); its first call is timed
too and printed ("first s"): being compiled ahead of time it compiles nothing, and it takes
as long as the later calls (measured), so it serves as the warm-up. The estimator is
wrapped in ``jax.jit`` like a user's script, so its periods are traced and the windows are
sized beforehand (``with_band_window``). A slow configuration gets fewer calls, and
``--time-limit`` (default 170 s for the whole run) lowers the batch of a configuration,
to a power of two, when its predicted call would overrun its share of the limit (the table
shows the batch used; the per-snapshot figures hardly depend on it).
"""

from __future__ import annotations

import argparse
import time

import jax

jax.config.update("jax_enable_x64", True)  # a script may: float64 is measured as well

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from _timing import batched_fft_seconds, fft_seconds, timed  # noqa: E402

import hpjax  # noqa: E402
from hpjax.estimate import with_band_window  # noqa: E402

N_POSES = 4
RENDER_SIZE = 512
CAMERA = dict(pixel_size=1.0, psf_sigma=1.0, background=600.0, contrast=2000.0)
GAIN, READ_NOISE, FULL_SCALE = 2.0, 8.0, 4095


def render_snapshots(seed: int = 0):
    """``N_POSES`` noise-free 512×512 float64 images and their true poses (x, y, θ)."""
    rng = np.random.default_rng(seed)
    centre = (RENDER_SIZE - 1) / 2
    truth = np.stack([centre + rng.uniform(-3, 3, N_POSES), centre + rng.uniform(-3, 3, N_POSES),
                      rng.uniform(-np.pi, np.pi, N_POSES)], axis=-1)
    camera = hpjax.Camera((RENDER_SIZE, RENDER_SIZE), **CAMERA)
    poses = hpjax.Pose(*(jnp.asarray(truth[:, k]) for k in range(3)))
    images = np.asarray(hpjax.render_image(hpjax.HPCode(33, 8.0), poses, camera))
    return images, truth


def make_batch(images, truth, size: int, batch: int, dtype, rng):
    """Batch of ``batch`` noisy S×S snapshots (central crops), rough poses, pixel periods."""
    off = (RENDER_SIZE - size) // 2
    crops = images[:, off : off + size, off : off + size]
    pick = np.arange(batch) % len(crops)
    clean = crops[pick]
    noisy = clean + rng.standard_normal(clean.shape) * np.sqrt(READ_NOISE**2 + clean / GAIN)
    snaps = np.clip(np.rint(noisy), 0, FULL_SCALE).astype(dtype)
    t = truth[pick].copy()
    t[:, :2] -= off
    rough = t + rng.normal(0.0, [0.1, 0.1, 0.01], t.shape)
    period = 8.0 * (1 + rng.uniform(-0.02, 0.02, batch))
    dt = jnp.dtype(dtype)
    args = (jnp.asarray(snaps), hpjax.Pose(*(jnp.asarray(rough[:, k], dt) for k in range(3))),
            jnp.asarray(period, dt))
    return args, t


def bench(images, truth, size: int, dtype: str, batch: int, repeats: int, budget: float,
          seed: int = 1, symmetric_passes: int | None = None) -> dict:
    rng = np.random.default_rng(seed)
    args, t = make_batch(images, truth, size, batch, np.dtype(dtype), rng)

    start = time.perf_counter()
    # inside a jit the rough periods are traced: size the spectral windows (and the symmetric
    # passes' window) from them here, as a user's jit must (hpjax.estimate_phase does it itself when
    # called with concrete periods)
    periods = np.asarray(args[2])
    config = with_band_window(hpjax.EstimatorConfig(symmetric_passes=symmetric_passes), size,
                              float(periods.min()), max_period=float(periods.max()),
                              n_modules=33)
    est = jax.jit(lambda s, r, p: hpjax.estimate_phase(s, r, p, n_modules=33, config=config))
    est = est.lower(*args).compile()
    compile_s = time.perf_counter() - start

    # compiled ahead of time, so the first call compiles nothing: it is timed like the others
    # (it doubles as the warm-up; the measured first and later calls agree within the noise)
    spent = time.perf_counter()
    times = []
    while len(times) < repeats:
        dt, out = timed(est, *args)
        times.append(dt)
        if time.perf_counter() - spent + dt > budget:
            break
    t_est = min(times)

    status = np.asarray(out.status)
    err = np.hypot(np.asarray(out.pose.x) - t[:, 0], np.asarray(out.pose.y) - t[:, 1])

    t_fft = fft_seconds(size, dtype)
    t_bfft = batched_fft_seconds(size, batch, dtype)
    return dict(size=size, dtype=dtype, batch=batch, t=t_est, n=len(times), first=times[0],
                compile=compile_s, fft=t_fft, bfft=t_bfft, window=config.band_window,
                passes=config.symmetric_passes,
                ok=int((status == 0).sum()),
                err=float(np.median(err[status == 0])) if (status == 0).any() else float("nan"))


def _fitting_batch(batch: int, per_snapshot: float | None, seconds: float) -> int:
    """``batch``, or the largest power of two below it whose call fits in ``seconds``."""
    if per_snapshot is None or per_snapshot * batch <= seconds:
        return batch
    fit = max(1, int(seconds / per_snapshot))
    return max(1, min(batch, 1 << (fit.bit_length() - 1)))


def main(argv=None) -> None:
    start = time.perf_counter()
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch", type=int, default=64)
    parser.add_argument("--sizes", default="256,512", help="snapshot sizes S (≤ 512)")
    parser.add_argument("--dtypes", default="float32,float64")
    parser.add_argument("--repeats", type=int, default=3, help="timed calls at most (best kept)")
    parser.add_argument("--budget", type=float, default=15.0,
                        help="seconds of timed estimator calls per configuration before "
                             "stopping early (at least one call)")
    parser.add_argument("--symmetric-passes", default="auto",
                        help="comma list of symmetric passes to time: 'auto' (the default, "
                             "symmetric_pass_count) or a number")
    parser.add_argument("--time-limit", type=float, default=170.0,
                        help="seconds for the whole run: a configuration whose predicted "
                             "call would overrun its share gets a smaller batch (printed); "
                             "0: no limit")
    args = parser.parse_args(argv)
    print(f"hpjax {hpjax.__version__}, jax {jax.__version__}, devices {jax.devices()}")
    print(f"estimate_phase() on a batch of {args.batch} snapshots of HPCode(33, 8.0) (pixel "
          "size 1, σ 1 px, shot + read noise, 12-bit values); vs one S×S complex FFT")
    t = time.perf_counter()
    images, truth = render_snapshots()
    print(f"rendered {N_POSES} {RENDER_SIZE}×{RENDER_SIZE} snapshots in "
          f"{time.perf_counter() - t:.1f} s")
    print(f"{'S':>4} {'dtype':8} {'batch s':>8} {'snaps/s':>8} {'fft ms':>8} {'snap/fft':>9} "
          f"{'snap/bfft':>9} {'W':>4} {'sym':>3} {'first s':>7} {'compile s':>9} {'calls':>5} "
          f"{'ok':>6} {'median err px':>13}")
    passes = [None if v.strip() == "auto" else int(v) for v in args.symmetric_passes.split(",")]
    configs = [(int(s), d.strip(), n) for s in args.sizes.split(",")
               for d in args.dtypes.split(",") for n in passes]
    measured: dict[tuple[int, str], float] = {}  # per-snapshot seconds
    reduced = False
    for k, (size, dtype, n_sym) in enumerate(configs):
        batch = args.batch
        if args.time_limit > 0:
            # predict from the same dtype at another size (∝ S²), else from another dtype
            same = [(s, v) for (s, d), v in measured.items() if d == dtype]
            other = [(s, v) for (s, d), v in measured.items() if d != dtype]
            ref = same[-1] if same else (other[-1] if other else None)
            # (×1.5 margin: on shared cores S = 512 float64 measured 3.7–6.8× S = 256)
            per = (None if ref is None
                   else 1.5 * ref[1] * (size / ref[0]) ** 2 * (1 if same else 2))
            share = (args.time_limit - (time.perf_counter() - start)) / (len(configs) - k)
            batch = _fitting_batch(args.batch, per, share - 12.0)  # compile + FFT ≈ 12 s
            reduced |= batch < args.batch
        r = bench(images, truth, size, dtype, batch, args.repeats, args.budget,
                  symmetric_passes=n_sym)
        per = r["t"] / r["batch"]
        measured[(size, dtype)] = per
        print(f"{r['size']:>4} {r['dtype']:8} {r['t']:8.2f} {1 / per:8.2f} "
              f"{r['fft'] * 1e3:8.3f} {per / r['fft']:9.1f} {per / r['bfft']:9.2f} "
              f"{r['window']:4d} {r['passes']:>3} {r['first']:7.2f} "
              f"{r['compile']:9.1f} {r['n']:>5} {r['ok']:>3}/{r['batch']:<2} "
              f"{r['err']:13.1e}", flush=True)
    if reduced:
        print(f"(a batch below {args.batch} was used to keep within --time-limit "
              f"{args.time_limit:g} s; --time-limit 0 runs every batch at {args.batch})")
    print(f"total {time.perf_counter() - start:.0f} s")


if __name__ == "__main__":
    main()
