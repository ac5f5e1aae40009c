"""Benchmark: ``hpjax.detect`` on a full camera frame with two codes, against one 2-D FFT.

``python bench/detect.py`` builds a 2456×2054 px 12-bit image (the size of the real
``Image96.png``) holding two ``HPCode(33, 15.0)`` codes (IDs 0 and 1) at pixel size 1 µm/px
(15 px period, σ_PSF = 1.2 px), rotated by about −87° as in that image: each code is rendered in
float32 on a 600×600 crop and pasted into a flat background, then shot + read noise (gain
2 e⁻/DN, 8 DN) and 12-bit rounding are applied to the whole frame with numpy. It times the
first ``detect`` call (which compiles the fine estimator) apart from the steady-state calls
(best of ``--repeats``), and one 512×512 complex FFT (complex128: detect measures in float64
when x64 is on, as here) in the same run, and prints the ratios detect / FFT, with a breakdown
of the steady-state call into the coarse finder search, snapshot extraction, the fine estimator
(``hpjax.estimate_phase``) and ID decoding (each timed alone, best of ``--repeats``), and the
whole call with the estimator replaced by its cached result ("detect outside estimate": the
part that does not depend on ``hpjax.estimate_phase``). It then times, as ratios to the same
FFT, the same frame noise-free (12-bit rounding only), with Gaussian read noise of σ = 650 DN
added (instead of the camera noise), and a 384×384 px 12-bit frame of one ``HPCode(33, 8.0)``
(background 1000 DN, contrast 2000 DN, σ_PSF = 1 px, read noise 650 DN: a noisy small frame,
the labelling search's worst case). No thresholds.
"""

from __future__ import annotations

import argparse
import time

import jax

jax.config.update("jax_enable_x64", True)  # a script may: detect then works in float64

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from _timing import fft_seconds, timed  # noqa: E402

import hpjax  # noqa: E402

SHAPE = (2054, 2456)  # rows, cols
CROP = 600
PERIOD = 15.0
TRUTH = ((820.37, 1012.81, -1.5184), (1650.62, 1040.19, -1.5443))  # x, y (px), θ (rad)
IDS = (0, 1)
BACKGROUND, CONTRAST, GAIN, READ_NOISE, FULL_SCALE = 300.0, 1500.0, 2.0, 8.0, 4095


def build_image(seed: int = 0, noise: bool = True):
    """The frame (float64; with ``noise``, shot + read noise and 12-bit rounding) and the
    render time (s)."""
    f = lambda v: jnp.asarray(v, jnp.float32)
    camera = hpjax.Camera((CROP, CROP), pixel_size=f(1.0), psf_sigma=f(1.2),
                          background=f(0.0), contrast=f(CONTRAST))
    clean = np.full(SHAPE, BACKGROUND)
    t = time.perf_counter()
    for (x, y, th), marker_id in zip(TRUTH, IDS, strict=True):
        ox, oy = round(x) - CROP // 2, round(y) - CROP // 2
        local = hpjax.Pose(f(x - ox), f(y - oy), f(th))
        crop = np.asarray(hpjax.render_image(hpjax.HPCode(33, PERIOD, marker_id), local, camera))
        clean[oy : oy + CROP, ox : ox + CROP] += crop
    t_render = time.perf_counter() - t
    if not noise:
        return clean, t_render
    rng = np.random.default_rng(seed)
    noisy = clean + rng.standard_normal(SHAPE) * np.sqrt(READ_NOISE**2 + clean / GAIN)
    return np.clip(np.rint(noisy), 0, FULL_SCALE), t_render


def build_small_noisy(seed: int = 0):
    """The 384² noisy frame (12-bit values) and its truth (x, y, θ, ID)."""
    camera = hpjax.Camera((384, 384), pixel_size=1.0, psf_sigma=1.0, background=1000.0,
                          contrast=2000.0, read_noise=650.0, bits=12)
    x, y, th, marker_id = 190.3, 185.7, 0.4, 77
    img = hpjax.render_image(hpjax.HPCode(33, 8.0, marker_id), hpjax.Pose(x, y, th), camera,
                             key=jax.random.key(seed))
    return np.asarray(img), (x, y, th, marker_id)


def noise_cases(t_fft: float, repeats: int) -> None:
    """Steady-state detect / FFT on the noisy frames (best of ``repeats``), and their markers."""
    clean, _ = build_image(seed=0, noise=False)
    rng = np.random.default_rng(1)
    read = np.clip(np.rint(clean + rng.normal(0.0, 650.0, SHAPE)), 0, FULL_SCALE)
    small, truth = build_small_noisy()
    cases = {"frame, noise-free": (np.rint(clean), PERIOD, dict(zip(IDS, TRUTH, strict=True))),
             "frame, read noise 650 DN": (read, PERIOD, dict(zip(IDS, TRUTH, strict=True))),
             "384² frame, read noise 650": (small, 8.0, {truth[3]: truth[:3]})}
    print(f"{'noisy frame':30} {'ms':>8} {'/fft':>8}  markers")
    for name, (image, period, want) in cases.items():
        detect = lambda img, period=period: hpjax.detect(img, period=period)
        markers = detect(image)
        t = min(timed(detect, image)[0] for _ in range(max(1, repeats)))
        found = []
        for m in markers:
            line = f"{m.id} {m.status}"
            if m.id in want:
                line += f" ({float(m.pose.x) - want[m.id][0]:+.3f}, " \
                        f"{float(m.pose.y) - want[m.id][1]:+.3f} px)"
            found.append(line)
        print(f"  {name:28} {t * 1e3:8.2f} {t / t_fft:8.1f}  {'; '.join(found)}")


