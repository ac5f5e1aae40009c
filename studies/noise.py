"""Static noise, linearity and resolution of the phase method (André et al., Table I, Fig. 6).

Set-up of ``studies/_microscope.py`` (5× objective, 0.69 µm/px, N = 33 code of 40 µm period,
12-bit, 20 fps); every measurement is :func:`hpjax.estimate_phase` on a 1024 px snapshot placed
by the
finders.

1. **Noise model.** Camera noise alone cannot give the published std: its angle/position ratio is
   fixed by the code's geometry, and at the published 2.1 nm it gives ≈ 2× the published
   4.56 µrad (the CRLB says so; see ``calibration`` rows). So the model is camera noise (shot
   noise at an equivalent photon level g electrons/DN + 2 DN read noise) that accounts for the
   whole angle std, plus frame-to-frame stage jitter (a rigid translation) for the rest of x and
   y. Calibration: the CRLB and a pilot run at ``gain_ref`` give the estimator's efficiency
   (std / CRLB); g follows from the shot-noise scaling std ∝ g^(−½) so that the angle std is
   4.56 µrad (the bound at g is then re-evaluated with :func:`hpjax.crlb`); the jitter is
   √(published² − camera²) per axis. Then 100 static frames verify the model.
2. **Linearity**: x over 10 µm and θ over 2π, one frame per position; error = largest residual
   from the best-fit line, as % of the range (published 0.09 % and 0.005 %); also on noise-free
   images (the method's own error).
3. **Resolution**: 5 nm (x) and 10 µrad (θ) square steps, 20 frames per step. A step is resolved
   when its two step means differ by more than 3 standard errors of that difference,
   3·σ·√(2/n) with σ the within-step std and n frames per step; the ratio to σ itself (the
   criterion of ``studies/methods.py``, which is about single frames) is reported too.

``python -m hpjax_studies noise`` or ``hpjax study noise [--quick] [--out DIR]``.
"""

from __future__ import annotations

import dataclasses
import math
import time as _time
from pathlib import Path

import jax
import numpy as np

import hpjax

from . import _microscope as mic
from ._common import figure, progress_bar, run_and_write, save_figure, write_table

NAME = "noise"
PUBLISHED_STD = (1.8, 2.4, 4.56)
"""Table I static std: x (nm), y (nm), θ (µrad)."""
PUBLISHED_LINEARITY = (0.09, 0.005)
"""Linearity error (% of range): over 10 µm, over 2π."""


@dataclasses.dataclass(frozen=True)
class Config:
    """Study parameters. ``calibrate``: run the pilot and derive gain and jitter (else use
    ``gain``/``jitter_nm``, the values of a full run, ``studies/_microscope.py``)."""

    calibrate: bool = True
    gain_ref: float = 0.2  # e⁻/DN of the pilot run
    n_pilot: int = 48  # frames of the pilot run
    gain: float = mic.GAIN  # e⁻/DN when not calibrated
    jitter_nm: tuple[float, float] = mic.JITTER  # stage jitter std x, y (nm), not calibrated
    read_noise: float = mic.READ_NOISE  # DN
    n_static: int = 100  # frames of the static test
    range_um: float = 10.0  # linearity range in x (µm)
    n_linear: int = 21  # positions over range_um
    n_rotation: int = 24  # angles over a turn
    step_nm: float = 5.0  # x step (nm)
    step_urad: float = 10.0  # θ step (µrad)
    n_steps: int = 4  # levels per axis (0, step, 0, step, …)
    step_frames: int = 20  # frames per level
    threshold: float = 3.0  # resolved: |Δ| > threshold × its standard error
    ideal: bool = True  # also measure the noise-free image at every linearity point
    seed: int = 0

    @classmethod
    def quick(cls) -> Config:
        """No pilot (the full run's gain and jitter), 12 static frames, 3 + 3 linearity points
        (noisy and noise-free), two 8-frame levels per axis."""
        return cls(calibrate=False, n_static=12, n_linear=3, n_rotation=3, n_steps=2,
                   step_frames=8)


