"""Pose error against the number of periods, with the CRLB (André et al., T-ASE 2022, Fig. 4).

For each P (5…31, odd), ``n_poses`` images of a code at a random sub-pixel position and a random
angle, each image rendered once (hpjax renderer) and measured twice by :func:`hpjax.estimate_phase`:

- **perfect**: the noise-free float image;
- **noisy**: the same image, 12-bit, with additive white Gaussian noise of std 650 DN on the
  0…4095 scale ("magnitude 650" of the paper taken as the std), contrast 2000 DN, background
  1048 DN (levels 1048 and 3048, centred in the range; ≈ 5 % of the pixels clip at 0 or 4095).

The pipeline is one ``jit`` per P: ``lax.map`` (``batch_size`` images at a time, so memory stays
bounded) over render → noise → estimate. The CRLB (:func:`hpjax.crlb`, read noise 650 DN + the
1/12 DN² rounding, background, contrast and pixel size unknown) is averaged over ``n_crlb`` of the
poses. At the counts ``refine_periods``, a maximum-likelihood fit (Levenberg–Marquardt against the
same renderer, see :func:`ml_fit`) refines the noisy estimates of its own sample of ``n_refine``
poses (400: a std from 100 poses is known to ± 7 %, too loose to tell 1.0 from 1.1 × the bound;
from 400, ± 3.5 %), each image measured by the estimator and then refined.

**Layout.** An HP code has N = 2P − 1 modules and needs N ≥ 17 for its three finders, so P = 5
and 7 cannot be HP codes. The sweep therefore uses, at every P, a finder-less P×P dot patch
(:class:`DotPatch`): the quantity studied is the periodic area's size; the finders only give the
rough pose, which the study takes from the truth plus a realistic coarse-detection error
(σ = 0.1 px, 2 mrad). The estimator is told the layout (``EstimatorConfig(layout="patch")``:
the whole N×N square, no finder corners, no ID row) and starts from the rough lattice
(:func:`patch_estimator`); everything else is its default.

VERNIER-like conditions: pixel period 5 px (2.5 px modules), Gaussian PSF σ = 1 px, 4×4-node
pixel-aperture quadrature → here 3×3 (``quadrature=3``: 1.3e-6 of the contrast from 4×4, 1.5×
faster), snapshot = the smallest multiple of 8 px holding the rotated patch inside the
estimator's disc.

``python -m hpjax_studies sizing`` or ``hpjax study sizing [--quick] [--out DIR]``.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import time as _time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

import hpjax
from hpjax.render import expose

from ._common import figure, progress_bar, run_and_write, save_figure, study_mesh, write_table

NAME = "sizing"

def patch_estimator(n_modules: int) -> hpjax.EstimatorConfig:
    """The estimator's defaults for a finder-less patch (``layout="patch"``: the masks are the
    whole N×N square, 50 % on its edge, 1-module taper), started from the rough lattice without
    a spectral peak search (``search_radius=0``): the rough pose here is good (0.1 px, 2 mrad,
    the period known), and in a small noisy snapshot a noise peak can win the search (at P = 17
    it gave 2 % of gross angle errors). Below N = 17 (P < 9) the diagonal peaks are left out:
    in noise they are too weak there and gave gross angle errors at P = 5 (1 in 60).

    The symmetric passes' mask reaches half a module into the background around the isolated
    patch (``symmetric_side_border=-0.5``; uniform background is symmetric content too), so
    the outer dots keep their full weight: over 300 poses the noisy x, y errors fell from
    1.35 to 1.23× the CRLB at P = 5, from 1.18/1.05 to 1.14/1.00 at P = 9 and stayed at
    1.03/0.99 at P = 17; noise-free errors stay ≤ 7e-5 px (max) at P = 5, 2e-5 px at P = 17.
    A whole module out brings no further gain, two modules out reach the estimator's disc.
    The first frequency pass fits the diagonals too (``first_pass_diagonals``): from the
    fundamentals alone one angle in 100 was 3° off at P = 9; and from the whole spectral
    windows (``first_pass_sigmas=None``): from their central ±1 σ (12 of 32 bins here) one
    estimate in 400 failed at P = 9 (status "bad-fit", and so a NaN refinement), at ±1.5 σ
    one too, at ±2 σ none."""
    return hpjax.EstimatorConfig(layout="patch", search_radius=0.0, diagonals=n_modules >= 17,
                                 first_pass_diagonals=True, first_pass_sigmas=None,
                                 symmetric_side_border=-0.5)


DotPatch = hpjax.DotPatch
"""The finder-less P×P dot patch on N = 2P − 1 modules (:class:`hpjax.DotPatch`)."""


@dataclasses.dataclass(frozen=True)
class Config:
    """Study parameters (px, rad, DN)."""

    periods: tuple[int, ...] = tuple(range(5, 32, 2))
    n_poses: int = 100
    pixel_period: float = 5.0
    psf_sigma: float = 1.0
    quadrature: int = 3
    background: float = 1048.0
    contrast: float = 2000.0
    noise_std: float = 650.0
    bits: int = 12
    rough_xy: float = 0.1
    rough_theta: float = 2e-3
    n_crlb: int = 4
    n_refine: int = 400
    refine_periods: tuple[int, ...] = (5, 9, 17, 31)
    batch_size: int = 10
    seed: int = 0

    @classmethod
    def quick(cls) -> Config:
        """P = 5 and 17, 24 poses each, the ML refinement on 12 poses of its own."""
        return cls(periods=(5, 17), n_poses=24, n_crlb=2, n_refine=12, refine_periods=(5, 17),
                   batch_size=12)

    def snapshot(self, p: int) -> int:
        """Snapshot side (px): the rotated patch inside the estimator's disc (radius
        S/2 − 3 − module) with a 3σ blur margin, rounded up to a multiple of 8."""
        side = (2 * p - 1) * self.pixel_period / 2
        need = side * math.sqrt(2) + 2 * (3 + self.pixel_period / 2 + 3 * self.psf_sigma) + 2
        return int(8 * math.ceil(need / 8))

    def cameras(self, p: int):
        s = self.snapshot(p)
        common = dict(pixel_size=1.0, psf_sigma=self.psf_sigma, background=self.background,
                      contrast=self.contrast, quadrature=self.quadrature)
        return (hpjax.Camera((s, s), **common),
                hpjax.Camera((s, s), **common, read_noise=self.noise_std, bits=self.bits))

    def condition(self) -> str:
        return (f"finder-less P×P dot patch, pixel period {self.pixel_period:g} px, PSF σ "
                f"{self.psf_sigma:g} px, snapshot {self.snapshot(min(self.periods))}…"
                f"{self.snapshot(max(self.periods))} px, random position and angle, rough pose "
                f"truth + N(0, {self.rough_xy:g} px / {1e3 * self.rough_theta:g} mrad); noisy: "
                f"12-bit, white Gaussian noise std {self.noise_std:g} DN (the paper's "
                f"'magnitude 650') on 0…4095, contrast {self.contrast:g} DN, background "
                f"{self.background:g} DN")


def poses(cfg: Config, p: int, key, n: int | None = None):
    """Truth and rough poses (snapshot px, rad), (n,) each (default ``n_poses``), for count
    ``p``."""
    s = cfg.snapshot(p)
    k = jax.random.split(key, 4)
    n = cfg.n_poses if n is None else int(n)
    x = s / 2 + jax.random.uniform(k[0], (n,), minval=-1.0, maxval=1.0)
    y = s / 2 + jax.random.uniform(k[1], (n,), minval=-1.0, maxval=1.0)
    th = jax.random.uniform(k[2], (n,), minval=-math.pi, maxval=math.pi)
    e = jax.random.normal(k[3], (3, n))
    truth = hpjax.Pose(x, y, th)
    rough = hpjax.Pose(x + cfg.rough_xy * e[0], y + cfg.rough_xy * e[1],
                       th + cfg.rough_theta * e[2])
    return truth, rough


@functools.lru_cache(maxsize=64)
def _pipeline(cfg: Config, p: int, mesh=None):
    """render → noise → estimate ×2 for count ``p``, mapped over the poses by
    :func:`hpjax.sharded_map`: sharded over ``mesh`` (None: one device), ``cfg.batch_size``
    images per ``lax.map`` step per device (memory bounded), one compilation per P and mesh;
    identical numbers on any number of devices."""
    one = _sweep_one(cfg, p)
    mesh = hpjax.device_mesh(1 if mesh is None else mesh)

    def run_all(truth, rough, keys):
        return hpjax.sharded_map(one, (truth, rough, keys), mesh=mesh, chunk=cfg.batch_size)

    return run_all


@functools.lru_cache(maxsize=64)
def _sweep_one(cfg: Config, p: int):
    """One pose of the sweep at count ``p``: (truth, rough, key) → for the perfect and the
    noisy image, ((x, y, θ), pixel period, status). The same object for every mesh, so its
    compiled program is reused."""
    code = DotPatch(2 * p - 1, cfg.pixel_period)
    ideal, noisy = cfg.cameras(p)

    def one(args):
        truth, rough, key = args
        img = hpjax.render_image(code, truth, ideal)
        out = []
        for im in (img, expose(img, noisy, key)):
            e = hpjax.estimate_phase(im, rough, cfg.pixel_period, n_modules=code.n_modules,
                               config=patch_estimator(code.n_modules))
            out.append((jnp.stack([e.pose.x, e.pose.y, e.pose.theta]), e.pixel_period,
                        e.status))
        return out

    return one


def _angle(d):
    return np.angle(np.exp(1j * np.asarray(d)))


REFINE_TOL = 3e-3
"""rtol = atol of the ML refinement (:func:`hpjax.refine_batch`): 3 LM steps at P = 31, 3–4 at
P = 17, 4–6 at P = 5 (40 poses); the poses differ from a 1e-3 fit by ≤ 5e-4 px at P = 5 and
≤ 1.3e-4 px at P = 17, under 0.5 % of the bound (0.097 and 0.029 px)."""


def ml_fit(image, start, cfg: Config, p: int):
    """Maximum-likelihood pose of a patch in a noisy snapshot: :func:`hpjax.refine_batch`.

    Levenberg–Marquardt against the renderer — the forward model of
    :func:`hpjax.crlb` — with the CRLB's parameters: x, y (px), θ (rad), the pixel size, the
    background and the contrast (DN); the PSF σ is fixed at the camera's. Residuals are divided
    by the noise std √(650² + 1/12) DN, so the least-squares solution is the Gaussian ML
    estimate. ``start`` = (x, y, θ, pixel size); jit/vmap-able. Returns (x, y, θ) and the
    refinement status (0 "converged", :data:`hpjax.estimate._refine.REFINE_STATUS`).
    """
    code = DotPatch(2 * p - 1, cfg.pixel_period)
    _, cam = cfg.cameras(p)  # traced fields under jit: the model's sizes from the hints
    r = hpjax.refine_batch(image, code, hpjax.Pose(start[0], start[1], start[2]), start[3], cam,
                           fit_psf=False, std=False, rtol=REFINE_TOL, atol=REFINE_TOL,
                           pixel_size_hint=1.0, psf_sigma_hint=cfg.psf_sigma)
    return r.pose.as_array(), r.status


@functools.lru_cache(maxsize=64)
def _refiner(cfg: Config, p: int):
    """jit(lax.map(render the noisy image → estimate → :func:`ml_fit`)) for count ``p``:
    (truth, rough, keys) → the estimate's and the refined (x, y, θ) and the refinement status,
    4 images vmapped per step."""
    code = DotPatch(2 * p - 1, cfg.pixel_period)
    _, noisy = cfg.cameras(p)

    def one(args):
        truth, rough, key = args
        img = hpjax.render_image(code, truth, noisy, key=key)
        e = hpjax.estimate_phase(img, rough, cfg.pixel_period, n_modules=code.n_modules,
                           config=patch_estimator(code.n_modules))
        start = (e.pose.x, e.pose.y, e.pose.theta, cfg.pixel_period / e.pixel_period)
        fit, status = ml_fit(img, start, cfg, p)
        return jnp.stack([e.pose.x, e.pose.y, e.pose.theta]), fit, status

    @jax.jit
    def run_all(truth, rough, keys):
        return jax.lax.map(one, (truth, rough, keys), batch_size=min(cfg.batch_size, 4))

    return run_all


@dataclasses.dataclass
class Results:
    config: Config
    periods: np.ndarray  # (P,)
    err_perfect: np.ndarray  # (P, n_poses, 3) px, px, rad
    err_noisy: np.ndarray  # (P, n_poses, 3)
    err_refined: np.ndarray  # (P, n_refine, 3) ML refinement, its own poses
    err_start: np.ndarray  # (P, n_refine, 3) the estimator on those images (the fits' start)
    ok_noisy: np.ndarray  # (P, n_poses) estimator status ok
    refine_ok: np.ndarray  # (P, n_refine) LM converged (status 0)
    crlb: np.ndarray  # (P, 3) mean bound over n_crlb poses: x, y (px), θ (rad)
    times: dict  # seconds: sweep, crlb, refine, total


def _std(e):
    return np.sqrt(np.mean(e**2, axis=-2))  # rms about the truth (the error's std and bias)


def run(config: Config, progress: bool | None = None, devices=None) -> Results:
    """The sweep (perfect and noisy), the bound, and the ML refinement, count by count.

    ``devices`` (an int N, a sequence of devices or a :class:`jax.sharding.Mesh`; None: one
    device) shards each count's sweep over a 1-D mesh (:func:`hpjax.sharded_map`); the numbers
    are identical to one device's. The CRLB and the ML refinement run on one device.
    ``progress``: a bar of the counts done (None: on a terminal only).
    """
    cfg = config
    mesh = None if devices is None else hpjax.device_mesh(devices)
    t0 = _time.perf_counter()
    key = jax.random.key(cfg.seed)
    P = len(cfg.periods)
    ep = np.empty((P, cfg.n_poses, 3))
    en = np.empty((P, cfg.n_poses, 3))
    er = np.full((P, cfg.n_refine, 3), np.nan)
    es = np.full((P, cfg.n_refine, 3), np.nan)
    okn = np.empty((P, cfg.n_poses), bool)
    rok = np.zeros((P, cfg.n_refine), bool)
    bounds = np.empty((P, 3))
    t_sweep = t_crlb = t_ref = 0.0
    with progress_bar(P, NAME, "counts", progress) as bar:
        for i, p in enumerate(cfg.periods):
            key, kp, kn = jax.random.split(key, 3)
            truth, rough = poses(cfg, p, kp)
            keys = jax.random.split(kn, cfg.n_poses)
            t = _time.perf_counter()
            (pp, _, _), (pn, period_n, status_n) = _pipeline(cfg, p, mesh)(truth, rough, keys)
            tr = np.stack([np.asarray(truth.x), np.asarray(truth.y), np.asarray(truth.theta)],
                          axis=-1)
            for out, est in ((ep, pp), (en, pn)):
                d = np.asarray(est) - tr
                d[:, 2] = _angle(d[:, 2])
                out[i] = d
            okn[i] = np.asarray(status_n) == 0
            t_sweep += _time.perf_counter() - t

            t = _time.perf_counter()
            code = DotPatch(2 * p - 1, cfg.pixel_period)
            _, cam = cfg.cameras(p)
            sub = hpjax.Pose(truth.x[:cfg.n_crlb], truth.y[:cfg.n_crlb],
                             truth.theta[:cfg.n_crlb])
            bounds[i] = np.asarray(hpjax.crlb(code, sub, cam).std[:, :3]).mean(axis=0)
            t_crlb += _time.perf_counter() - t

            if cfg.n_refine and p in cfg.refine_periods:
                t = _time.perf_counter()
                # its own sample (keys derived from the sweep's, which stay as they were)
                truth_r, rough_r = poses(cfg, p, jax.random.fold_in(kp, 1), cfg.n_refine)
                keys_r = jax.random.split(jax.random.fold_in(kn, 1), cfg.n_refine)
                est, fit, status = _refiner(cfg, p)(truth_r, rough_r, keys_r)
                tr = np.stack([np.asarray(truth_r.x), np.asarray(truth_r.y),
                               np.asarray(truth_r.theta)], axis=-1)
                for out, e in ((er, fit), (es, est)):
                    d = np.asarray(e) - tr
                    d[:, 2] = _angle(d[:, 2])
                    out[i] = d
                rok[i] = np.asarray(status) == 0  # LM converged
                t_ref += _time.perf_counter() - t
            bar.update(1)
    return Results(config=cfg, periods=np.asarray(cfg.periods), err_perfect=ep, err_noisy=en,
                   err_refined=er, err_start=es, ok_noisy=okn, refine_ok=rok, crlb=bounds,
                   times=dict(sweep=t_sweep, crlb=t_crlb, refine=t_ref,
                              total=_time.perf_counter() - t0))


COLUMNS = ("periods", "n_modules", "snapshot_px", "condition", "n", "std_x_px", "std_y_px",
           "std_theta_rad", "crlb_x_px", "crlb_y_px", "crlb_theta_rad", "ratio_x", "ratio_y",
           "ratio_theta", "max_abs_xy_px", "n_ok", "noise")


def table(results: Results) -> list[dict]:
    """One row per count and condition: rms errors (about the truth), CRLB, ratios."""
    r = results
    cfg = r.config
    noise = (f"white Gaussian std {cfg.noise_std:g} DN on 0..4095 (12-bit), contrast "
             f"{cfg.contrast:g} DN, background {cfg.background:g} DN")
    rows = []
    quant = math.sqrt((1 / 12) / (cfg.noise_std**2 + 1 / 12))
    for i, p in enumerate(r.periods):
        for cond, e, ok, bound in (
            ("perfect", r.err_perfect[i], np.ones(cfg.n_poses, bool), r.crlb[i] * quant),
            ("noisy", r.err_noisy[i], r.ok_noisy[i], r.crlb[i]),
            ("refined", r.err_refined[i], r.refine_ok[i], r.crlb[i]),
            ("noisy, refined poses", r.err_start[i], r.refine_ok[i], r.crlb[i]),
        ):
            if cond.startswith(("refined", "noisy, ")) and not (
                    cfg.n_refine and int(p) in cfg.refine_periods):
                continue
            sd = _std(e)
            row = dict(periods=int(p), n_modules=2 * int(p) - 1, snapshot_px=cfg.snapshot(int(p)),
                       condition=cond, n=len(e), std_x_px=sd[0], std_y_px=sd[1],
                       std_theta_rad=sd[2], crlb_x_px=bound[0], crlb_y_px=bound[1],
                       crlb_theta_rad=bound[2], max_abs_xy_px=float(np.max(np.abs(e[:, :2]))),
                       n_ok=int(np.sum(ok)),
                       noise="none (float image; CRLB column: 12-bit rounding alone)"
                       if cond == "perfect" else noise)
            if cond != "perfect":
                row.update(ratio_x=sd[0] / bound[0], ratio_y=sd[1] / bound[1],
                           ratio_theta=sd[2] / bound[2])
            rows.append(row)
    return rows


def write_csv(results: Results, path: str | Path) -> Path:
    """One row per count × condition (perfect, noisy, refined): rms error of x, y (px), θ (rad)
    over the poses, the CRLB (same units; for "perfect": the bound of 12-bit rounding noise
    alone), the ratios (no unit), the largest |error| in x, y (px), the snapshot side (px), and
    what the noise is."""
    path = Path(path)
    return write_table(path, COLUMNS, table(results), digits=6)


def plot(results: Results, path: str | Path) -> Path:
    """Fig. 4: rms position and angle error vs periods, perfect/noisy/refined, with the CRLB."""
    r = results
    cfg = r.config
    path = Path(path)
    rows = table(r)
    fig, ax = figure(1, 2, (13, 5.5))
    P = r.periods

    def col(cond, name):
        return np.array([row[name] for row in rows if row["condition"] == cond])

    labels = dict(perfect="perfect (noise-free)", noisy="noisy: phase estimator",
                  refined=f"noisy: + ML refinement ({cfg.n_refine} other poses)")
    for k, (name, unit) in enumerate((("xy", "px"), ("theta", "rad"))):
        a = ax[k]
        for cond, style in (("perfect", "o-"), ("noisy", "s-"), ("refined", "^")):
            if not any(row["condition"] == cond for row in rows):
                continue
            y = (np.hypot(col(cond, "std_x_px"), col(cond, "std_y_px")) / math.sqrt(2)
                 if name == "xy" else col(cond, "std_theta_rad"))
            a.semilogy(col(cond, "periods"), y, style, ms=5, label=labels[cond])
        b = (np.hypot(col("noisy", "crlb_x_px"), col("noisy", "crlb_y_px")) / math.sqrt(2)
             if name == "xy" else col("noisy", "crlb_theta_rad"))
        a.semilogy(P, b, "k--", lw=1, label="CRLB, noisy")
        q = (col("perfect", "crlb_x_px") if name == "xy" else col("perfect", "crlb_theta_rad"))
        a.semilogy(P, q, "k:", lw=1, label="CRLB, 12-bit rounding alone")
        a.set(xlabel="number of periods P", ylabel=f"rms error ({unit})",
              title="position (x, y rms)" if name == "xy" else "orientation")
        a.axvline(17, color="grey", lw=0.5)
        a.grid(True, which="both", lw=0.3)
        a.legend(fontsize=8)
    text = cfg.condition() + f"; {cfg.n_poses} poses per count"
    if cfg.n_refine:
        text += f" (ML refinement: {cfg.n_refine} poses of its own)"
    cut = text.find("; noisy")
    fig.suptitle(text[:cut] + "\n" + text[cut + 2:], fontsize=8)
    return save_figure(fig, path)


def summary_lines(results: Results) -> list[str]:
    n_ref = results.config.n_refine
    out = [f"{'P':>3} {'perfect x,y (px)':>20} {'θ (rad)':>9} | noisy/CRLB x y θ | "
           f"on the {n_ref} refined poses: noisy, refined/CRLB x y θ"]
    rows = table(results)
    for p in results.periods:
        pr = {row["condition"]: row for row in rows if row["periods"] == p}
        f, n = pr["perfect"], pr["noisy"]
        line = (f"{p:3d} {f['std_x_px']:9.2e} {f['std_y_px']:9.2e} {f['std_theta_rad']:9.2e} | "
                f"{n['ratio_x']:4.2f} {n['ratio_y']:4.2f} {n['ratio_theta']:4.2f}")
        if "refined" in pr:
            g, e = pr["refined"], pr["noisy, refined poses"]
            line += (f"    | {e['ratio_x']:4.2f} {e['ratio_y']:4.2f} {e['ratio_theta']:4.2f}, "
                     f"{g['ratio_x']:4.2f} {g['ratio_y']:4.2f} {g['ratio_theta']:4.2f}")
        out.append(line)
    t = results.times
    out.append(f"wall time {t['total']:.0f} s (sweep {t['sweep']:.0f} s, CRLB {t['crlb']:.0f} s, "
               f"ML refinement {t['refine']:.0f} s)")
    return out


def main(quick: bool = False, out: str | Path = ".", devices: int | None = None) -> list[Path]:
    """Run (``quick``: :meth:`Config.quick`), write ``sizing.csv`` and ``sizing.png`` into
    ``out``, print the table and the wall time. ``devices`` N shards the sweep over N devices
    (on a CPU, N CPU devices are set up when JAX has not started yet:
    :func:`hpjax_studies._common.study_mesh`); same numbers."""
    run_on = functools.partial(run, devices=study_mesh(devices))
    return run_and_write(NAME, Config.quick() if quick else Config(), run_on, write_csv, plot,
                         summary_lines, out)
