"""Efficiency of detect and refine against the Cramér–Rao bound over code designs (N, pixel period).

For each design — N modules × pixel period p (px per dot period λ; a module is p/2 px) — the
study renders ``n_frames`` noisy images of one HP code at a random sub-pixel position and a
random angle (:func:`hpjax.render_image`), measures each with :func:`hpjax.detect` (the default
pipeline) and refines the first ``n_refine`` detected markers with :func:`hpjax.refine`. Per
cell it reports the std over the frames of the x, y (px) and θ (rad) errors divided by the
bound, the bias (mean error) and the success rates, beside two bounds:

- the **full CRLB** (:func:`hpjax.crlb`: every pixel of the image; pose, pixel size,
  background and contrast unknown), the bound of any unbiased estimator;
- the **confined bound**: the same Fisher information from the pixels of the periodic area
  only (``crlb(..., pixel_weights=...)``: pixels whose centre lies on a module of
  :meth:`hpjax.HPCode.periodic_mask` outside the ID row; finders, their separators, the ID row
  and the background excluded), the best a phase estimator confined to the dot lattice can do.

confined/full is what confining the estimate to the periodic area costs; detect/confined the
phase estimator's own loss; refine/full what is left after the maximum-likelihood fit.

Camera: that of the sizing study — 12-bit, white Gaussian read noise std 650 DN, contrast
2000 DN on a 1048 DN background, Gaussian PSF σ 1 px, pixel size 1 (the code's λ is p px),
3×3-node pixel quadrature. The image is the smallest multiple of 8 px holding the code rotated
by 45° with detect's snapshot margin (a module each side, one more for the coarse angle) and
8 px more each side. A cell is not measured (NaN, with the reason in the ``note`` column) when
that snapshot exceeds detect's largest (1024 px: N = 33 and 41 at 48 px) or the image
exceeds ``max_image`` px; a cell whose code detect measures in fewer than ``min_success`` of
the frames gets NaN ratios with the success rate in ``note``.

detect runs with its defaults except ``snapshot``, fixed per cell at the size its default
picks for the code at 45° (the largest it picks at any angle): one compilation per cell
instead of one per angle range. A frame counts as detected when a marker lies within 1 px of
the truth with status "ok" or "id-uncertain". refine fits the detected marker (an
"id-uncertain" one with its ID unknown, ``id = −1``: the ID modules are then left out of the
fit) with the PSF σ fixed (the bound's parameters); a refined frame counts when refine reports
"converged". refine's crop follows the code's angle, so each angle would compile anew: the
frames to refine are laid side by side in one image, ``refine_batch`` tiles of the frame's
size (the noise of each pixel is independent, so a tile is the frame itself; each marker's
crop stays inside its tile), and refined by one call: one vmapped solve of one crop size.

``python -m hpjax_studies efficiency`` or ``hpjax study efficiency [--quick] [--out DIR]``.
"""

from __future__ import annotations

import dataclasses
import math
import time as _time
from pathlib import Path

import jax
import numpy as np

import hpjax
from hpjax.estimate._detect import standard_snapshot_size

from ._common import figure, progress_bar, run_and_write, save_figure, write_table

NAME = "efficiency"
AXES = ("x", "y", "theta")
MAX_SNAPSHOT = 1024
"""Largest snapshot side (px) detect's fine estimator uses."""


