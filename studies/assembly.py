"""Micro-fluidic chip assembly by visual servoing, simulated end to end (André et al., T-ASE 2022).

The published experiment: a stick-slip robot aligns an upper glass chip (HP code 2) to a lower
one (HP code 1) under a microscope until code 2 sits at d = (680 µm, 0, 0) (17 periods of 40 µm)
in the axes of code 1, with v = −γ·L⁺·e and q̇ = J⁻¹(q)·v; errors end below 50 nm and 1 mrad,
and measuring the reference code only once (instead of in every frame) fails because vibration
moves both codes in the image. Here (:mod:`hpjax.servo`) every frame renders both 33-module
codes with the hpjax renderer and measures them with the phase estimator inside one compiled
``lax.scan``; this study runs

- two initial conditions with both codes measured every frame (convergence time to 50 nm /
  1 mrad, steady-state std),
- the same two with the reference measured once (0.5 µm rms common-mode vibration and drift):
  the ratio of steady-state rms errors,
- gradient descent on the gain γ through the differentiable loop (forward mode) on a
  settling-time/accuracy objective, starting from a sluggish γ.

Microscope at 6.5 µm/px (λ = 40 µm → 6.15 px per period; a code is 101 px, measured in a
128 px window, the neighbouring code's edge drawn in it too), 25 frames/s, one frame of
latency. ``--quick`` runs 70 frames per run (the full study 600), draws only each window's own
code (the neighbour moves an estimate by ≈ 1e-7 px) and makes one tuning step on 25 frames
(full: 6 steps on 60 frames).

``python -m hpjax_studies assembly`` or ``hpjax study assembly [--quick] [--out DIR]``.
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path
from typing import Any

import jax
import numpy as np

from hpjax import servo

from ._common import figure, progress_bar, run_and_write, save_figure, write_table

NAME = "assembly"
RUNS = ("A", "B")


@dataclasses.dataclass(frozen=True)
class Config:
    """Study parameters (µm, rad, s).

    ``initial_errors``: e₀ of the runs A and B; ``steady_frames``: the last frames used for the
    steady-state figures; ``tune_error``: e₀ of the tuning runs (the final approach, where the
    gain matters rather than the speed bound).
    """

    n_frames: int = 600  # frames per closed-loop run
    dt: float = 0.04  # frame interval (s)
    gain: float = 5.0  # controller gain γ (1/s)
    vibration_rms: float = 0.5  # common-mode vibration per axis (µm rms)
    initial_errors: tuple[tuple[float, float, float], ...] = (
        (150.0, -100.0, 0.02), (60.0, 180.0, -0.015))  # (µm, µm, rad)
    steady_frames: int = 250
    tune_error: tuple[float, float, float] = (20.0, -15.0, 0.003)  # (µm, µm, rad)
    tune_frames: int = 60  # frames per tuning run
    tune_steps: int = 6  # gradient steps on log γ
    tune_start: float = 1.5  # starting γ (1/s)
    tune_rate: float = 0.15  # learning rate on log γ
    neighbours: bool = True  # draw the neighbouring code's edge in each window
    seed: int = 0

    @classmethod
    def quick(cls) -> Config:
        """70 frames per run, each window with its own code only, one 25-frame tuning step."""
        return cls(n_frames=70, steady_frames=30, tune_frames=25, tune_steps=1,
                   neighbours=False)

    def setup(self, n_frames: int | None = None) -> servo.ServoSetup:
        """The :class:`hpjax.servo.ServoSetup` of this study."""
        return servo.ServoSetup(
            microscope=servo.Microscope(vibration_rms=self.vibration_rms,
                                        neighbours=self.neighbours),
            controller=servo.Controller(gain=self.gain),
            n_frames=self.n_frames if n_frames is None else n_frames,
            dt=self.dt,
        )


@dataclasses.dataclass
class Results:
    config: Config
    setup: servo.ServoSetup
    trace: Any  # servo.ServoTrace batched over (A every, B every, A once, B once), numpy
    every: list  # ServoSummary of A, B (every frame)
    once: list  # ServoSummary of A, B (once)
    measured_every: list  # ServoSummary of the measured error, A, B (every frame)
    ratio: np.ndarray  # (2, 3) steady-state rms once / every per run and axis
    tuning: servo.GainTuning
    loop_seconds: float  # wall time of the 4-run compiled loop (compile included)


def run(config: Config, progress: bool | None = None) -> Results:
    """The four closed-loop runs (one compiled, vmapped scan), then the gain tuning;
    ``progress``: a bar of the two phases (None: on a terminal only)."""
    cfg = config
    bar = progress_bar(2, NAME, "phases", progress)
    setup = cfg.setup()
    e0 = np.asarray(cfg.initial_errors * 2, float)
    every = np.array([True] * len(cfg.initial_errors) + [False] * len(cfg.initial_errors))
    start = time.perf_counter()
    trace = servo.simulate(setup, e0, every_frame=every, key=jax.random.key(cfg.seed))
    trace = jax.tree.map(np.asarray, trace)
    loop_seconds = time.perf_counter() - start
    bar.update(1)
    summ = servo.summarize(trace, setup, steady_frames=cfg.steady_frames)
    meas = servo.summarize(trace, setup, steady_frames=cfg.steady_frames, measured=True)
    k = len(cfg.initial_errors)
    ev, on = summ[:k], summ[k:]
    ratio = np.array([o.steady_rms / e.steady_rms for e, o in zip(ev, on, strict=True)])
    tuning = servo.tune_gain(
        cfg.setup(cfg.tune_frames), cfg.tune_error, gain=cfg.tune_start, steps=cfg.tune_steps,
        learning_rate=cfg.tune_rate, key=jax.random.key(cfg.seed + 1))
    bar.update(1)
    bar.close()
    return Results(config=cfg, setup=setup, trace=trace, every=ev, once=on,
                   measured_every=meas[:k], ratio=ratio, tuning=tuning,
                   loop_seconds=loop_seconds)


COLUMNS = (
    "kind", "run", "scenario", "frame", "t_s", "e_x_nm", "e_y_nm", "e_theta_mrad",
    "meas_x_nm", "meas_y_nm", "meas_theta_mrad", "vib_x_um", "vib_y_um", "settle_s",
    "mean_x_nm", "mean_y_nm", "mean_theta_mrad", "std_x_nm", "std_y_nm", "std_theta_mrad",
    "rms_x_nm", "rms_y_nm", "rms_theta_mrad", "meas_std_x_nm", "meas_std_y_nm",
    "meas_std_theta_mrad", "ratio_x", "ratio_y", "ratio_theta", "gamma_per_s", "objective",
    "slope", "status",
)

_UNITS = np.array([1e3, 1e3, 1e3])  # µm, µm, rad → nm, nm, mrad


def _xyz(prefix, v):
    """{prefix_x_nm, prefix_y_nm, prefix_theta_mrad} from (µm, µm, rad)."""
    v = np.asarray(v, float) * _UNITS
    return {f"{prefix}_x_nm": v[0], f"{prefix}_y_nm": v[1], f"{prefix}_theta_mrad": v[2]}


def write_csv(results: Results, path: str | Path) -> Path:
    """Rows: ``kind`` = frame (every frame of every run: true error e, measured error ê,
    vibration), summary (per run and scenario: final true error in e_*, settling time, steady-
    state mean/std/rms of the true error and std of the measured one), ratio (steady-state rms
    once / every), tune (each gradient-descent iterate: γ, objective, slope, settle frame in
    ``frame``). Units in the column names (nm, mrad, µm, s); ``gamma_per_s`` γ (1/s),
    ``objective`` J (no unit), ``slope`` dJ/d(log γ), ``ratio_*`` no unit."""
    r = results
    path = Path(path)
    tr = r.trace
    k = len(r.config.initial_errors)
    rows = []
    for b in range(2 * k):
        run_name, scen = RUNS[b % k], ("every" if b < k else "once")
        for f in range(tr.time.shape[1]):
            rows.append(dict(kind="frame", run=run_name, scenario=scen, frame=f,
                             t_s=tr.time[b, f], **_xyz("e", tr.error[b, f]),
                             **_xyz("meas", tr.measured[b, f]), vib_x_um=tr.vibration[b, f, 0],
                             vib_y_um=tr.vibration[b, f, 1],
                             status=servo.STATUS_NAMES[int(tr.status[b, f])]))
    for i in range(k):
        for scen, s in (("every", r.every[i]), ("once", r.once[i])):
            row = dict(kind="summary", run=RUNS[i], scenario=scen, frame=s.settle_frame,
                       settle_s=s.settle_time, **_xyz("e", s.final), **_xyz("mean", s.steady_mean),
                       **_xyz("std", s.steady_std), **_xyz("rms", s.steady_rms),
                       status="converged" if s.converged else "not-converged")
            if scen == "every":
                row |= _xyz("meas_std", r.measured_every[i].steady_std)
            rows.append(row)
        rows.append(dict(kind="ratio", run=RUNS[i], ratio_x=r.ratio[i, 0], ratio_y=r.ratio[i, 1],
                         ratio_theta=r.ratio[i, 2]))
    t = r.tuning
    for it in range(len(t.gains)):
        rows.append(dict(kind="tune", frame=int(t.settle_frames[it]), gamma_per_s=t.gains[it],
                         objective=t.objectives[it], slope=t.slopes[it],
                         **_xyz("e", t.final_error[it])))
    return write_table(path, COLUMNS, rows, digits=8)


def plot(results: Results, path: str | Path) -> Path:
    """Error curves of both runs (every frame), once vs every frame, vibration, gain tuning."""
    r = results
    path = Path(path)
    tr = r.trace
    k = len(r.config.initial_errors)
    tol = np.asarray(servo.TOLERANCE) * _UNITS
    fig, ax = figure(2, 3, (15, 8.5))
    colors = [f"C{i}" for i in range(10)]  # the default colour cycle
    t = tr.time[0]
    for i in range(k):
        e = np.abs(tr.error[i]) * _UNITS
        s = r.every[i]
        lab = f"{RUNS[i]} (settled {s.settle_time:.2f} s)"
        ax[0, 0].semilogy(t, e[:, 0], color=colors[i], lw=1, label=f"|e_x| {lab}")
        ax[0, 0].semilogy(t, e[:, 1], color=colors[i], lw=1, ls="--", label=f"|e_y| {RUNS[i]}")
        ax[0, 1].semilogy(t, e[:, 2], color=colors[i], lw=1, label=lab)
    ax[0, 0].axhline(tol[0], color="k", lw=0.8, ls=":", label="50 nm")
    ax[0, 0].set(xlabel="t (s)", ylabel="|error| (nm)",
                 title="position error, both codes measured every frame")
    ax[0, 0].legend(fontsize=7)
    ax[0, 1].axhline(tol[2], color="k", lw=0.8, ls=":", label="1 mrad")
    ax[0, 1].set(xlabel="t (s)", ylabel="|e_θ| (mrad)", title="angle error, every frame")
    ax[0, 1].legend(fontsize=7)

    n_ss = r.config.steady_frames
    ts = t[-n_ss:]
    for scen, b, ls in (("every frame", 0, "-"), ("once", k, "-")):
        e = tr.error[b, -n_ss:] * _UNITS
        col = colors[0] if b == 0 else colors[3]
        ax[0, 2].plot(ts, e[:, 0], color=col, lw=0.8, ls=ls, label=f"e_x, {scen}")
        ax[0, 2].plot(ts, e[:, 1], color=col, lw=0.8, ls=":", label=f"e_y, {scen}")
    ax[0, 2].set(xlabel="t (s)", ylabel="true error (nm)", title=(
        f"run A, steady state: once/every {r.ratio[0, 0]:.0f}× (x), {r.ratio[0, 1]:.0f}× (y)"))
    ax[0, 2].legend(fontsize=7)

    e = tr.error[0] * _UNITS
    m = tr.measured[0] * _UNITS
    ax[1, 0].plot(ts, m[-n_ss:, 0], color=colors[1], lw=0.8, label="measured ê_x")
    ax[1, 0].plot(ts, e[-n_ss:, 0], color=colors[0], lw=1, label="true e_x")
    ax[1, 0].set(xlabel="t (s)", ylabel="x error (nm)", title=(
        f"run A, every frame: std true {r.every[0].steady_std[0] * 1e3:.1f} nm, measured "
        f"{r.measured_every[0].steady_std[0] * 1e3:.1f} nm"))
    ax[1, 0].legend(fontsize=7)

    v = tr.vibration[0]
    ax[1, 1].plot(t, v[:, 0], lw=0.7, label="x")
    ax[1, 1].plot(t, v[:, 1], lw=0.7, label="y")
    ax[1, 1].set(xlabel="t (s)", ylabel="vibration (µm)", title=(
        f"common-mode vibration ({r.config.vibration_rms:g} µm rms per axis; plus drift)"))
    ax[1, 1].legend(fontsize=7)

    tu = r.tuning
    ax[1, 2].plot(tu.gains, tu.objectives, "o-", color=colors[2])
    for i, (g, j) in enumerate(zip(tu.gains, tu.objectives, strict=True)):
        ax[1, 2].annotate(str(i), (g, j), fontsize=7, xytext=(3, 3), textcoords="offset points")
    ax[1, 2].set(xlabel="γ (1/s)", ylabel="objective J (settling + accuracy; no unit)",
                 title=f"gradient descent on γ: {tu.gains[0]:.2f} → {tu.gain:.2f} /s")
    return save_figure(fig, path, dpi=100)


def _fmt(v):
    return f"({v[0] * 1e3:.1f} nm, {v[1] * 1e3:.1f} nm, {v[2] * 1e3:.3f} mrad)"


def summary_lines(results: Results) -> list[str]:
    r = results
    cfg = r.config
    n_runs = 2 * len(cfg.initial_errors)
    lines = [f"{n_runs} closed-loop runs × {cfg.n_frames} frames (two 33-module codes rendered "
             f"and measured per frame) in one compiled scan: {r.loop_seconds:.1f} s "
             "(compilation included)"]
    for i, (e, o) in enumerate(zip(r.every, r.once, strict=True)):
        lines.append(
            f"run {RUNS[i]} e₀ = {_fmt(np.asarray(cfg.initial_errors[i]))}: every frame settles "
            f"(|e_x|, |e_y| < 50 nm, |e_θ| < 1 mrad) at {e.settle_time:.2f} s, final "
            f"{_fmt(e.final)}, steady-state std {_fmt(e.steady_std)} (measured "
            f"{_fmt(r.measured_every[i].steady_std)}); once: rms {_fmt(o.steady_rms)}, "
            f"{'converged' if o.converged else 'not converged'}; rms ratio once/every "
            f"{r.ratio[i, 0]:.0f}× / {r.ratio[i, 1]:.0f}× / {r.ratio[i, 2]:.1f}× (x / y / θ)")
        if e.status != "ok":
            lines.append(f"  run {RUNS[i]}: {e.status}")
    lines.append(r.tuning.note)
    return lines


def main(quick: bool = False, out: str | Path = ".") -> list[Path]:
    """Run (``quick``: :meth:`Config.quick`), write ``assembly.csv`` and ``assembly.png`` into
    ``out``, print the summary."""
    return run_and_write(NAME, Config.quick() if quick else Config(), run, write_csv, plot,
                         summary_lines, out)
