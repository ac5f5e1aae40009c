"""Calibration of the CT-joint force sensor against a reference sensor (André et al., T-ASE 2022).

Simulates the published protocol (3 sensors × 20 compressions, 0–200 mN, reference noise
0.27 mN, HP-code force noise 0.04 mN, k = 667 N/m), fits k by Levenberg–Marquardt
(:func:`hpjax.sensor.calibrate`), aggregates as mean ± std, fits the effective beam thickness
(:func:`hpjax.sensor.fit_thickness`, 782 N/m in theory), and checks by Monte Carlo that the
reported standard errors are honest (SE / observed scatter ≈ 1, 1σ coverage ≈ 68 %).

``python -m hpjax_studies calibration`` or ``hpjax study calibration [--quick] [--out DIR]``.
"""

from __future__ import annotations

import dataclasses
import functools
from pathlib import Path
from typing import Any

import jax
import numpy as np

from hpjax import sensor
from hpjax.sensor import simulate as sim

from ._common import figure, progress_bar, run_and_write, save_figure, write_table

NAME = "calibration"


@dataclasses.dataclass(frozen=True)
class Config:
    """Study parameters (SI units). ``n_seeds``: Monte-Carlo repetitions of the whole protocol."""

    stiffness: float = sim.K_MEASURED  # mean CT-joint stiffness (N/m)
    k_spread: float = 1.0  # sensor-to-sensor std of the stiffness (N/m)
    n_sensors: int = 3
    n_compressions: int = 20  # per sensor
    n_points: int = 100  # displacement steps per compression
    force_max: float = 0.2  # N
    force_noise: float = sim.REFERENCE_NOISE  # reference sensor noise (N)
    displacement_noise: float = 60e-9  # HP-code relative displacement noise (m)
    offset_std: float = 0.5e-3  # reference sensor offset std per compression (N)
    n_seeds: int = 200  # Monte-Carlo repetitions of the protocol
    seed: int = 0

    @classmethod
    def quick(cls) -> Config:
        """20 Monte-Carlo seeds."""
        return cls(n_seeds=20)


@dataclasses.dataclass
class Results:
    config: Config
    data: Any  # sim.CalibrationData (numpy)
    fits: Any  # sensor.CalibrationResult, batched (n_sensors, n_compressions)
    thickness: Any  # sensor.ThicknessResult, batched
    summary: sensor.Aggregate
    thickness_summary: sensor.Aggregate
    joint: sensor.CTJoint
    mc_se_ratio: float
    mc_coverage: float
    mc_k_mean_error: float
    mc_n_fits: int
    mc_z: Any  # (k − k_true)/SE of every Monte-Carlo fit


def _fit_all(cfg: Config, d, f):
    def one(dd, ff):
        return sensor.calibrate(
            dd, ff, force_noise=cfg.force_noise, displacement_noise=cfg.displacement_noise,
            throw=False,
        )

    return jax.vmap(one)(d, f)


def _simulate(cfg: Config, key):
    return sim.simulate_calibration(
        key, stiffness=cfg.stiffness, k_spread=cfg.k_spread, n_sensors=cfg.n_sensors,
        n_compressions=cfg.n_compressions, n_points=cfg.n_points, force_max=cfg.force_max,
        force_noise=cfg.force_noise, displacement_noise=cfg.displacement_noise,
        offset_std=cfg.offset_std,
    )


@functools.partial(jax.jit, static_argnums=0)
def _protocol(cfg: Config, key):
    """One simulated protocol: the data, its k fits and thickness fits (flat over fits)."""
    data = _simulate(cfg, key)
    S, C, N = data.displacement.shape
    d, f = data.displacement.reshape(S * C, N), data.force.reshape(S * C, N)
    fits = _fit_all(cfg, d, f)
    joint = sim.published_joint()

    def thick(dd, ff):
        return sensor.fit_thickness(
            dd, ff, joint, force_noise=cfg.force_noise,
            displacement_noise=cfg.displacement_noise, throw=False,
        )

    th = jax.vmap(thick)(d, f)
    return data, fits, th


@functools.partial(jax.jit, static_argnums=0)
def _mc(cfg: Config, keys):
    """Monte Carlo: every single fit of the protocol compared with its truth, per seed."""

    def seed(key):
        dd = _simulate(cfg, key)
        S, C, N = dd.displacement.shape
        r = _fit_all(cfg, dd.displacement.reshape(S * C, N), dd.force.reshape(S * C, N))
        return r.k.reshape(S, C) - dd.k_true[:, None], r.k_se.reshape(S, C), r.ok.reshape(S, C)

    return jax.vmap(seed)(keys)