@dataclasses.dataclass(frozen=True)
class Config:
    """Study parameters (px, rad, DN). ``cells``: explicit (N, pixel period) pairs, in place of
    the grid ``n_modules`` × ``pixel_periods``; ``n_refine``: frames refined per cell (the
    first detected), ``refine_batch`` of them per :func:`hpjax.refine` call; ``n_crlb``: poses
    the bounds are averaged over; ``position_range``: ± px about the image centre."""

    n_modules: tuple[int, ...] = (17, 21, 25, 33, 41)
    pixel_periods: tuple[float, ...] = (4.0, 5.0, 8.0, 12.0, 16.0, 24.0, 32.0, 48.0)
    cells: tuple[tuple[int, float], ...] | None = None
    n_frames: int = 40
    n_refine: int = 8
    refine_batch: int = 8
    n_crlb: int = 2
    marker_id: int = 1
    position_range: float = 0.5
    psf_sigma: float = 1.0
    quadrature: int = 3
    background: float = 1048.0
    contrast: float = 2000.0
    noise_std: float = 650.0
    bits: int = 12
    max_image: int = 1088
    min_success: float = 0.5
    seed: int = 0

    @classmethod
    def quick(cls) -> Config:
        """N = 33 at 8 px (16 frames, 8 refined) and N = 41 at 48 px (beyond detect's largest
        snapshot: reported, not run)."""
        return cls(cells=((33, 8.0), (41, 48.0)), n_frames=16, n_refine=8)

    def grid(self) -> tuple[tuple[int, float], ...]:
        if self.cells is not None:
            return tuple((int(n), float(p)) for n, p in self.cells)
        return tuple((int(n), float(p)) for n in self.n_modules for p in self.pixel_periods)

    def camera(self, side: int) -> hpjax.Camera:
        return hpjax.Camera((side, side), pixel_size=1.0, psf_sigma=self.psf_sigma,
                            background=self.background, contrast=self.contrast,
                            quadrature=self.quadrature, read_noise=self.noise_std,
                            bits=self.bits)

    def condition(self) -> str:
        return (f"12-bit, white Gaussian read noise std {self.noise_std:g} DN, contrast "
                f"{self.contrast:g} DN, background {self.background:g} DN, PSF σ "
                f"{self.psf_sigma:g} px; random position (± {self.position_range:g} px) and "
                f"angle; {self.n_frames} frames a cell, refine on {self.n_refine}")


def detect_snapshot(n_modules: int, pixel_period: float) -> float:
    """The snapshot side (px) detect needs for the code rotated by 45° (its margin rule)."""
    return ((n_modules + 2) * math.sqrt(2) + 1) * pixel_period / 2


def image_side(n_modules: int, pixel_period: float) -> int:
    """Image side (px): the 45° snapshot + 8 px each side, up to a multiple of 8."""
    return int(8 * math.ceil((detect_snapshot(n_modules, pixel_period) + 16) / 8))


def impossible(cfg: Config, n_modules: int, pixel_period: float) -> str:
    """Why a cell is not measured ('' when it is)."""
    snap = detect_snapshot(n_modules, pixel_period)
    if snap > MAX_SNAPSHOT:
        return (f"the code rotated by 45° needs a {snap:.0f} px snapshot, beyond detect's "
                f"largest ({MAX_SNAPSHOT} px)")
    side = image_side(n_modules, pixel_period)
    if side > cfg.max_image:
        return f"image {side} px over the cap max_image = {cfg.max_image} px"
    return ""


def periodic_weights(code: hpjax.HPCode, pose: hpjax.Pose, shape) -> np.ndarray:
    """0/1 (H, W): pixels whose centre lies on a module of the periodic area (the code square
    less the finders with their separators and less the ID row, row 0), at ``pose``, pixel
    size 1 (``code.period`` in px)."""
    rows, cols = np.indices(shape)
    u, v = pose.to_code(cols.astype(float), rows.astype(float), 1.0)
    half = code.n_modules / 2
    c = np.floor(np.asarray(u) / code.module_size + half).astype(int)
    r = np.floor(np.asarray(v) / code.module_size + half).astype(int)
    inside = (r >= 1) & (r < code.n_modules) & (c >= 0) & (c < code.n_modules)
    mask = code.periodic_mask()
    out = np.zeros(shape)
    out[inside] = mask[r[inside], c[inside]]
    return out


@dataclasses.dataclass
class Cell:
    """One design's measurements: errors (frames, 3) in px, px, rad (NaN rows where the frame
    failed), the bounds (3,) and why it was not measured (``note``)."""

    n_modules: int
    pixel_period: float
    image_px: int
    err_detect: np.ndarray
    err_refine: np.ndarray
    crlb: np.ndarray
    confined: np.ndarray
    note: str = ""
    seconds: float = 0.0


