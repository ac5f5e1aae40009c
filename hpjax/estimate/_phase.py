"""The fine phase estimator: pose of an HP code from the phases of its dot lattice.

André et al., "Robust phase-based decoding for absolute (X, Y, Θ) positioning by vision",
IEEE T-ASE 2022 (and IJCV 2022): the dot lattice gives spectral peaks at its two fundamental
frequencies k_u, k_v; a Gaussian band-pass around each, an inverse FFT and a least-squares plane
fit of the unwrapped phase give the lattice's sub-pixel position and angle. This implementation
also uses the two diagonal peaks k_u ± k_v, refines each peak frequency from its phase plane and
re-centres the band-pass on it (a band-pass centred exactly on the peak leaves the phase of a
real local amplitude undistorted) and weights the fit by the field power. The centre then comes
from the snapshot apodised by a mask of the periodic area that is point-symmetric about the code
centre, placed from the frequency passes' pose: the Fourier transform of a real scene that is
point-symmetric about c is e^(−i k·c) times a real function at every frequency k, so the phases
of the masked snapshot's transform at the lattice frequencies give c without any bias from the
asymmetric content (corner finder, ID) or from the band-pass.

Everything here is pure, static-shaped JAX: ``estimate`` is jit-compiled, vmapped over a batch
and differentiable with respect to the snapshot pixels.
"""

from __future__ import annotations

import dataclasses
import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float, Int

from .._pose import Pose, wrap_angle
from ..layout import FINDER_SIZE

# status codes of an estimate (per batch element)
OK = 0
WEAK_PEAK = 1
BAD_FIT = 2
NON_FINITE = 3
PERIOD_RANGE = 4
STATUS_NAMES = {
    OK: "ok",
    WEAK_PEAK: "weak-signal",
    BAD_FIT: "fit-residual",
    NON_FINITE: "non-finite",
    PERIOD_RANGE: "period-range",
}

# snapshots per vmapped chunk of a batch
_CHUNK = 8
# smallest spectral window (bins): at large periods the grid of S/W px must still sample the
# snapshot's disc edge finely
_MIN_CROP = 32

# Gauss–Newton steps of a plane fit: from the rough lattice (first frequency pass), and from
# a previous pass's frequencies (later passes: one step gives the same poses to 2 digits on
# ideal 4…12 px and noisy 8 px sets as three)
_FIRST_STEPS = 3
_LATER_STEPS = 1

# lattice components used: k = m·k_u + n·k_v
_COMPONENTS = ((1, 0), (0, 1), (1, 1), (1, -1))


class EstimatorConfig(eqx.Module):
    """Static options of the fine estimator.

    Attributes
    ----------
    window : apodisation of the snapshot for the frequency passes: "tukey" (radial, flat core,
        keeps the lever arm for the angle) or "hann".
    bandwidth : σ of the Gaussian band-pass, as a fraction of the fundamental frequency |k|.
    diagonals : also use the diagonal peaks k_u ± k_v (≈ 1.2× instead of 1.4× the CRLB).
    iterations : band-pass re-centring iterations per pass (each fits the planes by
        Gauss–Newton steps: three, and one for the last fit of every pass after the first).
    passes : passes with a Hann window and fit weights masked to the periodic area (the first
        placed from the rough pose, later ones from the previous pass); they give the lattice
        frequencies (angle, period) and a centre.
    first_pass_diagonals : the first of several frequency passes fits the diagonal peaks too
        (with ``diagonals``). False (the default): it fits the two fundamentals alone and the
        next pass starts the diagonals from them — the same poses at two thirds of the pass's
        cost where the fundamentals are strong; True for small noisy snapshots (the sizing
        study's 9 × 9 dot patch at 650 DN noise: one angle 3° off in 100 without).
    symmetric_passes : passes that re-measure only the centre, from the phases of the
        snapshot's Fourier transform at the lattice frequencies (fixed by the frequency passes)
        after apodisation by the point-symmetric mask placed at the current centre (removes the
        bias of asymmetric content: the corner finder, ID gaps). None:
        :func:`symmetric_pass_count` — one when the snapshot spans at least 12 periods, else
        two (each costs the mask on the full snapshot and a matrix product, S²·2P multiply-adds
        for P lattice components).
    border_margin : modules excluded along the code border (the ID row and its mirror).
    blur_margin : pixels added to the border margins (the PSF spreads the ID row by a few px).
    id_margin : extra modules excluded on the ID-row side only, in the frequency passes.
    corner_margin : modules excluded around the 8×8 finder corners (all four, for symmetry).
    taper : width (modules) of the mask's soft edges.
    symmetric_border, symmetric_corner, symmetric_taper : the same for the symmetric passes'
        mask (None: as above). Its edges are smooth (C³), so its pixel samples keep the mask's
        symmetry; its border (with ``blur_margin``) keeps the ID row and its mirror out.
    symmetric_corner_blur : pixels added to the symmetric mask's corner margins (the PSF
        spreads the finders' edges into the mask's taper: without it, 2e-5 px std of the
        centre at 4 px periods and σ_PSF = 1 px; with 1 px, 4e-6 px).
    symmetric_side_border : border (modules) of the symmetric mask at the two sides that carry
        no ID (None: ``symmetric_border``). At 0 the mask ends at the code's edge (a negative
        border reaches into the background: ≈ 2 % less noise on isolated codes, but a neighbouring
        code a module away then biases the centre by ≈ 1e-3 px).
    symmetric_mask : corners the symmetric mask removes: "all" four 8×8 corners, or "pair" —
        only the corner finder and its mirror, keeping the right and bottom finders (each
        other's mirror image): ≈ 5 % less noise in x, y, but the finders' sharp edges bias the
        centre by up to 1e-3 px at 5 px periods (0.3 % of a period), so not the default.
    slope_corners : corners removed in the frequency passes: "finders" (the three finders; the
        bottom-right corner is plain dots and lengthens the lever arm for θ) or "all".
    layout : "hp" (an HP code: finders, ID row) or "patch" (a finder-less dot patch of N
        modules: the masks are the whole N×N square, 50 % on its edge, with no corner, ID or
        blur margin, whatever N; the symmetric mask's edge moves out by
        −``symmetric_side_border`` modules on all four sides).
    band_window : side (bins) of the spectral window inverse-transformed around each peak
        (None: sized from the rough period by :func:`crop_size`).
    symmetric_window : side (px) of the square around the centre on which the symmetric passes
        evaluate their mask and sum (None: the whole snapshot, or sized from concrete rough
        periods by :func:`symmetric_window_size`: the mask's reach for periods up to 1.25×
        the largest). Smaller than the snapshot, it bounds the period the passes can serve: a
        measured period beyond it gets status "period-range" instead of a clipped mask.
    crop_sigmas : half-width of that window in band-pass σ, when sized from the period.
    first_pass_sigmas : half-width (band-pass σ) of the central part of the window that the first
        of several frequency passes inverse-transforms (None: the whole window). That pass only
        places the masks and band-passes of the next one: from ±1 σ (W = 27 instead of 72 at
        S = 256, 8 px) the poses are the same to 1e-9 px on ideal images and to the printed
        digits on noisy ones, for rough poses up to 0.7 px, 6° and 10 % of the period off,
        at ≈ 85 % of the time. None for small, very noisy snapshots: on the sizing study's
        9 × 9 dot patch at 650 DN (W = 32, 12 bins at ±1 σ) one estimate in 400 failed.
    search_radius : radius of the spectral peak search around the rough lattice frequency, as
        a fraction of it (0: no search, start from the rough period and angle — for small,
        noisy snapshots whose rough pose is good: a noise peak can win the search there).
    min_peak : smallest accepted fraction of the snapshot's AC energy in the fundamental band.
    max_residual : largest accepted weighted rms phase residual of a plane fit (rad).
    """

    window: str = eqx.field(static=True, default="tukey")
    bandwidth: float = eqx.field(static=True, default=0.3)
    diagonals: bool = eqx.field(static=True, default=True)
    iterations: int = eqx.field(static=True, default=1)  # ≥ 1
    passes: int = eqx.field(static=True, default=2)
    first_pass_diagonals: bool = eqx.field(static=True, default=False)
    symmetric_passes: int | None = eqx.field(static=True, default=None)
    border_margin: float = eqx.field(static=True, default=1.0)
    blur_margin: float = eqx.field(static=True, default=2.0)
    id_margin: float = eqx.field(static=True, default=2.0)
    corner_margin: float = eqx.field(static=True, default=1.0)
    taper: float = eqx.field(static=True, default=1.0)
    symmetric_border: float | None = eqx.field(static=True, default=1.5)
    symmetric_corner: float | None = eqx.field(static=True, default=0.0)
    symmetric_corner_blur: float = eqx.field(static=True, default=1.0)
    symmetric_taper: float | None = eqx.field(static=True, default=1.0)
    symmetric_side_border: float | None = eqx.field(static=True, default=0.0)
    symmetric_mask: str = eqx.field(static=True, default="all")
    slope_corners: str = eqx.field(static=True, default="finders")
    layout: str = eqx.field(static=True, default="hp")
    band_window: int | None = eqx.field(static=True, default=None)
    symmetric_window: int | None = eqx.field(static=True, default=None)
    crop_sigmas: float = eqx.field(static=True, default=3.0)
    first_pass_sigmas: float | None = eqx.field(static=True, default=1.0)
    search_radius: float = eqx.field(static=True, default=0.25)
    min_peak: float = eqx.field(static=True, default=1e-3)
    max_residual: float = eqx.field(static=True, default=1.0)

    def __check_init__(self):
        for name, allowed in (("window", ("tukey", "hann")), ("symmetric_mask", ("all", "pair")),
                              ("slope_corners", ("finders", "all")),
                              ("layout", ("hp", "patch"))):
            if getattr(self, name) not in allowed:
                raise ValueError(f"EstimatorConfig.{name} must be one of {allowed}, got "
                                 f"{getattr(self, name)!r}")
        if self.iterations < 1:
            raise ValueError(f"EstimatorConfig.iterations must be ≥ 1, got {self.iterations}")
        if self.first_pass_sigmas is not None and not self.first_pass_sigmas > 0:
            raise ValueError(f"EstimatorConfig.first_pass_sigmas must be > 0, got "
                             f"{self.first_pass_sigmas}")
        if self.band_window is not None and self.band_window < 8:
            raise ValueError(f"EstimatorConfig.band_window must be ≥ 8 bins, got "
                             f"{self.band_window}")
        if self.symmetric_window is not None and (self.symmetric_window < 16
                                                  or self.symmetric_window % 2):
            raise ValueError(f"EstimatorConfig.symmetric_window must be an even size ≥ 16 px, "
                             f"got {self.symmetric_window}")


