"""Benchmark: ``hpjax.refine`` per marker, against one 256² complex FFT.

``python bench/refine.py`` renders one ``HPCode(33, 8.0)`` (ID 77, pixel size 1, σ_PSF 1 px) in a
384×384 px frame, noise-free (float) and noisy (background 1000 DN, contrast 2000 DN, 12-bit,
Gaussian read noise 650 DN: the reference noisy setting), and one ``HPCode(33, 32.0)`` in a
600×600 px frame (same levels, noisy); each marker starts from the truth perturbed as a phase
estimate would be (0.05 px, 1 mrad, 1e-3 in pixel size). It times the first ``refine`` call
(compilation included) apart from the steady state (best of ``--repeats``), a batch of four
markers in one call (four codes of a 768² frame at 8 px period, per marker), and one 256×256
complex FFT (complex128: refine fits in float64 with x64 on, as here) in the same run, and
prints the ratios refine / FFT per marker (wall time, and processor time of all threads, the
steadier measure on a shared machine), the steps (model evaluations), the pose errors, the
standard errors, and the Fisher information the fit keeps: (bound / standard error)² of x, y,
θ and the pixel size, the smallest of the four, with the bound of :func:`hpjax.crlb` on the
whole image at the fitted parameters (background, contrast and PSF σ unknown), the fit's
standard errors from the pixels it uses (for 32 px codes, the pixels near the module edges
and a sample of the rest). No thresholds.
"""

from __future__ import annotations

import argparse
import dataclasses

import jax

jax.config.update("jax_enable_x64", True)  # refine then fits in float64

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from _timing import cpu_timed, fft_cpu_seconds, fft_seconds, timed  # noqa: E402

import hpjax  # noqa: E402
from hpjax.estimate._marker import Marker  # noqa: E402

NOISY = dict(pixel_size=1.0, psf_sigma=1.0, background=1000.0, contrast=2000.0,
             read_noise=650.0, bits=12)
CLEAN = dict(pixel_size=1.0, psf_sigma=1.0, background=1000.0, contrast=2000.0)


def _case(period, shape, truths, ids, levels, seed=0):
    """(image, markers, camera) of ``HPCode(33, period)`` codes at ``truths`` (x, y, θ)."""
    camera = hpjax.Camera(shape, **levels)
    codes = [hpjax.HPCode(33, period, i) for i in ids]
    poses = [hpjax.Pose(*t) for t in truths]
    noisy = camera.read_noise > 0
    img = hpjax.render_image(codes, poses, camera,
                             key=jax.random.key(seed) if noisy else None)
    markers = [Marker(id=i, pose=hpjax.Pose(x + 0.05, y - 0.05, th + 1e-3),
                      pixel_size=1.001, n_modules=33, polarity="bright", period=period)
               for i, (x, y, th) in zip(ids, truths, strict=True)]
    return np.asarray(img), markers, camera, truths


def cases():
    small = ((190.3, 185.7, 0.4),)
    four = ((190.3, 185.7, 0.4), (575.6, 190.2, -0.3), (185.1, 580.4, 1.2), (580.8, 575.3, 2.9))
    big = ((300.4, 299.7, 0.02),)
    return {
        "N33 8px 384² clean": _case(8.0, (384, 384), small, (77,), CLEAN),
        "N33 8px 384² noisy": _case(8.0, (384, 384), small, (77,), NOISY),
        "N33 8px 768² noisy ×4": _case(8.0, (768, 768), four, (1, 2, 3, 4), NOISY, seed=1),
        "N33 32px 600² noisy": _case(32.0, (600, 600), big, (5,), NOISY, seed=2),
    }


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5, help="steady-state calls (best kept)")
    parser.add_argument("--only", default=None, help="run only the cases containing this text")
    args = parser.parse_args(argv)
    print(f"hpjax {hpjax.__version__}, jax {jax.__version__}, devices {jax.devices()}")
    t_fft = fft_seconds(256, jnp.float64)
    rows = []
    for name, (img, markers, cam, truths) in cases().items():
        if args.only and args.only not in name:
            continue
        run = lambda im, markers=markers, cam=cam: hpjax.refine(im, markers, cam)
        t_first, out = timed(run, img)
        t = min(timed(run, img)[0] for _ in range(max(1, args.repeats)))
        t_cpu = min(cpu_timed(run, img)[0] for _ in range(max(1, args.repeats)))
        rows.append((name, t_first, t / len(markers), t_cpu / len(markers), out, truths))
    t_fft = min(t_fft, fft_seconds(256, jnp.float64))  # again: shared machines are noisy
    c_fft = fft_cpu_seconds(256, jnp.float64)
    print(f"fft 256² (complex128): {t_fft * 1e3:.3f} ms wall, {c_fft * 1e3:.3f} ms processor")
    print(f"{'case':24} {'first s':>8} {'ms/marker':>10} {'/fft':>8} {'cpu/fft':>8}  info   "
          f"steps  err x, y (px)        std x (px)")
    for name, t_first, t, t_cpu, out, truths in rows:
        q = [m.quality for m in out]
        info = _information(out[0], cases()[name][2])
        errs = "; ".join(f"{float(m.pose.x) - x:+.1e} {float(m.pose.y) - y:+.1e}"
                         for m, (x, y, _) in zip(out, truths, strict=True))
        sds = ", ".join(f"{x['refine_std_x']:.1e}" for x in q)
        print(f"{name:24} {t_first:8.2f} {t * 1e3:10.1f} {t / t_fft:8.0f} {t_cpu / c_fft:8.0f}  "
              f"{info:.3f}  {','.join(str(x['refine_steps']) for x in q):5}  {errs}  "
              f"{sds}  "
              f"[{', '.join(x['refine_status'] for x in q)}]")


def _information(mk, camera) -> float:
    """The smallest of (bound / standard error)² of x, y, θ and the pixel size of a refined
    marker: the fraction of the whole image's Fisher information its fit keeps."""
    q = mk.quality
    if not camera.read_noise > 0:  # no noise model: no bound
        return float("nan")
    at = dataclasses.replace(camera, pixel_size=mk.pixel_size, background=q["background"],
                             contrast=q["contrast"], psf_sigma=q["psf_sigma"])
    code = hpjax.HPCode(mk.n_modules, mk.period, mk.id)
    bound = np.asarray(hpjax.crlb(code, mk.pose, at,
                                  nuisance=("background", "contrast", "psf_sigma")).std[:4])
    std = np.array([q["refine_std_x"], q["refine_std_y"], q["refine_std_theta"],
                    q["refine_std_pixel_size"]])
    return float(np.min((bound / std) ** 2))


if __name__ == "__main__":
    main()