def _error(pose, truth) -> np.ndarray:
    d = np.array([float(pose.x) - float(truth.x), float(pose.y) - float(truth.y),
                  float(pose.theta) - float(truth.theta)])
    d[2] = float(np.angle(np.exp(1j * d[2])))
    return d


def _truths(cfg: Config, side: int, key) -> list[hpjax.Pose]:
    u = np.asarray(jax.random.uniform(key, (cfg.n_frames, 3), minval=-1.0, maxval=1.0))
    return [hpjax.Pose(side / 2 + cfg.position_range * a, side / 2 + cfg.position_range * b,
                       math.pi * c) for a, b, c in u]


def _found(markers, truth):
    near = [m for m in markers if m.status in ("ok", "id-uncertain")
            and math.hypot(float(m.pose.x) - float(truth.x), float(m.pose.y) - float(truth.y)) < 1]
    return near[0] if len(near) == 1 else None


def _refine_tiled(cfg: Config, code, frames, side: int) -> np.ndarray:
    """refine's errors (k, 3) of ``frames`` [(image, marker, truth)], ``refine_batch`` at a
    time: the frames side by side in one image (tiles of ``side`` px; each marker's crop stays
    in its tile), so one vmapped, compiled solve (a crop of the largest rotated code) serves
    them all instead of one compilation per angle. NaN rows: not converged."""
    out = []
    for j in range(0, len(frames), cfg.refine_batch):
        part = frames[j:j + cfg.refine_batch]
        k = cfg.refine_batch  # a fixed mosaic: the same compiled solve for every chunk
        mosaic = np.full((side, k * side), cfg.background)
        starts = []
        for t, (img, m, _) in enumerate(part):
            mosaic[:, t * side:(t + 1) * side] = img
            start = m if m.ok else dataclasses.replace(m, status="ok", id=-1)  # ID unknown
            starts.append(dataclasses.replace(start, pose=hpjax.Pose(
                float(m.pose.x) + t * side, float(m.pose.y), float(m.pose.theta))))
        cam = dataclasses.replace(cfg.camera(side), shape=(side, k * side))
        fits = hpjax.refine(mosaic, starts, cam, fit_psf=False)
        for t, (r, (_, _, truth)) in enumerate(zip(fits, part, strict=True)):
            ok = r.quality.get("refine_status") == "converged"
            pose = hpjax.Pose(float(r.pose.x) - t * side, float(r.pose.y), float(r.pose.theta))
            out.append(_error(pose, truth) if ok else np.full(3, np.nan))
    return np.array(out).reshape(-1, 3)


def _bounds(cfg: Config, code, truths, cam):
    """Mean full and confined bounds (3,) over the first ``n_crlb`` poses."""
    sub = truths[:cfg.n_crlb]
    poses = hpjax.Pose(*(np.array([float(getattr(t, f)) for t in sub]) for f in AXES))
    weights = np.stack([periodic_weights(code, t, cam.shape) for t in sub])
    full = np.asarray(hpjax.crlb(code, poses, cam).std[:, :3]).mean(axis=0)
    confined = np.asarray(hpjax.crlb(code, poses, cam, pixel_weights=weights).std[:, :3])
    return full, confined.mean(axis=0)


