"""Benchmark: tracking throughput on camera-sized frames, against an FFT and against ``detect``.

``python bench/track.py`` builds a sequence of 2054×2456 px (rows × cols) 12-bit frames holding
two ``HPCode(33, 15.0)`` codes at pixel size 1 (15 px pixel period, σ_PSF = 1 px): each code is
rendered once in a crop, and each frame pastes the crops into a flat background at positions
that move by whole pixels (a random walk of up to ±2 px per frame and axis), then adds shot and
read noise and quantises (uint16 frames). The truth of every frame is known exactly.

It times, in the same run:

- ``Tracker.update`` in a Python loop (one compiled step per frame, the frame moved to the device
  as uint16 and converted there), as frames per second, and with ``--scan`` ``Tracker.run`` (one
  ``lax.scan`` over the stack already on the device);
- one 512×512 complex FFT (``jnp.fft.fft2``, jit-compiled, the dtype of the tracker), so that
  the cost of a frame is also printed in FFT units, which carry over between machines better
  than the raw times;
- ``hpjax.detect`` (finder search, fine estimate, ID decoding) on a few of the frames;

and prints the speed-up of tracking over detecting on every frame (the target is ≥ 2×), with
the largest tracking error against the truth. No thresholds; under three minutes on two
cores (``--scan`` adds the scan, whose compilation is long on a CPU).
"""

from __future__ import annotations

import argparse
import time

import jax

jax.config.update("jax_enable_x64", True)  # a script may: float64 is measured as well

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import hpjax  # noqa: E402
from hpjax.track import TRACK_OK, Tracker  # noqa: E402

SHAPE = (2054, 2456)  # rows, cols
PERIOD = 15.0
CROP = 320
IDS = (17, 300)
CENTRES = ((700.2, 800.7, 0.1), (1650.6, 1200.3, -0.25))  # (x, y, θ) in the first frame