@dataclasses.dataclass
class Results:
    config: Config
    gain: float
    jitter_nm: tuple[float, float]
    crlb: np.ndarray  # (3,) camera-noise bound at `gain`: x, y (px), θ (rad)
    calibration: dict  # name → value (pilot, efficiency, predictions)
    static: np.ndarray  # (n_static, 3) x, y (nm, about the mean), θ (µrad, about the mean)
    static_std: np.ndarray  # (3,) nm, nm, µrad
    linear: dict  # "x" / "theta" → commanded, measured, residuals, error_pct, ideal_error_pct
    steps: dict  # "x" / "theta" → dict(commanded, measured, plateau, rows)
    wall_s: float


def _std3(poses_px) -> np.ndarray:
    """std of x, y (nm) and θ (µrad) of (n, 3) poses (px, rad)."""
    sd = np.nanstd(poses_px, axis=0, ddof=1)
    return np.array([sd[0] * mic.PIXEL_SIZE * 1e3, sd[1] * mic.PIXEL_SIZE * 1e3, sd[2] * 1e6])


def _line_residual(c, m):
    """Residuals of ``m`` from its least-squares line in ``c`` (NaN where ``m`` is NaN)."""
    ok = np.isfinite(m)
    if ok.sum() < 2:
        return np.full_like(m, np.nan)
    a = np.polyfit(c[ok], m[ok], 1)
    return m - np.polyval(a, c)


def _max_abs(v):
    v = np.abs(np.asarray(v))
    return float(np.max(v)) if np.all(np.isfinite(v)) else math.nan


def _frames(pose, key, n, cam, shape=mic.SHAPE):
    sig = mic.signal(pose, shape)
    return mic.exposures(sig, key, n, cam), sig


def _noise_model(cfg: Config, key, code, cam_of, bar):
    """Section 1: the gain (e⁻/DN), stage jitter (nm, x and y), the camera CRLB at the gain
    (px, px, rad) and the calibration rows (a pilot run when ``cfg.calibrate``)."""
    pose0, calib, eff = mic.pose_at(), {}, None
    if cfg.calibrate:
        cam_ref = cam_of(cfg.gain_ref)
        bound_ref = np.asarray(hpjax.crlb(code, pose0, cam_ref).std[:3])
        frames = mic.exposures(mic.signal(pose0), key, cfg.n_pilot, cam_ref)
        pilot = mic.phase(frames, mic.coarse(frames[0]))
        bar.update(cfg.n_pilot)
        sd_ref = np.nanstd(pilot, axis=0, ddof=1)
        eff = sd_ref / bound_ref
        gain = float(cfg.gain_ref * (sd_ref[2] * 1e6 / PUBLISHED_STD[2]) ** 2)
        calib.update(gain_ref=cfg.gain_ref, n_pilot=cfg.n_pilot,
                     pilot_std_x_nm=sd_ref[0] * mic.PIXEL_SIZE * 1e3,
                     pilot_std_y_nm=sd_ref[1] * mic.PIXEL_SIZE * 1e3,
                     pilot_std_theta_urad=sd_ref[2] * 1e6,
                     efficiency_x=eff[0], efficiency_y=eff[1], efficiency_theta=eff[2])
    else:
        gain = float(cfg.gain)
    bound = np.asarray(hpjax.crlb(code, pose0, cam_of(gain)).std[:3])
    calib.update(gain_e_per_DN=gain, electrons_dot=gain * (mic.BACKGROUND + mic.CONTRAST),
                 electrons_background=gain * mic.BACKGROUND, read_noise_DN=cfg.read_noise,
                 crlb_x_nm=bound[0] * mic.PIXEL_SIZE * 1e3,
                 crlb_y_nm=bound[1] * mic.PIXEL_SIZE * 1e3, crlb_theta_urad=bound[2] * 1e6)
    if eff is None:
        jit = tuple(cfg.jitter_nm)
        calib.update(jitter_x_nm=jit[0], jitter_y_nm=jit[1])
        return gain, jit, bound, calib
    cam_pred = eff * bound * np.array([mic.PIXEL_SIZE * 1e3, mic.PIXEL_SIZE * 1e3, 1e6])
    jit = tuple(float(np.sqrt(max(p**2 - c**2, 0.0)))
                for p, c in zip(PUBLISHED_STD[:2], cam_pred[:2], strict=True))
    # camera noise alone at the mean published position std: its angle std
    pos = np.mean(PUBLISHED_STD[:2])
    calib.update(camera_x_nm=cam_pred[0], camera_y_nm=cam_pred[1],
                 camera_theta_urad=cam_pred[2], jitter_x_nm=jit[0], jitter_y_nm=jit[1],
                 camera_only_theta_urad=cam_pred[2] * pos / np.mean(cam_pred[:2]))
    return gain, jit, bound, calib