def measure_cell(cfg: Config, n_modules: int, pixel_period: float, key) -> Cell:
    """Render, detect, refine and bound one design (see the module docstring)."""
    t0 = _time.perf_counter()
    side = image_side(n_modules, pixel_period)
    nan3 = np.full(3, np.nan)
    empty = np.full((cfg.n_frames, 3), np.nan)
    note = impossible(cfg, n_modules, pixel_period)
    if note:
        return Cell(n_modules, pixel_period, side, empty, empty.copy(), nan3, nan3, note)
    code = hpjax.HPCode(n_modules, pixel_period, cfg.marker_id % 2 ** hpjax.HPCode(
        n_modules).id_bits)
    cam = cfg.camera(side)
    snapshot = standard_snapshot_size(detect_snapshot(n_modules, pixel_period))
    kp, kn = jax.random.split(key)
    truths = _truths(cfg, side, kp)
    keys = jax.random.split(kn, cfg.n_frames)
    e_det, e_ref = empty.copy(), empty.copy()
    to_refine, rows = [], []
    for i, (truth, k) in enumerate(zip(truths, keys, strict=True)):
        img = np.asarray(hpjax.render_image(code, truth, cam, key=k))
        m = _found(hpjax.detect(img, period=pixel_period, snapshot=snapshot), truth)
        if m is None:
            continue
        e_det[i] = _error(m.pose, truth)
        if len(to_refine) < cfg.n_refine:
            to_refine.append((img, m, truth))
            rows.append(i)
    if to_refine:
        e_ref[rows] = _refine_tiled(cfg, code, to_refine, side)
    full, confined = _bounds(cfg, code, truths, cam)
    ok = np.isfinite(e_det[:, 0])
    if ok.sum() < max(3, cfg.min_success * cfg.n_frames):
        note = f"detect measured the code in {int(ok.sum())} of {cfg.n_frames} frames"
    return Cell(n_modules, pixel_period, side, e_det, e_ref, full, confined, note,
                _time.perf_counter() - t0)


@dataclasses.dataclass
class Results:
    config: Config
    cells: list[Cell]
    seconds: float


def run(config: Config, progress: bool | None = None) -> Results:
    """Every cell of the grid in turn (``progress``: a bar of the cells; None: on a
    terminal only)."""
    t0 = _time.perf_counter()
    key = jax.random.key(config.seed)
    cells = []
    grid = config.grid()
    with progress_bar(len(grid), NAME, "cells", progress) as bar:
        for n, p in grid:
            cells.append(measure_cell(config, n, p, jax.random.fold_in(
                key, 1000 * n + int(round(4 * p)))))
            bar.update(1)
    return Results(config, cells, _time.perf_counter() - t0)


def _stats(err: np.ndarray):
    """Count, std (ddof 1) and mean of the finite rows of ``err`` (frames, 3)."""
    e = err[np.isfinite(err[:, 0])]
    if len(e) < 2:
        return len(e), np.full(3, np.nan), np.full(3, np.nan)
    return len(e), e.std(axis=0, ddof=1), e.mean(axis=0)


COLUMNS = (("n_modules", "pixel_period_px", "image_px", "n_frames", "n_detected", "n_refine",
            "n_refined")
           + tuple(f"{s}_ratio_{a}" for s in ("detect", "refine", "confined") for a in AXES)
           + ("crlb_x_px", "crlb_y_px", "crlb_theta_rad", "confined_x_px", "confined_y_px",
              "confined_theta_rad")
           + tuple(f"{s}_{q}_{a}" for s in ("detect", "refine") for q in ("std", "bias")
                   for a in AXES)
           + ("seconds", "note", "condition"))


def table(results: Results) -> list[dict]:
    """One row per cell: counts, ratios (std over frames ÷ full CRLB; confined: the confined
    bound ÷ the full one), bounds, stds and biases (px, px, rad), the note."""
    cfg = results.config
    rows = []
    for c in results.cells:
        n_det, sd_d, bias_d = _stats(c.err_detect)
        n_ref, sd_r, bias_r = _stats(c.err_refine)
        measured = not c.note
        row = dict(n_modules=c.n_modules, pixel_period_px=c.pixel_period, image_px=c.image_px,
                   n_frames=cfg.n_frames, n_detected=n_det, n_refined=n_ref,
                   n_refine=min(cfg.n_refine, n_det), seconds=c.seconds, note=c.note,
                   condition=cfg.condition())
        for i, a in enumerate(AXES):
            unit = "rad" if a == "theta" else "px"
            row[f"crlb_{a}_{unit}"] = c.crlb[i]
            row[f"confined_{a}_{unit}"] = c.confined[i]
            row[f"confined_ratio_{a}"] = c.confined[i] / c.crlb[i]
            row[f"detect_ratio_{a}"] = sd_d[i] / c.crlb[i] if measured else math.nan
            row[f"refine_ratio_{a}"] = (sd_r[i] / c.crlb[i] if measured and n_ref >= 3
                                        else math.nan)
            for s, sd, bias in (("detect", sd_d, bias_d), ("refine", sd_r, bias_r)):
                row[f"{s}_std_{a}"], row[f"{s}_bias_{a}"] = sd[i], bias[i]
        rows.append(row)
    return rows