def run(config: Config, progress: bool | None = None) -> Results:
    """Simulate, fit, aggregate, fit thickness, then the Monte-Carlo honesty check;
    ``progress``: a bar of the protocol and the Monte-Carlo chunks (None: on a terminal only)."""
    cfg = config
    chunk = 20
    n_chunks = -(-cfg.n_seeds // chunk)
    bar = progress_bar(1 + n_chunks, NAME, "chunks", progress)
    key_data, key_mc = jax.random.split(jax.random.key(cfg.seed))

    data, fits, th = _protocol(cfg, key_data)
    S, C, N = data.displacement.shape
    fits, th = jax.tree.map(lambda a: a.reshape((S, C) + a.shape[1:]), (fits, th))
    groups = np.repeat(np.arange(S), C).reshape(S, C)
    summary = sensor.aggregate(fits, groups)
    th_summary = sensor.aggregate(np.where(np.asarray(th.ok), np.asarray(th.t), np.nan), groups)
    joint = sim.published_joint()
    bar.update(1)

    errs, ses, oks = [], [], []
    keys = jax.random.split(key_mc, n_chunks * chunk)
    for c in range(n_chunks):
        e, s, o = _mc(cfg, keys[c * chunk : (c + 1) * chunk])
        errs.append(np.asarray(e))
        ses.append(np.asarray(s))
        oks.append(np.asarray(o))
        bar.update(1)
    bar.close()
    err = np.concatenate(errs)[: cfg.n_seeds]
    se = np.concatenate(ses)[: cfg.n_seeds]
    ok = np.concatenate(oks)[: cfg.n_seeds]
    err, se = err[ok], se[ok]
    return Results(
        config=cfg,
        data=jax.tree.map(np.asarray, data),
        fits=jax.tree.map(np.asarray, fits),
        thickness=jax.tree.map(np.asarray, th),
        summary=summary,
        thickness_summary=th_summary,
        joint=joint,
        mc_se_ratio=float(np.mean(se) / np.std(err, ddof=1)),
        mc_coverage=float(np.mean(np.abs(err) <= se)),
        mc_k_mean_error=float(np.mean(err)),
        mc_n_fits=int(err.size),
        mc_z=err / se,
    )


COLUMNS = (
    "kind", "sensor", "compression", "k_true_N_per_m", "k_N_per_m", "k_se_N_per_m",
    "offset_mN", "residual_rms_mN", "thickness_um", "thickness_diff_pct", "n", "se_ratio",
    "coverage", "status",
)


def write_csv(results: Results, path: str | Path) -> Path:
    """Rows: ``kind`` = fit (one per compression), sensor (mean ± std per sensor), all (the
    aggregate over every fit, std in ``k_se_N_per_m``), theory (the CT-joint model), montecarlo
    (mean error, SE ratio and coverage over ``n`` fits). Units in the column names (N/m, mN,
    µm, %); ``se_ratio`` and ``coverage`` (a fraction) have none."""
    r = results
    path = Path(path)
    f, th = r.fits, r.thickness
    k_true = np.asarray(r.data.k_true)
    t_nom = float(r.joint.t)
    rows = []
    S, C = np.shape(f.k)
    for s in range(S):
        for c in range(C):
            rows.append(dict(
                kind="fit", sensor=s, compression=c, k_true_N_per_m=k_true[s],
                k_N_per_m=f.k[s, c], k_se_N_per_m=f.k_se[s, c], offset_mN=1e3 * f.offset[s, c],
                residual_rms_mN=1e3 * f.residual_rms[s, c], thickness_um=1e6 * th.t[s, c],
                thickness_diff_pct=th.thickness_difference[s, c], n=r.config.n_points,
                status=sensor.STATUS_MESSAGES[int(f.status_code[s, c])],
            ))
    for s, summ in r.summary.groups.items():
        ts = r.thickness_summary.groups[s]
        rows.append(dict(
            kind="sensor", sensor=s, k_true_N_per_m=k_true[int(s)], k_N_per_m=summ.mean,
            k_se_N_per_m=summ.std, thickness_um=1e6 * ts.mean,
            thickness_diff_pct=100 * (ts.mean - t_nom) / t_nom, n=summ.n,
        ))
    o, ts = r.summary.overall, r.thickness_summary.overall
    rows.append(dict(
        kind="all", k_true_N_per_m=float(np.mean(k_true)), k_N_per_m=o.mean, k_se_N_per_m=o.std,
        thickness_um=1e6 * ts.mean, thickness_diff_pct=100 * (ts.mean - t_nom) / t_nom, n=o.n,
    ))
    rows.append(dict(
        kind="theory", k_N_per_m=float(r.joint.stiffness), thickness_um=1e6 * t_nom,
        thickness_diff_pct=0.0,
    ))
    rows.append(dict(
        kind="montecarlo", k_N_per_m=r.config.stiffness + r.mc_k_mean_error, n=r.mc_n_fits,
        k_true_N_per_m=r.config.stiffness, se_ratio=r.mc_se_ratio, coverage=r.mc_coverage,
    ))
    return write_table(path, COLUMNS, rows, digits=10)


def plot(results: Results, path: str | Path) -> Path:
    """Force–displacement with fits, residuals, k per compression, normalised MC errors."""
    r = results
    path = Path(path)
    d, f = np.asarray(r.data.displacement), np.asarray(r.data.force)
    fits = r.fits
    S, C, _ = d.shape
    fig, ax = figure(2, 2, (11, 8))
    colors = [f"C{i}" for i in range(10)]  # the default colour cycle
    for s in range(S):
        col = colors[s % len(colors)]
        x = 1e6 * d[s, 0]
        ax[0, 0].plot(x, 1e3 * f[s, 0], ".", ms=2, color=col, label=f"sensor {s}")
        model = fits.k[s, 0] * d[s, 0] + fits.offset[s, 0]
        ax[0, 0].plot(x, 1e3 * model, "-", lw=0.8, color=col)
        ax[0, 1].plot(x, 1e3 * (f[s, 0] - model), ".", ms=2, color=col)
        ax[1, 0].errorbar(np.arange(C) + 0.15 * s, fits.k[s], yerr=fits.k_se[s], fmt="o", ms=3,
                          color=col, label=f"sensor {s}")
        ax[1, 0].axhline(float(r.data.k_true[s]), color=col, lw=0.6, ls="--")
    ax[0, 0].set(xlabel="relative displacement δy (µm)", ylabel="reference force (mN)",
                 title="force–displacement (first compression of each sensor)")
    ax[0, 0].legend(fontsize=8)
    ax[0, 1].axhline(0, color="k", lw=0.5)
    ax[0, 1].set(xlabel="δy (µm)", ylabel="residual (mN)",
                 title=f"residuals, reference noise {1e3 * r.config.force_noise:.2f} mN")
    o = r.summary.overall
    ax[1, 0].set(xlabel="compression", ylabel="k (N/m)",
                 title=f"k = {o.mean:.2f} ± {o.std:.2f} N/m "
                       f"(theory {float(r.joint.stiffness):.1f})")
    ax[1, 0].legend(fontsize=8)
    ax[1, 1].hist(np.ravel(r.mc_z), bins=40, density=True, alpha=0.7, label="(k − k_true)/SE")
    u = np.linspace(-4, 4, 200)
    ax[1, 1].plot(u, np.exp(-u**2 / 2) / np.sqrt(2 * np.pi), "k-", lw=1, label="N(0, 1)")
    ax[1, 1].set(xlabel="normalised error (k − k_true)/SE", ylabel="probability density", title=(
        f"Monte Carlo ({r.mc_n_fits} fits): SE/scatter {r.mc_se_ratio:.3f}, "
        f"coverage {100 * r.mc_coverage:.1f} %"))
    ax[1, 1].legend(fontsize=8)
    return save_figure(fig, path)


def summary_lines(results: Results) -> list[str]:
    r = results
    o, b = r.summary.overall, r.summary.between
    ts = r.thickness_summary.overall
    t_nom = float(r.joint.t)
    return [
        f"k = {o.mean:.3f} ± {o.std:.3f} N/m over {o.n} fits (truth {r.config.stiffness:g}); "
        f"sensor means {b.mean:.3f} ± {b.std:.3f} N/m",
        f"theory {float(r.joint.stiffness):.1f} N/m: measured "
        f"{100 * (o.mean / float(r.joint.stiffness) - 1):+.1f} %; effective thickness "
        f"{1e6 * ts.mean:.2f} µm ({100 * (ts.mean - t_nom) / t_nom:+.2f} % of {1e6 * t_nom:g} µm)",
        f"Monte Carlo over {r.mc_n_fits} fits: SE / scatter = {r.mc_se_ratio:.3f}, "
        f"1σ coverage = {100 * r.mc_coverage:.1f} %, mean error {r.mc_k_mean_error:+.4f} N/m",
    ]


def main(quick: bool = False, out: str | Path = ".") -> list[Path]:
    """Run (``quick``: :meth:`Config.quick`), write ``calibration.csv`` and ``calibration.png``
    into ``out``, print the summary."""
    return run_and_write(NAME, Config.quick() if quick else Config(), run, write_csv, plot,
                         summary_lines, out)