class PhaseEstimate(eqx.Module):
    """Result of :func:`estimate` (batched like its input).

    Attributes
    ----------
    pose : pose of the code centre in snapshot pixel coordinates (px, rad).
    pixel_period : lattice period (px), mean of both directions.
    period_u, period_v : period (px) along each lattice direction.
    theta_u, theta_v : angle (rad) of each direction (θ_v measured from +v, so both ≈ θ).
    non_orthogonality : angle(k_v) − angle(k_u) − π/2 (rad).
    peak_power : fraction of the snapshot's AC spectral energy in the fundamental bands.
    residual_rms : the larger weighted rms phase residual of the two fundamentals' plane fits
        (rad).
    status : 0 when ok, else a code of ``STATUS_NAMES``.
    """

    pose: Pose
    pixel_period: Float[Array, "*batch"]
    period_u: Float[Array, "*batch"]
    period_v: Float[Array, "*batch"]
    theta_u: Float[Array, "*batch"]
    theta_v: Float[Array, "*batch"]
    non_orthogonality: Float[Array, "*batch"]
    peak_power: Float[Array, "*batch"]
    residual_rms: Float[Array, "*batch"]
    status: Int[Array, "*batch"]


def _smooth_step(t):
    """0 for t ≤ −½, 1 for t ≥ ½, C¹-smooth in between."""
    t = jnp.clip(t + 0.5, 0.0, 1.0)
    return t * t * (3 - 2 * t)


def _mask_margins(n_modules: int, config: EstimatorConfig, symmetric: bool):
    """The "hp" mask's margin factor and its taper, border, corner and side margins (modules)
    for one kind of pass (the symmetric passes' own fields where set)."""
    # small codes (N < 33) are mostly finders: shrink the margins so some area is left
    shrink = min(1.0, max(0.25, (n_modules - 17) / 16))
    taper, border, corner = config.taper, config.border_margin, config.corner_margin
    side = border
    if symmetric:
        if config.symmetric_taper is not None:
            taper = config.symmetric_taper
        if config.symmetric_border is not None:
            border = config.symmetric_border
        if config.symmetric_corner is not None:
            corner = config.symmetric_corner
        side = border if config.symmetric_side_border is None else config.symmetric_side_border
    return shrink, taper, border, corner, side


