"""Transverse compression of a single fibre with the CT-joint sensor (André et al., T-ASE 2022).

Simulates the published experiment (a 50 µm polyamide-11 fibre: free motion, nonlinear
rolling/sliding phase, near-linear compression phase) as two code pose streams with HP-code
noise, then measures it with :func:`hpjax.sensor.measure`: contact detection, force, object
displacement δm, out-of-axis δx and δθ, and the fibre's transverse stiffness from the
near-linear phase (:func:`hpjax.sensor.identify_stiffness`). A Monte Carlo over seeds gives the
contact-detection hit rate and the stiffness error. :func:`run_rendered` repeats a short
compression end to end on rendered images (two codes per frame, measured by
:func:`hpjax.detect`).

``python -m hpjax_studies compression`` or ``hpjax study compression [--quick] [--out DIR]``.
"""

from __future__ import annotations

import dataclasses
import functools
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

import hpjax
from hpjax import sensor
from hpjax.sensor import simulate as sim

from ._common import figure, progress_bar, run_and_write, save_figure, significant, write_table

NAME = "compression"


@dataclasses.dataclass(frozen=True)
class Config:
    """Study parameters (SI units; pixel size µm/px). Fibre defaults: :class:`FibreContact`."""

    diameter: float = 50e-6  # fibre diameter (m)
    contact_length: float = 100e-6  # contact length along the fibre (m)
    modulus: float = 0.5e9  # transverse Young's modulus (Pa)
    poisson: float = 0.4
    slip: float = 2e-6  # rolling/sliding displacement before the fibre is seated (m)
    slip_force: float = 1e-3  # force scale of the rigid-body motion (N)
    stiffness: float = sim.K_MEASURED  # CT-joint stiffness (N/m)
    n_samples: int = 600  # frames of the compression
    contact_sample: float = 150.0  # frame of the true contact
    step: float = 0.1e-6  # robot step per frame (m)
    dt: float = 0.05  # frame interval (s)
    code_noise: float = 2e-9  # HP-code position noise per code (m)
    angle_noise: float = 2e-6  # HP-code angle noise per code (rad)
    reference_noise: float = sim.REFERENCE_NOISE  # reference force sensor noise (N)
    pixel_size: float = 0.5  # µm/px
    n_baseline: int = 50  # force-free frames that set the contact threshold
    false_alarm: float = 1e-3  # nominal false-alarm probability of the contact rule
    tol: float = 0.005  # nonlinearity allowed in the stiffness segment (of its force span)
    n_seeds: int = 100  # Monte-Carlo repetitions
    seed: int = 0
    rendered: bool = True  # also run the short compression on rendered images
    rendered_steps: int = 12  # frames of the rendered run

    @classmethod
    def quick(cls) -> Config:
        """10 Monte-Carlo seeds, no rendered run."""
        return cls(n_seeds=10, rendered=False)

    def fibre(self) -> sensor.FibreContact:
        return sensor.FibreContact(
            self.diameter, self.contact_length, self.modulus, self.poisson, self.slip,
            self.slip_force,
        )


@dataclasses.dataclass
class Results:
    config: Config
    data: Any  # sim.CompressionData (numpy)
    reading: Any  # sensor.Reading (numpy)
    fit: Any  # sensor.StiffnessFit
    k_true: float  # tangent stiffness of the simulated law at the segment's mean δm
    mc_contact_error: np.ndarray  # detected − true contact index, per seed
    mc_stiffness_error: np.ndarray  # relative error of the identified stiffness, per seed
    rendered: Any = None  # RenderedResults or None


def _simulate(cfg: Config, key, **over):
    kw = dict(
        fibre=cfg.fibre(), stiffness=cfg.stiffness, n_samples=cfg.n_samples,
        contact_sample=cfg.contact_sample, step=cfg.step, dt=cfg.dt, code_noise=cfg.code_noise,
        angle_noise=cfg.angle_noise, reference_noise=cfg.reference_noise,
        pixel_size=cfg.pixel_size,
    )
    kw.update(over)
    return sim.simulate_compression(key, **kw)


def _analyse(cfg: Config, data):
    reading = sensor.measure(
        data.fixed, data.mobile, data.stiffness, data.pixel_size, n_baseline=cfg.n_baseline,
        false_alarm=cfg.false_alarm,
    )
    fit = sensor.identify_stiffness(reading.dm, reading.force, reading.contact.index, tol=cfg.tol)
    seg = jnp.arange(reading.dm.shape[0]) >= fit.start
    dm_true_mean = jnp.sum(jnp.where(seg, data.dm, 0.0)) / jnp.sum(seg)
    k_true = sim.true_stiffness(data.fibre, dm_true_mean)
    return reading, fit, k_true