def breakdown(image, repeats: int) -> dict[str, float]:
    """Best times (s) of the stages of one steady-state ``detect`` call, each run alone."""
    from hpjax.estimate import _detect as d

    def best(fn):
        fn()
        return min(timed(fn)[0] for _ in range(max(1, repeats)))

    def coarse():  # as detect does it: the reduced searches in turn, then the full one
        for f in d.REDUCTIONS:
            for average in (False, True):
                if min(image.shape) // f >= d.MIN_REDUCED_SIDE:
                    codes = d.coarse_codes_reduced(image, f, average=average)[0]
                    if codes:
                        return codes
        return d.group_triples(d.find_finders(image))

    codes = [c for c in coarse() if d._inside(image.shape, c)]
    config = d.EstimatorConfig()
    results = d._measure(image, codes, None, config)
    size = results[0]["snapshot"]
    t_coarse = best(coarse)
    t_snap = best(lambda: [d.extract_snapshot(image, c.x, c.y, size) for c in codes])
    t_measure = best(lambda: d._measure(image, codes, None, config))
    t_decode = best(lambda: [d.read_id(image, c.n_modules, r["x"], r["y"], r["theta"],
                                       r["pixel_period"] / 2, c.polarity)
                             for c, r in zip(codes, results, strict=True)])
    # the whole detect call with the estimator replaced by its (cached) result: everything
    # that lies outside hpjax.estimate_phase
    real, cache = d.estimate_phase, []
    d.estimate_phase = (lambda *a, **k: cache[0] if cache
                        else cache.append(real(*a, **k)) or cache[0])
    try:
        t_outside = best(lambda: hpjax.detect(image, period=PERIOD))
    finally:
        d.estimate_phase = real
    return {"coarse finder search": t_coarse, "snapshot extraction": t_snap,
            "fine estimate": t_measure - t_snap, "ID decoding": t_decode,
            "detect outside estimate": t_outside}


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=10, help="steady-state calls (best kept)")
    args = parser.parse_args(argv)
    print(f"hpjax {hpjax.__version__}, jax {jax.__version__}, devices {jax.devices()}")
    image, t_render = build_image()
    print(f"{SHAPE[1]}×{SHAPE[0]} px 12-bit frame, 2 × HPCode(33, {PERIOD:g}) (IDs 0, 1), "
          f"pixel size 1, σ 1.2 px, shot + read noise; crops rendered in {t_render:.1f} s")

    detect = lambda img: hpjax.detect(img, period=PERIOD)
    t_first, markers = timed(detect, image)
    steady = [timed(detect, image)[0] for _ in range(max(1, args.repeats))]
    t_steady = min(steady)

    t_fft = fft_seconds(512, jnp.float64)
    parts = breakdown(image, args.repeats)
    t_fft = min(t_fft, fft_seconds(512, jnp.float64))  # again: shared machines are noisy

    print(f"{'call':12} {'detect s':>9} {'fft512 ms':>10} {'detect/fft':>11}")
    print(f"{'first':12} {t_first:9.3f} {t_fft * 1e3:10.3f} {t_first / t_fft:11.0f}")
    print(f"{'steady':12} {t_steady:9.3f} {t_fft * 1e3:10.3f} {t_steady / t_fft:11.0f}"
          f"   (best of {len(steady)}: {', '.join(f'{s:.2f}' for s in steady)} s)")
    print(f"{'stage (alone)':27} {'ms':>8} {'/fft':>11}")
    for name, t in parts.items():
        print(f"  {name:25} {t * 1e3:8.2f} {t / t_fft:11.1f}")
    truth = dict(zip(IDS, TRUTH, strict=True))
    for m in markers:
        line = f"  marker id {m.id} {m.status}: x {float(m.pose.x):.4f}, y {float(m.pose.y):.4f}"
        if m.id in truth and m.ok:
            tx, ty, _ = truth[m.id]
            line += (f"  (error {float(m.pose.x) - tx:+.1e}, {float(m.pose.y) - ty:+.1e} px; "
                     f"snapshot {int(m.quality['snapshot'])})")
        print(line)
    if sorted(m.id for m in markers if m.ok) != sorted(IDS):
        print("  warning: not every code was measured")
    noise_cases(t_fft, args.repeats)


if __name__ == "__main__":
    main()
