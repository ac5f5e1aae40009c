"""Finder edges, centroid and phase on a nm square signal (André et al., T-ASE 2022, Fig. 5).

The published set-up, simulated (``studies/_microscope.py``): a 5× objective on 3.45 µm pixels
(0.69 µm/px), an N = 33 code (17 periods of 40 µm), 12-bit frames at 20 fps. The code moves
along x by a square signal at 0.5 Hz (one step = 20 frames) whose amplitude decreases:
A₁, 0, A₂, 0, … (each amplitude gives two steps, 0 → A and A → 0). Three methods measure x:

- finder edges: centre of the three thresholded finders (:func:`hpjax.estimate.finder_centre`);
- centroid: background-subtracted intensity centroid of the code square
  (:func:`hpjax.estimate.centroid_centre`, placed at the finder pose);
- phase: :func:`hpjax.estimate_phase` on a 1024 px snapshot around the finder pose (what
  :func:`hpjax.detect` does).

A step counts as **resolved** when the two step means differ by more than 3× the within-step std
(the pooled std of the two steps' frames); an amplitude is resolved when both its steps are. The
smallest resolved amplitude is the smallest A resolved together with every larger one.

Noise: the camera noise and stage jitter calibrated on the published static std by
``studies/noise.py`` (Table I), i.e. the noise of the real set-up, not an ideal camera.

``python -m hpjax_studies methods`` or ``hpjax study methods [--quick] [--out DIR]``.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import jax
import numpy as np

from hpjax.estimate import centroid_centre

from . import _microscope as mic
from ._common import figure, progress_bar, run_and_write, save_figure, write_table

NAME = "methods"
METHODS = ("finder", "centroid", "phase")


@dataclasses.dataclass(frozen=True)
class Config:
    """Study parameters. Amplitudes in nm; ``frames_per_step`` None: fps / (2·frequency)."""

    amplitudes_nm: tuple[float, ...] = (100.0, 50.0, 25.0, 20.0, 10.0, 5.0, 2.0)
    frequency: float = 0.5
    fps: float = mic.FPS
    frames_per_step: int | None = None
    gain: float = mic.GAIN
    read_noise: float = mic.READ_NOISE
    jitter_nm: tuple[float, float] = mic.JITTER
    threshold: float = 3.0
    seed: int = 0

    @classmethod
    def quick(cls) -> Config:
        """Amplitudes 50 and 10 nm, 4 frames per step."""
        return cls(amplitudes_nm=(50.0, 10.0), frames_per_step=4)

    @property
    def step_frames(self) -> int:
        if self.frames_per_step is not None:
            return int(self.frames_per_step)
        return int(round(self.fps / (2 * self.frequency)))

    def levels(self) -> np.ndarray:
        """Commanded x (nm) of every step: 0, A₁, 0, A₂, …, 0."""
        out = [0.0]
        for a in self.amplitudes_nm:
            out += [float(a), 0.0]
        return np.asarray(out)


@dataclasses.dataclass
class Results:
    config: Config
    time: np.ndarray  # (frames,) s
    step: np.ndarray  # (frames,) step index
    commanded: np.ndarray  # (frames,) nm
    measured: dict  # method → (frames,) nm, relative to the first step's mean
    steps: list  # dicts: method, amplitude_nm, index, delta_nm, within_std_nm, ratio, resolved
    smallest: dict  # method → smallest resolved amplitude (nm), NaN if none
    noise_std: dict  # method → pooled within-step std (nm)
    wall_s: float


def run(config: Config, progress: bool | None = None) -> Results:
    """Render each step once, expose its frames, measure every frame by the three methods;
    ``progress``: a bar of the frames measured (None: on a terminal only)."""
    import time as _time

    cfg = config
    t0 = _time.perf_counter()
    levels = cfg.levels()
    nf = cfg.step_frames
    cam = mic.camera(gain=cfg.gain, read_noise=cfg.read_noise)
    code = mic.code()
    key = jax.random.key(cfg.seed)
    k_jit, key = jax.random.split(key)
    n = len(levels) * nf
    shake = mic.jitter(k_jit, n, cfg.jitter_nm)  # px
    signals = {}
    xs = {m: np.empty(n) for m in METHODS}
    with progress_bar(n, NAME, "frames", progress) as bar:
        for s, level in enumerate(levels):
            if level not in signals:
                signals[level] = mic.signal(mic.pose_at(level))
            key, sub = jax.random.split(key)
            frames = mic.exposures(signals[level], sub, nf, cam)
            rough = [mic.coarse(f) for f in frames]
            sl = slice(s * nf, (s + 1) * nf)
            xs["finder"][sl] = [r.x for r in rough]
            xs["centroid"][sl] = [
                float(centroid_centre(f, r, code, mic.PIXEL_SIZE).x) if np.isfinite(r.x)
                else np.nan for f, r in zip(frames, rough, strict=True)]
            xs["phase"][sl] = mic.phase(frames, rough)[:, 0]
            bar.update(nf)
    step = np.repeat(np.arange(len(levels)), nf)
    measured = {}
    for m in METHODS:
        x_nm = (xs[m] + shake[:, 0]) * mic.PIXEL_SIZE * 1e3
        measured[m] = x_nm - np.nanmean(x_nm[:nf])
    steps, smallest, noise_std = [], {}, {}
    for m in METHODS:
        x = measured[m]
        var = [np.nanvar(x[step == s], ddof=1) for s in range(len(levels))]
        noise_std[m] = float(np.sqrt(np.mean(var)))
        ok_amp = {}
        for i, a in enumerate(cfg.amplitudes_nm):
            ok = True
            for j in (2 * i, 2 * i + 1):  # steps j → j+1: 0 → A and A → 0
                delta = np.nanmean(x[step == j + 1]) - np.nanmean(x[step == j])
                within = float(np.sqrt(0.5 * (var[j] + var[j + 1])))
                ratio = abs(delta) / within if within > 0 else np.inf
                res = bool(ratio > cfg.threshold)
                ok &= res
                steps.append(dict(method=m, amplitude_nm=float(a), index=j,
                                  delta_nm=float(abs(delta)), within_std_nm=within,
                                  ratio=float(ratio), resolved=res))
            ok_amp[float(a)] = ok
        best = np.nan
        for a in sorted(ok_amp, reverse=True):
            if not ok_amp[a]:
                break
            best = a
        smallest[m] = best
    return Results(config=cfg, time=np.arange(n) / cfg.fps, step=step,
                   commanded=np.repeat(levels, nf), measured=measured, steps=steps,
                   smallest=smallest, noise_std=noise_std,
                   wall_s=_time.perf_counter() - t0)


COLUMNS = ("kind", "method", "frame", "time_s", "step", "commanded_nm", "measured_nm",
           "amplitude_nm", "delta_nm", "within_std_nm", "ratio", "resolved",
           "smallest_resolved_nm", "noise_std_nm", "condition")


def condition(cfg: Config) -> str:
    """The simulated set-up and noise, in one line."""
    return (f"5x objective, {mic.PIXEL_SIZE:.2f} um/px, N={mic.N_MODULES} code of "
            f"{mic.PERIOD:g} um period, PSF sigma {mic.PSF_SIGMA} px, 12-bit at {cfg.fps:g} fps; "
            f"shot noise at {cfg.gain:g} e-/DN (background {mic.BACKGROUND:g} DN, contrast "
            f"{mic.CONTRAST:g} DN), read noise {cfg.read_noise:g} DN, stage jitter "
            f"{cfg.jitter_nm[0]:g}/{cfg.jitter_nm[1]:g} nm (x/y); {cfg.step_frames} frames per "
            f"step; resolved: step > {cfg.threshold:g}x within-step std")


def write_csv(results: Results, path: str | Path) -> Path:
    """Rows: ``frame`` (x of every frame by every method: ``time_s`` s, ``commanded_nm`` and
    ``measured_nm`` nm), ``step`` (each step: ``delta_nm`` |Δ mean| and ``within_std_nm`` nm,
    their ``ratio`` (no unit), ``resolved`` 0/1), ``summary`` (per method: smallest resolved
    amplitude and pooled within-step std, nm, with the condition)."""
    r, path = results, Path(path)
    rows = []
    for m in METHODS:
        for i in range(len(r.time)):
            rows.append(dict(kind="frame", method=m, frame=i, time_s=r.time[i], step=r.step[i],
                             commanded_nm=r.commanded[i], measured_nm=r.measured[m][i]))
    for s in r.steps:
        rows.append(dict(kind="step", method=s["method"], step=s["index"],
                         amplitude_nm=s["amplitude_nm"], delta_nm=s["delta_nm"],
                         within_std_nm=s["within_std_nm"], ratio=s["ratio"],
                         resolved=int(s["resolved"])))
    for m in METHODS:
        rows.append(dict(kind="summary", method=m, smallest_resolved_nm=r.smallest[m],
                         noise_std_nm=r.noise_std[m], condition=condition(r.config)))
    return write_table(path, COLUMNS, rows, digits=6)


def plot(results: Results, path: str | Path) -> Path:
    """Fig. 5: x(t) of the three methods against the commanded signal; step ratio vs amplitude."""
    r, path = results, Path(path)
    fig, ax = figure(1, 2, (13, 5), gridspec_kw=dict(width_ratios=[2.2, 1]))
    span = max(r.config.amplitudes_nm)
    for i, m in enumerate(METHODS):
        off = -1.6 * span * i
        ax[0].plot(r.time, r.measured[m] + off, ".-", ms=2, lw=0.5,
                   label=f"{m} (σ {r.noise_std[m]:.1f} nm)")
        ax[0].step(r.time, r.commanded + off, "k-", lw=0.8, where="mid")
    ax[0].set(xlabel="time (s)", ylabel="x (nm), methods offset by 1.6·A₁",
              title="square signal of decreasing amplitude (black: commanded)")
    ax[0].legend(fontsize=8, loc="upper right")
    for m in METHODS:
        amps = sorted({s["amplitude_nm"] for s in r.steps})
        worst = [min(s["ratio"] for s in r.steps if s["method"] == m and s["amplitude_nm"] == a)
                 for a in amps]
        lab = r.smallest[m]
        lab = f"{lab:g} nm" if np.isfinite(lab) else "none"
        ax[1].loglog(amps, worst, "o-", label=f"{m}: smallest resolved {lab}")
    ax[1].axhline(r.config.threshold, color="k", ls="--", lw=0.8, label="threshold (3σ)")
    ax[1].set(xlabel="step amplitude (nm)", ylabel="|Δ mean| / within-step std (worse step)",
              title="resolution")
    ax[1].legend(fontsize=8)
    text = condition(r.config)
    cut = text.find("; shot")
    fig.suptitle(text[:cut] + "\n" + text[cut + 2:], fontsize=8)
    return save_figure(fig, path)


def summary_lines(results: Results) -> list[str]:
    r = results
    out = []
    for m in METHODS:
        s = r.smallest[m]
        s = f"{s:g} nm" if np.isfinite(s) else "none of the amplitudes"
        out.append(f"{m:9} within-step std {r.noise_std[m]:7.2f} nm, smallest resolved step {s}")
    out.append(f"({len(r.time)} frames in {r.wall_s:.0f} s)")
    return out


def main(quick: bool = False, out: str | Path = ".") -> list[Path]:
    """Run (``quick``: :meth:`Config.quick`), write ``methods.csv`` and ``methods.png`` into
    ``out``, print the summary."""
    return run_and_write(NAME, Config.quick() if quick else Config(), run, write_csv, plot,
                         summary_lines, out)