def _points(cfg: Config, key, poses, cam, shape, n_keys: int, bar):
    """One noisy frame per pose (and its noise-free image when ``cfg.ideal``) measured; returns
    the next key, the noisy and noise-free (NaN when not measured) poses (n, 3) (px, rad), and
    ``n_keys`` − 1 further keys per pose."""
    n_img = 2 if cfg.ideal else 1
    meas, ideal, extra = [], [], []
    for pose in poses:
        key, k_frame, *more = jax.random.split(key, n_keys + 1)
        fr, sig = _frames(pose, k_frame, 1, cam, shape)
        both = mic.phase(np.stack([fr[0], np.asarray(sig)][:n_img]), mic.coarse(fr[0]))
        meas.append(both[0])
        ideal.append(both[-1] if cfg.ideal else np.full(3, np.nan))
        extra.append(more)
        bar.update(n_img)
    return key, np.array(meas), np.array(ideal), extra


def _line(commanded, measured, ideal, span, scale, unit):
    """Linearity of ``measured`` and ``ideal`` against ``commanded`` (same units, ``span`` the
    range): residuals from the best-fit line and the largest as % of the range; values in the
    table scaled by ``scale`` to ``unit``."""
    res, res_i = _line_residual(commanded, measured), _line_residual(commanded, ideal)
    return dict(commanded=commanded * scale, measured=measured * scale, residual=res * scale,
                ideal_residual=res_i * scale, error_pct=100 * _max_abs(res) / span,
                ideal_error_pct=100 * _max_abs(res_i) / span, unit=unit)


def _linearity(cfg: Config, key, cam, jit, bar):
    """Section 2: x over ``range_um`` (nm) and θ over a turn (µrad), one frame per position."""
    xs_nm = np.linspace(0.0, cfg.range_um * 1e3, cfg.n_linear)
    key, meas, ideal, extra = _points(cfg, key, [mic.pose_at(xn) for xn in xs_nm], cam,
                                      mic.SHAPE, 2, bar)
    m = meas[:, 0] + np.array([mic.jitter(k2, 1, jit)[0, 0] for (k2,) in extra])
    nm = mic.PIXEL_SIZE * 1e3
    linear = dict(x=_line(xs_nm, (m - m[0]) * nm, (ideal[:, 0] - ideal[0, 0]) * nm,
                          cfg.range_um * 1e3, 1.0, "nm"))
    rot_centre = (mic.ROTATION_SHAPE[1] / 2 + 0.31, mic.ROTATION_SHAPE[0] / 2 - 0.27)
    th = 0.01 + 2 * np.pi * np.arange(cfg.n_rotation) / cfg.n_rotation
    poses = [mic.pose_at(0.0, float(t) - 0.01, centre=rot_centre) for t in th]
    key, meas, ideal, _ = _points(cfg, key, poses, cam, mic.ROTATION_SHAPE, 1, bar)
    # measured θ, continuous over the turn (rad): unwrap the error, not θ itself
    m, mi = (np.angle(np.exp(1j * (v[:, 2] - th))) + th for v in (meas, ideal))
    linear["theta"] = _line(th, m, mi, 2 * np.pi, 1e6, "urad")
    return key, linear