def periodic_area_weight(u, v, n_modules: int, config: EstimatorConfig, symmetric=False,
                         module_px=None):
    """Soft mask (0…1) of the periodic area at code-frame points (u, v) in module units.

    Frequency passes (``symmetric=False``): the code square less a border (and the ID row's
    extra margin) less the three finder corners (8×8 modules with their separators); the
    bottom-right corner holds plain dots and stays (see ``slope_corners``).

    Symmetric passes: a mask that is point-symmetric about the code centre and covers only
    point-symmetric content: the code square less the ID row and its mirror (the last row) and
    less all four corners (or, with ``symmetric_mask="pair"``, only the corner finder and its
    mirror: the right and bottom finders are each other's mirror image). The sides carry no ID
    and need no border. ``module_px``: the module size (px), for ``blur_margin`` and
    ``symmetric_corner_blur``.
    For N < 33 the margins and taper shrink (down to ¼ at N = 17) so that some area is left.

    ``config.layout == "patch"`` (a finder-less dot patch): the whole N×N square in both kinds
    of pass, 50 % on its edge, with a taper of ``taper`` (``symmetric_taper``) modules; the
    symmetric mask's 50 % edge lies −``symmetric_side_border`` modules outside the square.
    """
    half = n_modules / 2
    if config.layout == "patch":
        tw = config.taper
        step = _smooth_step
        if symmetric:
            tw = tw if config.symmetric_taper is None else config.symmetric_taper
            step = _septic_step
            # a negative side border reaches into the background (all four sides: no ID)
            half = half - (config.symmetric_side_border or 0.0)
        inv_tw = 1 / tw
        return step((half - jnp.abs(u)) * inv_tw) * step((half - jnp.abs(v)) * inv_tw)
    shrink, taper, border, corner, side = _mask_margins(n_modules, config, symmetric)
    step = _septic_step if symmetric else _smooth_step
    blur = 0.0 if module_px is None else config.blur_margin / module_px
    # the blur of the ID row reaches a fixed distance in pixels; the sides carry no ID
    side_blur = blur if not symmetric or config.symmetric_side_border is None else 0.0
    tw = taper * shrink
    inv_tw = 1 / tw
    inner_v = half - (border + blur) * shrink - tw / 2
    inner_u = half - (side + side_blur) * shrink - tw / 2
    if not (symmetric and config.symmetric_mask == "all"):
        body = step((inner_u - jnp.abs(u)) * inv_tw) * step((inner_v - jnp.abs(v)) * inv_tw)
    if not symmetric and config.id_margin:  # the ID row (v < 0) only: slopes need no symmetry
        body = body * step((inner_v - config.id_margin + v) * inv_tw)
    if symmetric and module_px is not None:
        corner = corner + config.symmetric_corner_blur / module_px
    corner_edge = jnp.maximum(half - (FINDER_SIZE + 1) - corner * shrink - tw / 2, 1.0)
    if symmetric and config.symmetric_mask == "all":  # four corners: 2 steps, not 4
        au, av = jnp.abs(u), jnp.abs(v)
        if _edges_apart(n_modules, config):
            # each axis's body edge (near inner) and corner edge (near corner_edge) lie more
            # than two step supports apart: one step per axis, at the nearer edge, gives both
            # (the other is exactly 1 there) — the same values, at half the cost on the
            # symmetric passes' full-size mask
            def edges(a, inner):
                near = a < 0.5 * (inner + corner_edge)
                t = step(jnp.where(near, (a - corner_edge) * inv_tw, (inner - a) * inv_tw))
                return jnp.where(near, 1.0, t), jnp.where(near, t, 1.0)

            body_u, corner_u = edges(au, inner_u)
            body_v, corner_v = edges(av, inner_v)
            return body_u * body_v * (1 - corner_u * corner_v)
        body = step((inner_u - au) * inv_tw) * step((inner_v - av) * inv_tw)
        return body * (1 - step((au - corner_edge) * inv_tw) * step((av - corner_edge) * inv_tw))
    u_neg, u_pos = step((-u - corner_edge) * inv_tw), step((u - corner_edge) * inv_tw)
    v_neg, v_pos = step((-v - corner_edge) * inv_tw), step((v - corner_edge) * inv_tw)
    # corners: top-left = corner finder, top-right = right finder, bottom-left = bottom finder,
    # bottom-right = plain dots
    pair = u_neg * v_neg + u_pos * v_pos
    if symmetric:
        corners = pair if config.symmetric_mask == "pair" else pair + u_pos * v_neg + u_neg * v_pos
    else:
        corners = u_neg * v_neg + u_pos * v_neg + u_neg * v_pos
        if config.slope_corners == "all":
            corners = corners + u_pos * v_pos
    return body * (1 - corners)


def _septic_step(t):
    """C³ polynomial step, 10–90 % over |t| < ½ (that of a Gaussian-smoothed step), support
    |t| < 1.13: smooth enough that its pixel samples keep the continuous mask's symmetry (no
    aliasing of a sharp edge), and cheap to evaluate on a whole snapshot."""
    x = jnp.clip(t * (1 / 2.2584) + 0.5, 0.0, 1.0)
    x2 = x * x
    return x2 * x2 * (35 + x * (-84 + x * (70 - 20 * x)))


_STEP_REACH = 1.13  # the septic step is 0 below t = −1.13 and 1 above +1.13
_SMALLEST_MODULE = 1.5  # px: periods below 3 px get status "period-range"


def _symmetric_geometry(n_modules: int, config: EstimatorConfig):
    """Static bounds on the symmetric mask ("hp" layout), in modules, over every module size:
    the half-extents (u, v) beyond which it is 0, the smallest corner edge reached by its
    corner cut, the taper tw and the smallest distance between an axis's body edge and its
    corner edge (the margins' pixel blurs only shrink the mask: left out of the extents)."""
    half = n_modules / 2
    shrink, taper, border, corner, side = _mask_margins(n_modules, config, True)
    tw = taper * shrink
    max_blur = config.blur_margin / _SMALLEST_MODULE
    side_blur = max_blur if config.symmetric_side_border is None else 0.0
    inner_u, inner_v = half - side * shrink - tw / 2, half - border * shrink - tw / 2
    corner_edge = max(half - (FINDER_SIZE + 1) - corner * shrink - tw / 2, 1.0)
    gap = min(inner_u - side_blur * shrink, inner_v - max_blur * shrink) - corner_edge
    return inner_u, inner_v, corner_edge, tw, gap


def _edges_apart(n_modules: int, config: EstimatorConfig) -> bool:
    """Whether the symmetric mask's body and corner edges lie more than two step supports
    apart on each axis, at every module size (then one step per axis evaluates both)."""
    if config.layout != "hp":
        return False
    *_, tw, gap = _symmetric_geometry(n_modules, config)
    return gap > 2 * _STEP_REACH * tw + 1e-6


def symmetric_reach(n_modules: int, config: EstimatorConfig) -> float:
    """Largest distance (modules) from the code centre at which the symmetric mask is not 0,
    at any angle and module size."""
    if config.layout == "patch":
        taper = config.taper if config.symmetric_taper is None else config.symmetric_taper
        extent = n_modules / 2 - (config.symmetric_side_border or 0.0) + _STEP_REACH * taper
        return float(np.hypot(extent, extent))
    inner_u, inner_v, corner_edge, tw, _ = _symmetric_geometry(n_modules, config)
    eu, ev = inner_u + _STEP_REACH * tw, inner_v + _STEP_REACH * tw
    if config.symmetric_mask == "pair":  # two corners kept: the whole rectangle
        return float(np.hypot(eu, ev))
    cut = corner_edge + _STEP_REACH * tw  # the mask is 0 where both |u| and |v| exceed it
    return float(max(np.hypot(eu, min(cut, ev)), np.hypot(min(cut, eu), ev)))