def write_csv(results: Results, path: str | Path) -> Path:
    """One row per cell (see :func:`table`); empty cells where a value is NaN."""
    return write_table(Path(path), COLUMNS, table(results), digits=5)


def _axes_values(rows):
    ns = sorted({r["n_modules"] for r in rows})
    ps = sorted({r["pixel_period_px"] for r in rows})
    return ns, ps


def _panel(ax, rows, name, title, vmax):
    from matplotlib.patches import Rectangle

    ns, ps = _axes_values(rows)
    grid = np.full((len(ns), len(ps)), np.nan)
    for r in rows:
        grid[ns.index(r["n_modules"]), ps.index(r["pixel_period_px"])] = r[name]
    import matplotlib as mpl

    cmap = mpl.colormaps["viridis_r"].copy()
    cmap.set_bad("0.85")
    im = ax.imshow(np.ma.masked_invalid(grid), cmap=cmap, vmin=1.0, vmax=vmax, origin="lower",
                   aspect="auto")
    for i in range(len(ns)):
        for j in range(len(ps)):
            v = grid[i, j]
            if np.isfinite(v):
                ax.text(j, i, f"{v:.2f}", ha="center", va="center", fontsize=7,
                        color="white" if v > 1 + 0.6 * (vmax - 1) else "black")
            else:
                ax.add_patch(Rectangle((j - 0.5, i - 0.5), 1, 1, fill=False, hatch="///",
                                       edgecolor="0.55", lw=0))
    ax.set_xticks(range(len(ps)), [f"{p:g}" for p in ps])
    ax.set_yticks(range(len(ns)), [str(n) for n in ns])
    ax.set(xlabel="pixel period (px)", ylabel="N (modules)", title=title)
    return im


def plot(results: Results, path: str | Path) -> Path:
    """Heat maps: detect/CRLB, refine/CRLB and confined/full bound, for x, y and θ; each cell
    annotated; grey hatched: not measured (see the CSV's note)."""
    rows = table(results)
    fig, axes = figure(3, 3, (15, 11), squeeze=False)
    for k, a in enumerate(AXES):
        sym = "θ" if a == "theta" else a
        for j, (stage, label, vmax) in enumerate((
                ("detect", "detect std / CRLB", 3.0), ("refine", "refine std / CRLB", 3.0),
                ("confined", "confined bound / full CRLB", 3.0))):
            im = _panel(axes[k, j], rows, f"{stage}_ratio_{a}", f"{label}, {sym}", vmax)
            fig.colorbar(im, ax=axes[k, j], shrink=0.85)
    fig.suptitle(f"{results.config.condition()}; grey hatched: not measured (reason in "
                 f"{NAME}.csv)", fontsize=9)
    return save_figure(fig, path)


def summary_lines(results: Results) -> list[str]:
    out = [f"{'N':>3} {'p px':>5} {'img':>5} | detect/CRLB x y θ | refine/CRLB x y θ | "
           f"confined/full x y θ | detected, refined"]
    def three(r, s):
        return " ".join(f"{r[f'{s}_ratio_{a}']:4.2f}" for a in AXES)

    for r in table(results):
        line = (f"{r['n_modules']:3d} {r['pixel_period_px']:5g} {r['image_px']:5d} | "
                f"{three(r, 'detect')}    | {three(r, 'refine')}    | "
                f"{three(r, 'confined')}      | "
                f"{r['n_detected']}/{r['n_frames']}, {r['n_refined']}/{r['n_refine']}")
        if r["note"]:
            line += f"  ({r['note']})"
        out.append(line)
    out.append(f"wall time {results.seconds:.0f} s")
    return out


def main(quick: bool = False, out: str | Path = ".") -> list[Path]:
    """Run (``quick``: :meth:`Config.quick`), write ``efficiency.csv`` and ``efficiency.png``
    into ``out``, print the table."""
    return run_and_write(NAME, Config.quick() if quick else Config(), run, write_csv, plot,
                         summary_lines, out)