def _steps(cfg: Config, key, cam, jit, bar):
    """Section 3: ``step_nm`` (x) and ``step_urad`` (θ) square steps, ``step_frames`` each."""
    steps, nf = {}, cfg.step_frames
    for axis, amp in (("x", cfg.step_nm), ("theta", cfg.step_urad)):
        levels = np.array([amp * (k % 2) for k in range(cfg.n_steps)])
        vals = []
        for lv in levels:
            pose = mic.pose_at(lv, 0.0) if axis == "x" else mic.pose_at(0.0, lv * 1e-6)
            key, k1, k2 = jax.random.split(key, 3)
            fr, _ = _frames(pose, k1, nf, cam)
            est = mic.phase(fr, mic.coarse(fr[0]))
            est[:, :2] += mic.jitter(k2, nf, jit)
            vals.append(est[:, 0] * mic.PIXEL_SIZE * 1e3 if axis == "x" else est[:, 2] * 1e6)
            bar.update(nf)
        vals = np.array(vals)  # (steps, frames), nm or µrad
        vals = vals - np.nanmean(vals[0])
        rows = []
        for j in range(cfg.n_steps - 1):
            delta = float(np.nanmean(vals[j + 1]) - np.nanmean(vals[j]))
            within = float(np.sqrt(0.5 * (np.nanvar(vals[j], ddof=1)
                                          + np.nanvar(vals[j + 1], ddof=1))))
            se = within * np.sqrt(2.0 / nf)
            rows.append(dict(index=j, delta=abs(delta), within_std=within,
                             ratio_std=abs(delta) / within, ratio_se=abs(delta) / se,
                             resolved=bool(abs(delta) > cfg.threshold * se)))
        steps[axis] = dict(commanded=np.repeat(levels, nf), measured=vals.reshape(-1),
                           amplitude=amp, rows=rows, unit="nm" if axis == "x" else "urad",
                           resolved=all(r["resolved"] for r in rows))
    return steps


def run(config: Config, progress: bool | None = None) -> Results:
    """The noise model, the static frames, linearity and steps; ``progress``: a bar of the
    frames measured (None: on a terminal only)."""
    cfg = config
    t0 = _time.perf_counter()
    key = jax.random.key(cfg.seed)
    n_total = ((cfg.n_pilot if cfg.calibrate else 0) + cfg.n_static
               + (2 if cfg.ideal else 1) * (cfg.n_linear + cfg.n_rotation)
               + 2 * cfg.n_steps * cfg.step_frames)

    def cam_of(gain):
        return mic.camera(gain=gain, read_noise=cfg.read_noise)

    with progress_bar(n_total, NAME, "frames", progress) as bar:
        key, sub = jax.random.split(key) if cfg.calibrate else (key, None)
        gain, jit, bound, calib = _noise_model(cfg, sub, mic.code(), cam_of, bar)
        cam = cam_of(gain)
        key, k1, k2 = jax.random.split(key, 3)
        frames = mic.exposures(mic.signal(mic.pose_at()), k1, cfg.n_static, cam)
        st = mic.phase(frames, mic.coarse(frames[0]))
        st[:, :2] += mic.jitter(k2, cfg.n_static, jit)
        bar.update(cfg.n_static)
        key, linear = _linearity(cfg, key, cam, jit, bar)
        steps = _steps(cfg, key, cam, jit, bar)
    static = (st - np.nanmean(st, axis=0)) * np.array([mic.PIXEL_SIZE * 1e3,
                                                        mic.PIXEL_SIZE * 1e3, 1e6])
    return Results(config=cfg, gain=gain, jitter_nm=jit, crlb=bound, calibration=calib,
                   static=static, static_std=_std3(st), linear=linear, steps=steps,
                   wall_s=_time.perf_counter() - t0)


COLUMNS = ("kind", "name", "axis", "index", "commanded", "measured", "residual",
           "ideal_residual", "value", "published", "unit", "ratio", "ratio_se", "resolved")