_PERIOD_SLACK = 1.25
"""The symmetric window holds the mask for periods up to this factor × the largest rough
period (the rough period is good to about 20 %)."""
_WINDOW_STEP = 16  # px: symmetric windows are multiples of it (few distinct compilations)


def symmetric_window_size(size: int, pixel_period: float | None, n_modules: int,
                          config: EstimatorConfig) -> int:
    """Side (px) of the square on which the symmetric passes work, for snapshots of ``size``
    px and rough periods up to ``pixel_period`` px (None: unknown, the whole snapshot):
    ``config.symmetric_window`` when set, else the mask's reach (:func:`symmetric_reach`) for
    periods up to 1.25× it, with rounding margins, in steps of 16 px, at most ``size``."""
    if config.symmetric_window is not None:
        return int(min(config.symmetric_window, size))
    if pixel_period is None:
        return size
    reach = symmetric_reach(n_modules, config) * _PERIOD_SLACK * float(pixel_period) / 2
    side = 2 * int(np.ceil(reach)) + 8
    return int(min(size, -(-side // _WINDOW_STEP) * _WINDOW_STEP))


def _symmetric_window_limits(size: int, window: int, n_modules: int, config: EstimatorConfig):
    """The largest module (px) a symmetric window of ``window`` px serves (inf for the whole
    snapshot), and whether the snapshot's disc can reach the mask there."""
    if window >= size:
        return np.inf, True
    reach = symmetric_reach(n_modules, config)
    module = (window - 8) / 2 / reach
    # the disc weight is 1 within S/2 − 3 − 1.5 modules of the centre (mask_for)
    return module, module * (reach + 1.5) > size / 2 - 3


def _disc_weight(x, y, cx, cy, radius, width):
    r = jnp.sqrt((x - cx) ** 2 + (y - cy) ** 2)
    return _smooth_step((radius - r) * (1 / width))


def _fft_size(n: int) -> int:
    """Smallest 2^a·3^b ≥ n (sizes the FFT handles fastest)."""
    best = 1 << max(0, (n - 1).bit_length())
    p3 = 1
    while p3 < best:
        p2 = p3
        while p2 < n:
            p2 *= 2
        best = min(best, p2)
        p3 *= 3
    return best


def crop_size(size: int, pixel_period: float, config: EstimatorConfig) -> int:
    """Side W (bins) of the spectral windows around each peak for snapshots of ``size`` px.

    The band-passed field of a lattice component is band-limited, so only a W×W window of the
    spectrum around its peak is inverse-transformed: W covers ±``crop_sigmas`` σ of the
    Gaussian band-pass (σ = ``bandwidth``·S/λ bins for a period of λ px, with 10 % slack for
    the rough period) and is a fast FFT size, at most S. The demodulated field comes out on a
    grid of S/W px, ≈ one sample per module at the default W.
    """
    if config.band_window is not None:
        return int(min(config.band_window, size))
    sigma = config.bandwidth * size / (0.9 * float(pixel_period))
    need = max(_MIN_CROP, int(np.ceil(2 * config.crop_sigmas * sigma)) + 2)
    return int(min(size, _fft_size(need)))


_FEW_PERIODS = 12
"""Snapshots spanning fewer periods (S/λ) get a second symmetric pass by default."""


def symmetric_pass_count(size: int, pixel_period: float | None, config: EstimatorConfig) -> int:
    """Symmetric passes for snapshots of ``size`` px and periods up to ``pixel_period`` px
    (None: unknown) — ``config.symmetric_passes`` when set. Each pass places the symmetric mask
    at the previous centre, and its centre error is a small fraction of that placement error.
    Where the snapshot spans ≥ 12 periods the frequency passes' centre is within ≈ 1e-4 px
    and one pass leaves ≤ 2e-7 px on ideal images (8 px periods, S = 256; 4e-6 px std at 4 px,
    S = 128); with fewer (a partly seen code) their centre is far off, and one pass leaves
    6e-5 px at S/λ = 4 where two leave 5e-6 px: two passes then, and when the period is
    unknown."""
    if config.symmetric_passes is not None:
        return int(config.symmetric_passes)
    if pixel_period is None:
        return 2
    return 1 if size / float(pixel_period) >= _FEW_PERIODS else 2


def with_band_window(config: EstimatorConfig, size: int, pixel_period: float, *,
                     max_period: float | None = None, n_modules: int = 33) -> EstimatorConfig:
    """``config`` with the static choices that depend on the period fixed for snapshots of
    ``size`` px and periods of about ``pixel_period`` px: ``band_window`` (the spectral
    windows, sized for periods down to it), ``symmetric_passes`` and, given ``max_period``
    (the largest rough period, px) and N, ``symmetric_window``; fields already set are kept.
    For callers that run the estimator inside their own ``jit``, where the rough period is
    traced and cannot size them."""
    changes = {}
    if config.band_window is None:
        changes["band_window"] = crop_size(size, pixel_period, config)
    if config.symmetric_passes is None:
        changes["symmetric_passes"] = symmetric_pass_count(size, pixel_period, config)
    if config.symmetric_window is None and max_period is not None:
        changes["symmetric_window"] = symmetric_window_size(size, max_period, n_modules, config)
    return dataclasses.replace(config, **changes) if changes else config


def _peak_offset(l_m, l_0, l_p):
    """Sub-bin offset of a peak from the log-powers of three neighbouring bins (Gaussian
    interpolation), in bins."""
    den = l_m - 2 * l_0 + l_p
    return jnp.where(den < 0, jnp.clip(0.5 * (l_m - l_p) / den, -0.5, 0.5), 0.0)


def _plane_fit(base, dk, grid, weight_mask, size, steps: int = 3):
    """Weighted phase-plane fit on the coarse grid, by Gauss–Newton steps.

    ``base`` is the band-passed field with its carrier removed, sampled at ``grid`` (px) in x and
    y; ``dk`` (rad/px) is the current frequency less the carrier. With z = base·e^(−i dk·p)
    rotated by the phase of its weighted sum, each step solves Σ m|z|² sin(ψ − plane)·(x, y, 1)
    = 0 linearised (ψ = arg z, m the mask): near the solution the least-squares plane fit of
    the phase weighted by the field power, without a per-sample arctangent. The grid is
    separable and the weights m|z| do not depend on the plane, so every moment
    Σ m|z| z·f(x)·g(y) is a bilinear form eyᵀ·(m|z|·base)·ex: a step costs two small matrix
    products. Returns the frequency correction β (rad/px), the phase γ at the origin of the
    residual plane (φ − carrier·p = (dk + β)·p + γ), the component's weight for the pose
    solve (Σ m|z|² × coherence⁵) and the weighted rms phase residual (rad).
    """
    dtype = grid.dtype
    power = base.real**2 + base.imag**2
    sw = jnp.sum(weight_mask * power)
    weighted = (weight_mask * jnp.sqrt(power)) * base  # ω·base, ω = m|z|
    # centred, scaled coordinates (float32 needs them)
    centre = (size - 1) / 2
    gc = (grid - centre) / size

    def moments(k):
        ex = jnp.exp(-1j * k[0] * grid)
        ey = jnp.exp(-1j * k[1] * grid)
        cols = weighted @ jnp.stack([ex, ex * gc, ex * gc * gc], axis=1)  # (W, 3): 1, x, x²
        rows = jnp.stack([ey, ey * gc, ey * gc * gc])  # (3, W): 1, y, y²
        return rows @ cols  # [a, b] = Σ ω z y^a x^b

    def step(k, _):
        mom = moments(k)
        ref = mom[0, 0] / (jnp.abs(mom[0, 0]) + jnp.finfo(dtype).tiny)
        rot = mom * jnp.conj(ref)
        h, g = rot.real, rot.imag  # Σ m|z|² cos ψ ·…, Σ m|z|² sin ψ ·…
        a = jnp.stack([jnp.stack([h[0, 2], h[1, 1], h[0, 1]]),
                       jnp.stack([h[1, 1], h[2, 0], h[1, 0]]),
                       jnp.stack([h[0, 1], h[1, 0], h[0, 0]])])
        b = jnp.stack([g[0, 1], g[1, 0], g[0, 0]])
        coef = jnp.linalg.solve(a, b)
        beta = coef[:2] / size
        # φ − carrier·p = k·p + angle(ref) + c2 + β·(p − centre) = (k + β)·p + γ
        gamma = jnp.angle(ref) + coef[2] - (beta[0] + beta[1]) * centre
        return k + beta, (gamma, h[0, 0])

    k = dk
    for _ in range(steps):  # unrolled: a loop costs more than its body under vmap
        k, (gamma, coherent) = step(k, None)
    # rms from the weighted mean cosine of the residual phase (last step), weights m|z|²
    rms = jnp.sqrt(jnp.maximum(2 * (1 - coherent / sw), 0.0))
    # weight of this component (for the pose solve): Σ m|z|² times its coherence⁵, coherence
    # = Σ m|z|² cos(res) / Σ m|z|² (≈ 1 for a clean field, small where noise dominates): noise
    # adds to Σ m|z|² but not to the coherent part, and a weak component (a diagonal of a
    # small noisy patch) then counts little instead of bringing its 2π errors
    coherence = jnp.clip(coherent / sw, 0.0, 1.0)
    return k - dk, gamma, sw * coherence**5, rms


def _tukey_window(s: int) -> np.ndarray:
    """Radial Tukey window: flat core, cosine taper over the outer eighth of the radius."""
    i = np.arange(s)
    r = np.hypot(i[None, :] - (s - 1) / 2, i[:, None] - (s - 1) / 2) / (s / 2)
    return np.where(r < 0.875, 1.0, np.cos(np.clip((r - 0.875) / 0.125, 0, 1) * np.pi / 2) ** 2)


def _first_window(crop: int, config: EstimatorConfig) -> int:
    """Side (bins) of the first of several frequency passes' window: ±``first_pass_sigmas`` σ
    of the band-pass within the W-window (±``crop_sigmas`` σ), a fast FFT size, at most W."""
    if config.first_pass_sigmas is None:
        return crop
    need = int(np.ceil((crop - 2) * config.first_pass_sigmas / config.crop_sigmas)) + 2
    return int(min(crop, _fft_size(need)))


def _search_size(crop: int, config: EstimatorConfig) -> int:
    """Side (bins) of the window searched for a peak: ±0.3 k (the search radius is ¼ k, k in
    bins ≈ (W − 2)/(2·crop_sigmas·bandwidth) for a window W sized by :func:`crop_size`)."""
    k_bins = (crop - 2) / (2 * config.crop_sigmas * config.bandwidth)
    return int(min(crop, 2 * np.ceil(0.3 * k_bins) + 5))


def _estimate_one(snapshot, rough, pixel_period, sign, n_modules: int, config: EstimatorConfig,
                  crop: int, symmetric_passes: int, symmetric_window: int):
    dtype = snapshot.dtype
    s = snapshot.shape[0]
    half_s = s // 2
    two_pi = 2 * np.pi
    # coarse grid (px) on which the demodulated fields come out of the W-point inverse FFTs
    grid = jnp.asarray(np.arange(crop) * (s / crop), dtype)
    q = np.round(np.fft.fftfreq(crop) * crop).astype(np.int32)  # bin offsets, iFFT order
    pix = jnp.arange(s, dtype=dtype)

    if config.window == "hann":
        hann = np.sin(np.pi * (np.arange(s) + 0.5) / s) ** 2
        window = hann[:, None] * hann[None, :]
    else:
        window = _tukey_window(s)
    centred = snapshot - jnp.mean(snapshot)
    apodised = centred * jnp.asarray(window, dtype)
    spectrum = jnp.fft.rfft2(apodised)
    total_power = s * s * jnp.sum(apodised**2)  # Parseval: Σ|FFT|² over the full plane

    def crop_at(spec, k, q=q):
        """W×W window of the full spectrum (Hermitian: from the rfft half) at the bins nearest
        ``k`` (rad/px), in iFFT order (bin offsets ``q``), and its centre bin's frequency
        (rad/px)."""
        k0 = jnp.round(k * (s / two_pi)).astype(jnp.int32)
        kx = ((k0[0] + q) % s)[None, :]
        ky = ((k0[1] + q) % s)[:, None]
        direct = kx <= half_s
        vals = spec[jnp.where(direct, ky, (s - ky) % s), jnp.where(direct, kx, (s - kx) % s)]
        return jnp.where(direct, vals, jnp.conj(vals)), k0.astype(dtype) * (two_pi / s)

    q_freq = jnp.asarray(q * (two_pi / s), dtype)  # rad/px

    def resolution(w):
        """The first pass's sub-window: (positions of its bins in the W-window, or None for the
        whole, bin frequency offsets (rad/px), coarse grid (px))."""
        if w >= crop:
            return None, q_freq, grid
        qw = np.round(np.fft.fftfreq(w) * w).astype(np.int32)  # iFFT order, as q
        return (qw % crop, jnp.asarray(qw * (two_pi / s), dtype),
                jnp.asarray(np.arange(w) * (s / w), dtype))

    full_res = resolution(crop)
    first_res = resolution(_first_window(crop, config))

    search = _search_size(crop, config)
    q_search = np.arange(search) - search // 2  # bin offsets, centred
    q_search_freq = jnp.asarray(q_search * (two_pi / s), dtype)  # rad/px

    def peak_search(k_expected, radius):
        """Sub-bin location of the largest spectral peak within ``radius`` of ``k_expected``."""
        vals, carrier = crop_at(spectrum, k_expected, q_search)
        power = vals.real**2 + vals.imag**2
        fx, fy = carrier[0] + q_search_freq, carrier[1] + q_search_freq
        d2 = (fx[None, :] - k_expected[0]) ** 2 + (fy[:, None] - k_expected[1]) ** 2
        idx = jnp.argmax(jnp.where(d2 <= radius**2, power, -1.0))
        iy, ix = idx // search, idx % search
        # log-powers of the peak bin and its four neighbours (clipped at the window's edge)
        lo, hi = jnp.maximum, jnp.minimum

        def logp(r, c):
            return jnp.log(power[hi(lo(r, 0), search - 1), hi(lo(c, 0), search - 1)]
                           + jnp.finfo(dtype).tiny)

        l0 = logp(iy, ix)
        ox = _peak_offset(logp(iy, ix - 1), l0, logp(iy, ix + 1))
        oy = _peak_offset(logp(iy - 1, ix), l0, logp(iy + 1, ix))
        return jnp.stack([fx[ix] + ox * (two_pi / s), fy[iy] + oy * (two_pi / s)])

    # fundamental peaks near the rough lattice
    k0 = two_pi / pixel_period
    c0, s0 = jnp.cos(rough.theta), jnp.sin(rough.theta)
    if config.search_radius > 0:
        ku = peak_search(k0 * jnp.stack([c0, s0]), config.search_radius * k0)
        kv = peak_search(k0 * jnp.stack([-s0, c0]), config.search_radius * k0)
    else:  # the rough lattice as it is (a small, noisy snapshot has no reliable peak)
        ku, kv = k0 * jnp.stack([c0, s0]), k0 * jnp.stack([-s0, c0])
    comps = _COMPONENTS if config.diagonals else _COMPONENTS[:2]
    coeff = jnp.asarray(comps, dtype)  # (P, 2): k_i = m k_u + n k_v
    ks = coeff @ jnp.stack([ku, kv])  # (P, 2)
    sigma_f = config.bandwidth * 0.5 * (jnp.linalg.norm(ku) + jnp.linalg.norm(kv))
    # phase of each component at the code origin: π for dark dots, and π per fundamental when
    # the central module is a gap (N = 4k+3)
    h = ((n_modules - 1) // 2) % 2
    origin_phase = jnp.asarray([np.pi * h * (m + n) for m, n in comps], dtype)
    phase_pol = origin_phase + jnp.where(sign > 0, 0.0, jnp.pi).astype(dtype)
    disc_radius = s / 2 - 3.0

    # the spectral windows, cropped once at the bins nearest the components' first
    # frequencies: the passes re-centre the band-pass within them (by a fraction of a bin)
    windows, carriers = jax.vmap(lambda k: crop_at(spectrum, k))(ks)

    def bandpass(vals, carrier, k, q_offsets=q_freq):
        """Gaussian band-pass at ``k`` of a spectral window ``vals`` centred on the bin
        ``carrier`` (rad/px), its bins at ``q_offsets`` (rad/px) from it: the filtered window
        and the power in the band Σ|F|²·g."""
        fx, fy = carrier[0] + q_offsets, carrier[1] + q_offsets
        gx = jnp.exp(-((fx - k[0]) ** 2) / (2 * sigma_f**2))
        gy = jnp.exp(-((fy - k[1]) ** 2) / (2 * sigma_f**2))
        filtered = vals * gy[:, None] * gx[None, :]
        return filtered, jnp.sum((filtered * jnp.conj(vals)).real)

    def fit_all(ks, weight_mask, steps=_FIRST_STEPS, res=full_res):
        """Band-pass around each component of ``ks`` (the first len(ks)) at once, and fit each
        phase plane on the grid of ``res``: refined frequencies (rad/px), phases at the
        origin, weights, rms residuals, band powers."""
        n = ks.shape[0]
        pos, q_offsets, res_grid = res
        vals = windows[:n] if pos is None else windows[:n][:, pos][:, :, pos]
        filtered, band = jax.vmap(bandpass, in_axes=(0, 0, 0, None))(
            vals, carriers[:n], ks, q_offsets)
        bases = jnp.fft.ifft2(filtered)
        fit = functools.partial(_plane_fit, steps=steps)
        beta, gamma, sw, rms = jax.vmap(fit, in_axes=(0, 0, None, None, None))(
            bases, ks - carriers[:n], res_grid, weight_mask, s)
        return ks + beta, gamma, sw, rms, band

    def mask_for(cx, cy, theta, period, x2, y2, symmetric=False, disc=True):
        """The mask at points (x2, y2) px (``disc``: times the snapshot's disc)."""
        m_px = period / 2
        c, sn = jnp.cos(theta), jnp.sin(theta)
        c, sn = c / m_px, sn / m_px
        u = c * (x2 - cx) + sn * (y2 - cy)
        v = -sn * (x2 - cx) + c * (y2 - cy)
        weight = periodic_area_weight(u, v, n_modules, config, symmetric, m_px)
        if not disc:
            return weight
        return weight * _disc_weight(x2, y2, cx, cy, disc_radius - m_px, m_px)

    def solve_pose(kmat, gammas, weights, cx, cy):
        rhs0 = phase_pol[: kmat.shape[0]] - gammas
        # resolve 2kπ with the fundamentals first, then the diagonals with that centre
        cr = jnp.stack([cx, cy])
        n_f = jnp.round((kmat[:2] @ cr - rhs0[:2]) / (2 * jnp.pi))
        c_f = jnp.linalg.solve(kmat[:2], rhs0[:2] + 2 * jnp.pi * n_f)
        n_all = jnp.round((kmat @ c_f - rhs0) / (2 * jnp.pi))
        rhs = rhs0 + 2 * jnp.pi * n_all
        w = weights / jnp.sum(weights)
        normal = (kmat * w[:, None]).T @ kmat
        centre = jnp.linalg.solve(normal, (kmat * w[:, None]).T @ rhs)
        # lattice basis (k_u, k_v) from all observed components, weighted
        cf = coeff[: kmat.shape[0]]
        basis = jnp.linalg.solve((cf * w[:, None]).T @ cf, (cf * w[:, None]).T @ kmat)
        return centre, basis[0], basis[1]

    def hann_pass(carry, steps, n_fit, res=full_res):
        cx, cy, theta, period, ks, ku, kv, residual = carry
        res_grid = res[2]
        weight_mask = mask_for(cx, cy, theta, period, res_grid[None, :], res_grid[:, None])
        ks = ks[:n_fit]
        for _ in range(config.iterations - 1):  # static, short: unrolled
            ks = fit_all(ks, weight_mask, res=res)[0]
        ks, gammas, weights, rms, band = fit_all(ks, weight_mask, steps, res)
        centre, ku, kv = solve_pose(ks, gammas, weights, cx, cy)
        if n_fit < len(comps):  # the other components from the lattice basis
            ks = coeff @ jnp.stack([ku, kv])
        theta = jnp.arctan2(ku[1] - kv[0], ku[0] + kv[1])
        period = 4 * jnp.pi / (jnp.linalg.norm(ku) + jnp.linalg.norm(kv))
        # the fit residual of the fundamentals (the diagonals of a small noisy patch can be
        # noise-dominated; they then weigh little in the pose, and need not fail it)
        return (centre[0], centre[1], theta, period, ks, ku, kv, jnp.max(rms[:2]),
                band[0] + band[1])

    # the symmetric passes work on a window around the centre that holds their mask (static
    # side); where it stays inside the snapshot's disc, the disc is 1 on it and is left out
    side = symmetric_window
    module_limit, with_disc = _symmetric_window_limits(s, side, n_modules, config)

    def window_at(cx, cy):
        """The symmetric passes' window of the snapshot and its pixel coordinates (x, y):
        from even coordinates (the level's pixel subset is the same as on the whole)."""
        if side >= s:
            return snapshot, pix, pix

        def start(c):
            return jnp.clip(2 * jnp.round((c - (side - 1) / 2) / 2), 0, s - side).astype(
                jnp.int32)

        x0, y0 = start(cx), start(cy)
        offsets = jnp.arange(side, dtype=dtype)
        return (jax.lax.dynamic_slice(snapshot, (y0, x0), (side, side)),
                x0.astype(dtype) + offsets, y0.astype(dtype) + offsets)

    def symmetric_pass(carry):
        # Apodise the snapshot with the point-symmetric mask placed at the current centre c₀:
        # the transform of a real scene point-symmetric about c is e^(−i k·c) times a real
        # function, so at each lattice frequency k_j (fixed from the frequency passes) the
        # phase of D_j = Σ_p m(p)·(s(p) − level)·e^(−i k_j·(p − c₀)) is φ_j − k_j·(c − c₀)
        # (φ_j the component's phase at the centre: polarity, odd centre). A separable sum:
        # one (S, S) × (S, 2P) real matrix product, then P dot products along y.
        cx, cy = carry
        part, px_x, px_y = window_at(cx, cy)
        full_mask = mask_for(cx, cy, theta, period, px_x[None, :], px_y[:, None],
                             symmetric=True, disc=with_disc)
        # the level under the mask, from every other pixel of each other row: an error δ in it
        # adds δ·Σ m·e^(−i k·(p − c₀)), real and small (the mask is smooth and symmetric about
        # c₀), and so moves the phases by ≈ δ/A · 1e-2 · k·(c − c₀): nothing (the same poses
        # to the digits printed, ideal and noisy) for a quarter of the reads
        sub_mask, sub_snap = full_mask[::2, ::2], part[::2, ::2]
        level = jnp.sum(sub_mask * sub_snap) / jnp.sum(sub_mask)
        masked = (part - level) * full_mask
        arg_x = ks[:, 0:1] * (px_x - cx)[None, :]  # (P, S)
        arg_y = ks[:, 1:2] * (px_y - cy)[None, :]
        p = ks.shape[0]
        cols = masked @ jnp.concatenate([jnp.cos(arg_x), jnp.sin(arg_x)]).T  # (S, 2P)
        cols = cols[:, :p] - 1j * cols[:, p:]  # Σ_x m·s·e^(−i kx (x − cx))
        d = jnp.sum((jnp.cos(arg_y) - 1j * jnp.sin(arg_y)).T * cols, axis=0)  # (P,)
        shift = -jnp.angle(d * jnp.exp(-1j * phase_pol))  # k_j·(c − c₀), rad
        # least squares over the components, weighted by |D_j|² (the inverse variance of
        # their phases under white noise)
        w = d.real**2 + d.imag**2
        kw = ks * (w / jnp.sum(w))[:, None]
        delta = jnp.linalg.solve(kw.T @ ks, kw.T @ shift)
        return cx + delta[0], cy + delta[1]

    carry = (rough.x, rough.y, rough.theta, jnp.asarray(pixel_period, dtype), ks, ku, kv,
             jnp.zeros((), dtype), jnp.zeros((), dtype))
    for i in range(config.passes):  # static, short: unrolled (faster than a loop under vmap)
        # the first of several passes may fit the fundamentals alone (first_pass_diagonals)
        alone = i == 0 and i < config.passes - 1 and not config.first_pass_diagonals
        n_fit = 2 if alone else len(comps)
        first = i == 0 and i < config.passes - 1
        carry = hann_pass(carry[:-1], _FIRST_STEPS if i == 0 else _LATER_STEPS, n_fit,
                          first_res if first else full_res)
    cx, cy, theta, period, ks, ku, kv, residual, band_power = carry
    for _ in range(symmetric_passes):
        cx, cy = symmetric_pass((cx, cy))

    theta_u = jnp.arctan2(ku[1], ku[0])
    theta_v = wrap_angle(jnp.arctan2(kv[1], kv[0]) - jnp.pi / 2)
    non_orth = wrap_angle(jnp.arctan2(kv[1], kv[0]) - theta_u - jnp.pi / 2)
    if config.passes == 0:
        band_power = jax.vmap(bandpass, in_axes=(0, 0, 0, None))(
            windows[:2], carriers[:2], ks[:2], q_freq)[1].sum()
    # both half-planes hold the peaks (real image): count the band and its mirror
    peak_power = 2 * band_power / (total_power + jnp.finfo(dtype).tiny)
    theta = wrap_angle(theta)
    values = jnp.stack([cx, cy, theta, period, residual])
    status = jnp.where(
        ~jnp.all(jnp.isfinite(values)),
        NON_FINITE,
        jnp.where(
            # (a period beyond the symmetric window's: its mask would have been clipped)
            (period < 3.0) | (period > s / 3) | (period > 2 * module_limit),
            PERIOD_RANGE,
            jnp.where(
                peak_power < config.min_peak,
                WEAK_PEAK,
                jnp.where(residual > config.max_residual, BAD_FIT, OK),
            ),
        ),
    ).astype(jnp.int32)
    return PhaseEstimate(
        pose=Pose(cx, cy, theta),
        pixel_period=period,
        period_u=2 * jnp.pi / jnp.linalg.norm(ku),
        period_v=2 * jnp.pi / jnp.linalg.norm(kv),
        theta_u=theta_u,
        theta_v=theta_v,
        non_orthogonality=non_orth,
        peak_power=peak_power,
        residual_rms=residual,
        status=status,
    )


def _estimate_batch_impl(snapshots, rough, pixel_period, sign, n_modules, config, crop=None,
                         symmetric_passes=None, symmetric_window=None):
    """The batched core (jit): ``crop`` None means ``config.band_window``, else S (exact at any
    period, and slow: inside a caller's ``jit`` set ``band_window`` from :func:`crop_size`);
    ``symmetric_passes`` None means ``config.symmetric_passes``, else 2."""
    if crop is None:
        crop = _static_crop(snapshots.shape[-1], None, config)
    if symmetric_passes is None:
        symmetric_passes = symmetric_pass_count(snapshots.shape[-1], None, config)
    if symmetric_window is None:
        symmetric_window = symmetric_window_size(snapshots.shape[-1], None, n_modules, config)
    fn = lambda a: _estimate_one(*a, n_modules, config, crop, symmetric_passes,
                                 symmetric_window)
    # vmapped chunks of 8, in sequence: a chunk's full-size arrays stay in cache (≈ 1.4× faster
    # on a CPU than one vmap over 64 snapshots of 256²)
    return jax.lax.map(fn, (snapshots, rough, pixel_period, sign),
                       batch_size=min(_CHUNK, snapshots.shape[0]))


_estimate_batch = eqx.filter_jit(_estimate_batch_impl)
# estimate()'s own entry: every static argument given (hashable), the rest arrays. jax.jit's
# C++ dispatch costs ≈ 0.3 ms a call against ≈ 1.2 ms for eqx.filter_jit's pytree partition
# (measured on two 384² snapshots: a quarter of detect's estimator time)
_estimate_batch_static = jax.jit(_estimate_batch_impl, static_argnums=(4, 5, 6, 7, 8))


def _concrete_periods(pixel_period) -> np.ndarray | None:
    """The batch's finite positive periods (px), or None when they are traced or none is."""
    if pixel_period is None:
        return None
    try:
        periods = np.asarray(pixel_period, dtype=float)
    except (jax.errors.TracerArrayConversionError, jax.errors.ConcretizationTypeError):
        return None
    finite = periods[np.isfinite(periods) & (periods > 0)]
    return finite if finite.size else None


def config_for_periods(config: EstimatorConfig, size: int, pixel_period, n_modules: int = 33
                       ) -> EstimatorConfig:
    """``config`` with ``band_window``, ``symmetric_passes`` and ``symmetric_window`` fixed from
    a batch's concrete periods as :func:`estimate` chooses them (the smallest period sizes the
    spectral windows, the largest sets the passes and their window), for a caller that maps
    the estimator over traced periods; unchanged when the periods are traced too."""
    periods = _concrete_periods(pixel_period)
    if periods is None:
        return config
    if config.symmetric_passes is None:
        config = dataclasses.replace(config, symmetric_passes=symmetric_pass_count(
            size, float(periods.max()), config))
    return with_band_window(config, size, float(periods.min()), max_period=float(periods.max()),
                            n_modules=n_modules)


def _static_crop(size: int, pixel_period, config: EstimatorConfig) -> int:
    """The crop size for the smallest period of the batch, or S when the periods are traced
    (inside a user's ``jit``: give ``EstimatorConfig(band_window=...)`` to keep it small)."""
    if config.band_window is not None:
        return crop_size(size, 1.0, config)
    periods = _concrete_periods(pixel_period)
    return size if periods is None else crop_size(size, float(periods.min()), config)


def estimate_phase(
    snapshots: Float[ArrayLike, "..."],
    rough: Pose,
    pixel_period: Float[ArrayLike, "*batch"],
    *,
    n_modules: int = 33,
    polarity: str | Float[ArrayLike, "*batch"] = "bright",
    config: EstimatorConfig | None = None,
) -> PhaseEstimate:
    """Fine pose of HP codes from square snapshots and rough poses (jit-compiled, batched).

    Parameters
    ----------
    snapshots : (S, S) or (B, S, S) images (DN), float32 or float64, S static.
    rough : rough pose of each code in snapshot pixel coordinates (px, rad); its centre must be
        within about a quarter period, its angle within about 10°.
    pixel_period : rough lattice period (px), within about 20 %; 4 px … S/4 px. When it is a
        concrete array, its smallest value sizes the spectral windows (:func:`crop_size`; one
        compilation per window size) and its largest sets the symmetric passes
        (:func:`symmetric_pass_count`); when it is traced (``estimate`` called inside ``jit``),
        the windows are the whole spectrum (S) and the passes two, unless ``config`` sets them
        (:func:`with_band_window`).
    n_modules : N (static).
    polarity : "bright", "dark", or a per-element sign (+1 bright, −1 dark).
    config : static :class:`EstimatorConfig`.

    Returns
    -------
    :class:`PhaseEstimate` with a per-element ``status``; one bad element never raises.
    """
    config = EstimatorConfig() if config is None else config
    # host inputs stay numpy up to the jitted call (one transfer there, no per-field dispatch)
    xp = jnp if isinstance(snapshots, jax.Array) else np
    snapshots = xp.asarray(snapshots)
    if not jnp.issubdtype(snapshots.dtype, jnp.floating):
        snapshots = snapshots.astype(jnp.result_type(float))
    if snapshots.ndim not in (2, 3) or snapshots.shape[-1] != snapshots.shape[-2]:
        raise ValueError(f"snapshots must be (S, S) or (B, S, S), got shape {snapshots.shape}")
    single = snapshots.ndim == 2
    batch = snapshots[None] if single else snapshots
    b = batch.shape[0]
    dtype = batch.dtype
    crop = _static_crop(batch.shape[-1], pixel_period, config)
    periods = _concrete_periods(pixel_period)
    largest = None if periods is None else float(periods.max())
    n_symmetric = symmetric_pass_count(batch.shape[-1], largest, config)
    window = symmetric_window_size(batch.shape[-1], largest, int(n_modules), config)

    def field(v):
        if isinstance(v, jax.Array):
            return jnp.broadcast_to(v.astype(dtype), (b,))
        return np.broadcast_to(np.asarray(v, dtype), (b,))

    rough_b = Pose(field(rough.x), field(rough.y), field(rough.theta))
    if isinstance(polarity, str):
        if polarity not in ("bright", "dark"):
            raise ValueError(f"polarity must be 'bright' or 'dark', got {polarity!r}")
        polarity = 1.0 if polarity == "bright" else -1.0
    out = _estimate_batch_static(batch, rough_b, field(pixel_period), field(polarity),
                                 int(n_modules), config, crop, n_symmetric, window)
    return jax.tree_util.tree_map(lambda a: a[0], out) if single else out