@functools.partial(jax.jit, static_argnums=0)
def _batch(cfg: Config, keys):
    def one(k):
        d = _simulate(cfg, k)
        r, f, kt = _analyse(cfg, d)
        return d, r, f, kt

    return jax.vmap(one)(keys)


def run(config: Config, progress: bool | None = None) -> Results:
    """One detailed compression, a Monte Carlo over ``n_seeds``, the rendered run if enabled;
    ``progress``: a bar of the Monte-Carlo chunks and the rendered run (None: on a terminal
    only)."""
    cfg = config
    chunk = 25
    n_chunks = -(-cfg.n_seeds // chunk)
    do_render = cfg.rendered
    total = n_chunks + (1 if do_render else 0)
    bar = progress_bar(total, NAME, "chunks", progress)
    key, key_mc, key_r = jax.random.split(jax.random.key(cfg.seed), 3)

    # the detailed run is seed `key`, computed with the first Monte-Carlo chunk (one compile)
    keys = jnp.concatenate([key[None], jax.random.split(key_mc, n_chunks * chunk - 1)])
    ce, se = [], []
    first = None
    for c in range(n_chunks):
        d, r, f, kt = _batch(cfg, keys[c * chunk : (c + 1) * chunk])
        if first is None:
            first = jax.tree.map(lambda a: np.asarray(a[0]), (d, r, f, kt))
        ce.append(np.asarray(r.contact.index - d.contact_index))
        se.append(np.asarray(f.k / kt - 1))
        bar.update(1)
    data, reading, fit, k_true = first
    rendered = None
    if do_render:
        rendered = run_rendered(cfg, key=key_r)
        bar.update(1)
    bar.close()
    return Results(
        config=cfg,
        data=data,
        reading=reading,
        fit=fit,
        k_true=float(k_true),
        mc_contact_error=np.concatenate(ce)[: cfg.n_seeds],
        mc_stiffness_error=np.concatenate(se)[: cfg.n_seeds],
        rendered=rendered,
    )


# ------------------------------------------------------------------------------------------
# the rendered path: images → hpjax.detect → poses → sensor


@dataclasses.dataclass
class RenderedResults:
    """Per frame: truth vs. measurement from rendered images (SI units)."""

    dy_true: np.ndarray
    dy: np.ndarray
    dm_true: np.ndarray
    dm: np.ndarray
    force_true: np.ndarray
    force: np.ndarray
    contact_index_true: int
    contact_index: int
    n_ok: int  # frames where both codes were measured
    dy_error_rms: float  # m, rest-corrected relative displacement error
    dm_error_rms: float  # m, object displacement error from the contact sample on
    period: float
    pixel_size: float


def run_rendered(
    config: Config | None = None,
    *,
    key=None,
    period: float = 4.0,
    n_modules: int = 33,
    separation: float = 90e-6,
    step: float = 0.5e-6,
    contact_sample: float = 4.0,
) -> RenderedResults:
    """A short compression measured on rendered images.

    Two codes (``n_modules`` modules, period ``period`` µm, 8 px at the config's 0.5 µm/px;
    IDs 1 = fixed, 2 = mobile) ``separation`` m apart along the sensor axis are rendered at each
    of ``config.rendered_steps`` robot positions (12-bit camera with read noise), measured by
    :func:`hpjax.detect`, and turned into force and displacements by :func:`measure` (baseline:
    the frames before ``contact_sample``).
    """
    cfg = Config() if config is None else config
    key = jax.random.key(cfg.seed + 1) if key is None else key
    n = cfg.rendered_steps
    k_sim, k_img = jax.random.split(key)
    data = _simulate(cfg, k_sim, n_samples=n, contact_sample=contact_sample, step=step,
                     code_noise=0.0, angle_noise=0.0, separation=separation)
    s = cfg.pixel_size
    code_px = n_modules * period / 2 / s
    margin = 0.75 * code_px
    # place the scene in a small image: shift every pose by one constant (relative poses unchanged)
    fx, fy = np.asarray(data.fixed.x), np.asarray(data.fixed.y)
    mx, my = np.asarray(data.mobile.x), np.asarray(data.mobile.y)
    x0 = min(fx.min(), mx.min()) - margin
    y0 = min(fy.min(), my.min()) - margin
    W = int(np.ceil(max(fx.max(), mx.max()) - x0 + margin))
    H = int(np.ceil(max(fy.max(), my.max()) - y0 + margin))
    camera = hpjax.Camera(shape=(H, W), pixel_size=s, psf_sigma=1.0, background=600.0,
                          contrast=2400.0, bits=12, read_noise=3.0)
    codes = [hpjax.HPCode(n_modules, period, 1), hpjax.HPCode(n_modules, period, 2)]
    meas = np.full((2, n, 3), np.nan)
    sizes = []
    keys = jax.random.split(k_img, n)
    for i in range(n):
        poses = [
            hpjax.Pose(fx[i] - x0, fy[i] - y0, np.asarray(data.fixed.theta)[i]),
            hpjax.Pose(mx[i] - x0, my[i] - y0, np.asarray(data.mobile.theta)[i]),
        ]
        img = np.asarray(hpjax.render_image(codes, poses, camera, key=keys[i]))
        for mk in hpjax.detect(img, period=period):
            if mk.status == "ok" and mk.id in (1, 2):
                p = mk.pose
                meas[mk.id - 1, i] = [float(p.x) + x0, float(p.y) + y0, float(p.theta)]
                sizes.append(float(mk.pixel_size))
    ok = np.all(np.isfinite(meas), axis=(0, 2))
    n_ok = int(ok.sum())
    n_base = max(3, int(np.floor(contact_sample)))
    if n_ok < n or not sizes:
        raise RuntimeError(f"rendered run: both codes measured in only {n_ok} of {n} frames")
    pix = float(np.mean(sizes))
    reading = sensor.measure(meas[0], meas[1], data.stiffness, pix, n_baseline=n_base,
                             n_consecutive=2)
    dy_true = np.asarray(data.dy) - np.median(np.asarray(data.dy)[:n_base])
    dy = np.asarray(reading.dy)
    # δm is zeroed at the detected contact sample; compare with the truth zeroed there too
    c = max(int(reading.contact.index), 0)
    dm_true = np.asarray(data.dm)
    dm_true = np.where(np.arange(n) >= c, dm_true - dm_true[c], np.nan)
    dm = np.where(np.arange(n) >= c, np.asarray(reading.dm), np.nan)
    return RenderedResults(
        dy_true=dy_true, dy=dy, dm_true=dm_true, dm=dm,
        force_true=np.asarray(data.force), force=np.asarray(reading.force),
        contact_index_true=int(data.contact_index), contact_index=int(reading.contact.index),
        n_ok=n_ok, dy_error_rms=float(np.sqrt(np.mean((dy - dy_true) ** 2))),
        dm_error_rms=float(np.sqrt(np.nanmean((dm - dm_true) ** 2))), period=period,
        pixel_size=pix,
    )


# ------------------------------------------------------------------------------------------
# outputs


COLUMNS = (
    "sample", "time_s", "phase_true", "force_mN", "force_true_mN", "reference_force_mN",
    "dy_um", "dm_um", "dm_true_um", "dx_um", "dtheta_urad", "in_contact", "in_segment",
)


def write_csv(results: Results, path: str | Path) -> Path:
    """Time series: sample, time (s), true phase, measured and true force and the reference
    sensor's reading (mN), δy, δm (measured and true), δx (µm), δθ (µrad), and the flags (0/1)
    of the detected contact and of the near-linear segment the stiffness was fitted on."""
    d, m, fit = results.data, results.reading, results.fit
    c = int(m.contact.index)
    rows = [dict(sample=i, time_s=significant(d.time[i], 6),
                 phase_true=sim.PHASES[int(d.phase[i])], force_mN=1e3 * m.force[i],
                 force_true_mN=1e3 * d.force[i], reference_force_mN=1e3 * d.reference_force[i],
                 dy_um=1e6 * m.dy[i], dm_um=1e6 * m.dm[i], dm_true_um=1e6 * d.dm[i],
                 dx_um=1e6 * m.dx[i], dtheta_urad=1e6 * m.dtheta[i],
                 in_contact=int(c >= 0 and i >= c), in_segment=int(i >= int(fit.start)))
            for i in range(len(d.time))]
    return write_table(path, COLUMNS, rows, digits=8)


def plot(results: Results, path: str | Path) -> Path:
    """Force–displacement (F vs δm), and force, δy/δm, δx, δθ vs time (published figures)."""
    r = results
    path = Path(path)
    d, m, fit = r.data, r.reading, r.fit
    t = d.time
    c = int(m.contact.index)
    seg = np.arange(len(t)) >= int(fit.start)
    after = np.arange(len(t)) >= max(c, 0)
    fig, ax = figure(2, 3, (14, 7.5))
    a = ax[0, 0]
    a.plot(1e6 * m.dm[after], 1e3 * m.force[after], ".", ms=2, label="measured")
    a.plot(1e6 * m.dm[seg], 1e3 * (fit.intercept + fit.k * m.dm[seg]), "r-", lw=1,
           label=f"near-linear fit: {fit.k:.0f} N/m")
    a.set(xlabel="object displacement δm (µm)", ylabel="force (mN)",
          title=f"force–displacement (true tangent {r.k_true:.0f} N/m)")
    a.legend(fontsize=8)
    a = ax[0, 1]
    a.plot(t, 1e3 * m.force, lw=0.8, label="HP codes")
    a.plot(t, 1e3 * d.reference_force, lw=0.4, alpha=0.6, label="reference sensor")
    a.axvline(t[max(c, 0)], color="k", ls="--", lw=0.6, label="detected contact")
    a.set(xlabel="time (s)", ylabel="force (mN)", title="force")
    a.legend(fontsize=8)
    a = ax[0, 2]
    a.plot(t, -1e6 * m.dy, lw=0.8, label="−δy (relative: the tip lags, F = −k·δy)")
    a.plot(t, 1e6 * np.where(after, m.dm, np.nan), lw=0.8, label="δm (object)")
    a.set(xlabel="time (s)", ylabel="displacement (µm)", title="displacements")
    a.legend(fontsize=8)
    a = ax[1, 0]
    a.plot(t, 1e6 * m.dx, lw=0.6)
    a.set(xlabel="time (s)", ylabel="δx (µm)", title="out-of-axis δx (coupling + sliding)")
    a = ax[1, 1]
    a.plot(t, 1e6 * m.dtheta, lw=0.6)
    a.set(xlabel="time (s)", ylabel="δθ (µrad)", title="out-of-axis δθ")
    a = ax[1, 2]
    for ph, name in enumerate(sim.PHASES):
        sel = d.phase == ph
        a.plot(1e6 * d.dm[sel], 1e3 * d.force[sel], ".", ms=2, label=name)
    a.set(xlabel="true δm (µm)", ylabel="true force (mN)", title="simulated phases")
    a.legend(fontsize=8)
    fig.suptitle(
        f"fibre compression: contact hit rate (±3 samples) "
        f"{100 * np.mean(np.abs(r.mc_contact_error) <= 3):.0f} %, stiffness error "
        f"{100 * np.mean(r.mc_stiffness_error):+.2f} ± {100 * np.std(r.mc_stiffness_error):.2f} % "
        f"over {len(r.mc_stiffness_error)} seeds"
    )
    return save_figure(fig, path)


def summary_lines(results: Results) -> list[str]:
    r = results
    m, fit = r.reading, r.fit
    lines = [
        f"contact at sample {int(m.contact.index)} (truth {int(r.data.contact_index)}), threshold "
        f"{float(m.contact.threshold):.2f} σ, σ = {1e9 * float(m.contact.sigma):.2f} nm, nominal "
        f"false-alarm probability {float(m.contact.false_alarm):g}",
        f"fibre transverse stiffness {float(fit.k):.1f} ± {float(fit.k_se):.1f} N/m on samples "
        f"{int(fit.start)}–{int(fit.stop) - 1} (true tangent {r.k_true:.1f} N/m, "
        f"{100 * (float(fit.k) / r.k_true - 1):+.2f} %)",
        f"Monte Carlo over {len(r.mc_stiffness_error)} seeds: contact within 3 samples in "
        f"{100 * np.mean(np.abs(r.mc_contact_error) <= 3):.0f} %, stiffness error "
        f"{100 * np.mean(r.mc_stiffness_error):+.2f} ± {100 * np.std(r.mc_stiffness_error):.2f} %",
    ]
    if r.rendered is not None:
        rr = r.rendered
        lines.append(
            f"rendered images: {rr.n_ok} frames, error rms δy {1e9 * rr.dy_error_rms:.2f} nm, "
            f"δm {1e9 * rr.dm_error_rms:.2f} nm, "
            f"contact {rr.contact_index} (truth {rr.contact_index_true})"
        )
    return lines


RENDERED_COLUMNS = ("frame", "dy_true_um", "dy_um", "dm_true_um", "dm_um", "force_true_mN",
                    "force_mN")


def write_rendered_csv(rendered: RenderedResults, path: str | Path) -> Path:
    """Per rendered frame: true and measured δy, δm (µm) and force (mN)."""
    r = rendered
    rows = [dict(frame=i, dy_true_um=1e6 * r.dy_true[i], dy_um=1e6 * r.dy[i],
                 dm_true_um=1e6 * r.dm_true[i], dm_um=1e6 * r.dm[i],
                 force_true_mN=1e3 * r.force_true[i], force_mN=1e3 * r.force[i])
            for i in range(len(r.dy))]
    return write_table(path, RENDERED_COLUMNS, rows, digits=8)


def _rendered_file(results: Results, out: Path) -> list[Path]:
    if results.rendered is None:
        return []
    return [write_rendered_csv(results.rendered, out / f"{NAME}_rendered.csv")]


def main(quick: bool = False, out: str | Path = ".") -> list[Path]:
    """Run (``quick``: :meth:`Config.quick`), write ``compression.csv``, ``compression.png``
    (and ``compression_rendered.csv`` when the rendered run ran) into ``out``, print the
    summary."""
    return run_and_write(NAME, Config.quick() if quick else Config(), run, write_csv, plot,
                         summary_lines, out, extra=_rendered_file)