def write_csv(results: Results, path: str | Path) -> Path:
    """Rows: ``calibration`` (noise model, the unit in the ``name``: gain e⁻/DN, electrons, CRLB
    nm and µrad, pilot efficiency, jitter nm), ``static`` (per axis std vs published),
    ``static_frame``, ``linearity`` (per point: commanded, measured, residuals),
    ``linearity_error`` (% of range, noisy and ideal, vs published), ``step_frame`` and ``step``
    (|Δ| in ``measured``, within-step std in ``value``, ratios, ``resolved`` 0/1). The ``unit``
    column gives the unit of the row's values: nm (x, y), urad (θ) or % of range; ``ratio`` and
    ``ratio_se`` have none."""
    r, path = results, Path(path)
    rows = [dict(kind="calibration", name=k, value=v) for k, v in r.calibration.items()]
    for i, (ax, unit) in enumerate((("x", "nm"), ("y", "nm"), ("theta", "urad"))):
        rows.append(dict(kind="static", axis=ax, value=r.static_std[i], published=PUBLISHED_STD[i],
                         unit=unit, ratio=r.static_std[i] / PUBLISHED_STD[i],
                         index=len(r.static)))
    for j, v in enumerate(r.static):
        for i, ax in enumerate(("x", "y", "theta")):
            rows.append(dict(kind="static_frame", axis=ax, index=j, measured=v[i],
                             unit="nm" if i < 2 else "urad"))
    for k, (ax, lin) in enumerate(r.linear.items()):
        for j in range(len(lin["commanded"])):
            rows.append(dict(kind="linearity", axis=ax, index=j, commanded=lin["commanded"][j],
                             measured=lin["measured"][j], residual=lin["residual"][j],
                             ideal_residual=lin["ideal_residual"][j], unit=lin["unit"]))
        rows.append(dict(kind="linearity_error", name="noisy", axis=ax, value=lin["error_pct"],
                         published=PUBLISHED_LINEARITY[k], unit="% of range",
                         ratio=lin["error_pct"] / PUBLISHED_LINEARITY[k]))
        rows.append(dict(kind="linearity_error", name="ideal", axis=ax,
                         value=lin["ideal_error_pct"], published=PUBLISHED_LINEARITY[k],
                         unit="% of range"))
    for ax, st in r.steps.items():
        for j in range(len(st["commanded"])):
            rows.append(dict(kind="step_frame", axis=ax, index=j, commanded=st["commanded"][j],
                             measured=st["measured"][j], unit=st["unit"]))
        for row in st["rows"]:
            rows.append(dict(kind="step", axis=ax, index=row["index"], commanded=st["amplitude"],
                             measured=row["delta"], value=row["within_std"], unit=st["unit"],
                             ratio=row["ratio_std"], ratio_se=row["ratio_se"],
                             resolved=int(row["resolved"])))
    return write_table(path, COLUMNS, rows, digits=8)


def _pretty(unit: str) -> str:
    return unit.replace("urad", "µrad")


def _noise_free(lin: dict) -> str:
    e = lin["ideal_error_pct"]
    return f"noise-free {e:.2e} %" if np.isfinite(e) else "noise-free images not measured"


def caption(r: Results) -> str:
    c = r.calibration
    return (f"camera: shot noise at {r.gain:.3g} e-/DN ({c['electrons_dot']:.0f} e- at the dots, "
            f"{c['electrons_background']:.0f} e- on the substrate) + {r.config.read_noise:g} DN "
            f"read noise, 12-bit; stage jitter {r.jitter_nm[0]:.2f}/{r.jitter_nm[1]:.2f} nm (x/y); "
            f"camera CRLB {c['crlb_x_nm']:.2f} nm, {c['crlb_theta_urad']:.2f} urad")