def make_frames(n_frames: int, seed: int = 0):
    """uint16 frames (T, rows, cols) and the truth, a (T, 2, 3) array of (x, y, θ)."""
    cam = hpjax.Camera((CROP, CROP), pixel_size=1.0, psf_sigma=1.0)
    rng = np.random.default_rng(seed)
    crops, local = [], []
    for marker_id, (x, y, th) in zip(IDS, CENTRES, strict=True):
        fx, fy = x - np.floor(x), y - np.floor(y)
        pose = hpjax.Pose(CROP // 2 + fx, CROP // 2 + fy, th)
        crops.append(np.asarray(hpjax.render_image(hpjax.HPCode(33, PERIOD, marker_id), pose, cam)))
        local.append((CROP // 2 + fx, CROP // 2 + fy))
    steps = rng.integers(-2, 3, size=(n_frames, 2, 2))
    steps[0] = 0
    shifts = np.cumsum(steps, axis=0)  # (T, code, (dx, dy)) in whole pixels
    frames = np.empty((n_frames, *SHAPE), np.uint16)
    truth = np.empty((n_frames, 2, 3))
    for t in range(n_frames):
        cover = np.zeros(SHAPE)
        for c, (x, y, th) in enumerate(CENTRES):
            ox = int(np.floor(x)) - CROP // 2 + shifts[t, c, 0]
            oy = int(np.floor(y)) - CROP // 2 + shifts[t, c, 1]
            cover[oy : oy + CROP, ox : ox + CROP] += crops[c]
            truth[t, c] = (ox + local[c][0], oy + local[c][1], th)
        signal = 300.0 + 2000.0 * cover
        noisy = signal + np.sqrt(signal / 2.0) * rng.standard_normal(SHAPE)
        noisy += 4.0 * rng.standard_normal(SHAPE)
        frames[t] = np.clip(np.round(noisy), 0, 4095)
    return frames, truth


def _timed(fn, repeats: int):
    """Best wall time (s) over ``repeats`` calls, and the last output."""
    best, out = np.inf, None
    for _ in range(repeats):
        t = time.perf_counter()
        out = jax.block_until_ready(fn())
        best = min(best, time.perf_counter() - t)
    return best, out


def _max_error(results, truth) -> float:
    x = np.asarray(results.pose.x)
    y = np.asarray(results.pose.y)
    return float(max(np.max(np.abs(x - truth[..., 0])), np.max(np.abs(y - truth[..., 1]))))


def _stack(results):
    return jax.tree_util.tree_map(lambda *a: jnp.stack(a), *results)


def bench(dtype: str, frames, truth, markers, repeats: int, scan: bool) -> dict:
    dt = jnp.dtype(dtype)
    n = len(frames)
    tracker = Tracker(markers, SHAPE, dtype=dt)
    start = tracker.state
    t = time.perf_counter()
    jax.block_until_ready(tracker.update(frames[0]))  # compiles the step
    out = {"dtype": dt.name, "snapshot": tracker.spec.snapshot,
           "compile": time.perf_counter() - t}

    def loop():
        tracker.state = start
        return _stack([tracker.update(f) for f in frames])

    t_loop, looped = _timed(loop, repeats)
    out.update(loop=t_loop / n, error=_max_error(looped, truth),
               ok=bool(np.all(np.asarray(looped.status) == TRACK_OK)))
    cdt = jnp.complex64 if dt == jnp.float32 else jnp.complex128
    z = jax.random.normal(jax.random.key(1), (512, 512), dt).astype(cdt)
    fft = jax.jit(jnp.fft.fft2).lower(z).compile()
    jax.block_until_ready(fft(z))
    out["fft"] = _timed(lambda: fft(z), 50)[0]
    if scan:
        device_frames = jax.block_until_ready(jnp.asarray(frames))
        t = time.perf_counter()
        jax.block_until_ready(tracker.run(device_frames))  # compiles the scan
        out["compile_scan"] = time.perf_counter() - t

        def scanned():
            tracker.state = start
            return tracker.run(device_frames)

        t_scan, res = _timed(scanned, repeats)
        out.update(scan=t_scan / n,
                   scan_vs_loop=float(np.max(np.abs(np.asarray(res.pose.x)
                                                    - np.asarray(looped.pose.x)))))
        out["ok"] = out["ok"] and bool(np.all(np.asarray(res.status) == TRACK_OK))
    return out


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=6)
    parser.add_argument("--repeats", type=int, default=3,
                        help="timed passes (best kept; the first pass warms up the stacking)")
    parser.add_argument("--detect-frames", type=int, default=3,
                        help="frames timed with hpjax.detect (after the first, warm-up call)")
    parser.add_argument("--dtypes", default="float64,float32")
    parser.add_argument("--scan", action="store_true",
                        help="also time Tracker.run (lax.scan over the stack on the device); "
                             "its compilation is long on a CPU (≈ 20–40 s per dtype)")
    args = parser.parse_args(argv)
    print(f"hpjax {hpjax.__version__}, jax {jax.__version__}, devices {jax.devices()}")
    t = time.perf_counter()
    frames, truth = make_frames(args.frames)
    print(f"{args.frames} frames {SHAPE[0]}×{SHAPE[1]} px uint16, 2 × HPCode(33, {PERIOD}) at "
          f"pixel size 1, σ 1 px, shot + read noise, 12 bits (built in "
          f"{time.perf_counter() - t:.1f} s)")

    t = time.perf_counter()
    markers = hpjax.detect(frames[0], period=PERIOD)
    t_first = time.perf_counter() - t
    assert sorted(m.id for m in markers if m.ok) == sorted(IDS), markers
    n_det = max(1, min(args.detect_frames, args.frames - 1))
    t_det = _timed(lambda: [hpjax.detect(f, period=PERIOD) for f in frames[1 : 1 + n_det]], 1)[0]
    t_det /= n_det
    print(f"detect: {t_det:.2f} s/frame = {1 / t_det:.3f} frames/s (first call {t_first:.1f} s, "
          f"compilation included; mean of {n_det} frame(s))")

    print(f"{'dtype':8} {'S':>4} {'loop fps':>9} {'fft ms':>7} {'loop/fft':>9} "
          f"{'vs detect':>10} {'max err px':>11} {'compile s':>10} {'ok':>3}"
          + (f" {'scan fps':>9} {'scan/fft':>9} {'scan-loop':>10} {'scan comp':>10}"
             if args.scan else ""))
    for name in args.dtypes.split(","):
        r = bench(name.strip(), frames, truth, markers, args.repeats, args.scan)
        line = (f"{r['dtype']:8} {r['snapshot']:4d} {1 / r['loop']:9.3f} {r['fft'] * 1e3:7.2f} "
                f"{r['loop'] / r['fft']:9.0f} {t_det / r['loop']:9.1f}× {r['error']:11.2e} "
                f"{r['compile']:10.1f} {'y' if r['ok'] else 'n':>3}")
        if args.scan:
            line += (f" {1 / r['scan']:9.3f} {r['scan'] / r['fft']:9.0f} "
                     f"{r['scan_vs_loop']:10.1e} {r['compile_scan']:10.1f}")
        print(line, flush=True)
    print("loop/fft (scan/fft): time per frame in units of one 512×512 complex FFT of the same "
          "dtype; vs detect: speed-up of the Tracker.update loop over hpjax.detect on every "
          "frame (target ≥ 2×); max err: largest |x|, |y| error against the truth")


if __name__ == "__main__":
    main()