def plot(results: Results, path: str | Path) -> Path:
    """Table I / Fig. 6: static scatter, linearity residuals (x, θ), 5 nm and 10 µrad steps."""
    r, path = results, Path(path)
    fig, ax = figure(2, 3, (15, 8))
    s = r.static
    ax[0, 0].plot(s[:, 0], s[:, 1], ".", ms=3)
    ax[0, 0].set(xlabel="x (nm)", ylabel="y (nm)", aspect="equal", title=(
        f"static, {len(s)} frames: {r.static_std[0]:.2f} / {r.static_std[1]:.2f} nm, "
        f"{r.static_std[2]:.2f} µrad\n(published {PUBLISHED_STD[0]} / {PUBLISHED_STD[1]} nm, "
        f"{PUBLISHED_STD[2]} µrad)"))
    ax[1, 0].plot(s[:, 2], ".-", ms=3, lw=0.5)
    ax[1, 0].set(xlabel="frame", ylabel="θ − mean (µrad)", title="static angle")
    for k, (axis, lin) in enumerate(r.linear.items()):
        a = ax[k, 1]
        scale = 1e-3 if axis == "x" else 1e-6
        a.plot(lin["commanded"] * scale, lin["residual"], "o-", ms=3, label="noisy")
        a.plot(lin["commanded"] * scale, lin["ideal_residual"], "s--", ms=3, label="noise-free")
        a.set(xlabel="commanded " + ("x (µm)" if axis == "x" else "θ (rad)"),
              ylabel=f"residual from the line ({_pretty(lin['unit'])})",
              title=(f"linearity {axis}: {lin['error_pct']:.2g} % of range\n("
                     f"{_noise_free(lin)}; published {PUBLISHED_LINEARITY[k]} %)"))
        a.legend(fontsize=8)
    for k, (axis, st) in enumerate(r.steps.items()):
        a = ax[k, 2]
        a.plot(st["measured"], ".", ms=3)
        a.step(np.arange(len(st["commanded"])), st["commanded"], "k-", lw=0.8, where="mid")
        worst = min(row["ratio_se"] for row in st["rows"])
        a.set(xlabel="frame", ylabel=f"{axis} ({_pretty(st['unit'])})", title=(
            f"{st['amplitude']:g} {_pretty(st['unit'])} steps: "
            f"{'resolved' if st['resolved'] else 'NOT resolved'} (worst |Δ|/SE {worst:.1f})"))
    fig.suptitle(caption(r), fontsize=9)
    return save_figure(fig, path)


def summary_lines(results: Results) -> list[str]:
    r = results
    c = r.calibration
    out = [f"noise model: {caption(r)}"]
    if "efficiency_x" in c:
        out.append(f"calibration: pilot at {c['gain_ref']:g} e-/DN, estimator/CRLB = "
                   f"{c['efficiency_x']:.2f} / {c['efficiency_y']:.2f} / "
                   f"{c['efficiency_theta']:.2f} (x/y/theta); camera noise alone at the published "
                   f"position std would give {c['camera_only_theta_urad']:.1f} urad")
    out.append(f"static std: {r.static_std[0]:.2f} nm x, {r.static_std[1]:.2f} nm y, "
               f"{r.static_std[2]:.2f} urad (published 1.8 / 2.4 nm, 4.56 urad)")
    for k, (axis, lin) in enumerate(r.linear.items()):
        out.append(f"linearity {axis}: {lin['error_pct']:.2g} % of range ("
                   f"{_noise_free(lin)}; published {PUBLISHED_LINEARITY[k]} %)")
    for axis, st in r.steps.items():
        worst = min(row["ratio_se"] for row in st["rows"])
        out.append(f"{st['amplitude']:g} {st['unit']} {axis} steps: "
                   f"{'resolved' if st['resolved'] else 'not resolved'} (worst |Δ|/SE {worst:.1f},"
                   f" |Δ|/σ {min(row['ratio_std'] for row in st['rows']):.1f})")
    out.append(f"({r.wall_s:.0f} s)")
    return out


def main(quick: bool = False, out: str | Path = ".") -> list[Path]:
    """Run (``quick``: :meth:`Config.quick`), write ``noise.csv`` and ``noise.png`` into ``out``,
    print the summary."""
    return run_and_write(NAME, Config.quick() if quick else Config(), run, write_csv, plot,
                         summary_lines, out)
