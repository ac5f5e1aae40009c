"""Static options of the fine phase estimator and the static sizes derived from the periods."""

from __future__ import annotations

import dataclasses
import functools

import equinox as eqx
import jax
import numpy as np

from ._phase_masks import LAYOUTS, CodeMask, MaskMargins, symmetric_reach

BANDWIDTH = 0.3
"""σ of the Gaussian band-pass, as a fraction of the fundamental frequency |k|."""
CROP_SIGMAS = 3.0
"""Half-width, in band-pass σ, of the spectral window inverse-transformed around each peak."""
_MIN_CROP = 32
"""Smallest spectral window (bins): at large periods the grid of S/W px must still sample the
snapshot's disc edge finely."""
_FEW_PERIODS = 12
"""Snapshots spanning fewer periods (S/λ) get a second symmetric pass by default."""
_PERIOD_SLACK = 1.25
"""The symmetric window holds the mask for periods up to this factor × the largest rough
period (the rough period is good to about 20 %)."""
_WINDOW_STEP = 16  # px: symmetric windows are multiples of it (few distinct compilations)


class EstimatorConfig(eqx.Module):
    """Static options of the fine estimator.

    Attributes
    ----------
    layout : "hp" (an HP code: finders, ID row) or "patch" (a finder-less dot patch of N
        modules: the masks are the whole N×N square, 50 % on its edge, with no corner, ID or
        blur margin; the symmetric mask's edge moves out by −``symmetric_side_border`` modules
        on all four sides).
    passes : frequency passes (≥ 1; radial Tukey window, fit weights masked to the periodic area;
        the first placed from the rough pose, later ones from the previous pass); they give the
        lattice frequencies (angle, period) and a centre.
    iterations : band-pass re-centring iterations per pass (≥ 1; each fits the phase planes by
        Gauss–Newton steps: three, and one for the last fit of every pass after the first).
    diagonals : also use the diagonal peaks k_u ± k_v (≈ 1.2× instead of 1.4× the CRLB).
    first_pass_diagonals : the first of several frequency passes fits the diagonal peaks too
        (with ``diagonals``). False: it fits the two fundamentals alone and the next pass
        starts the diagonals from them — the same poses at two thirds of the pass's cost where
        the fundamentals are strong; True for small noisy snapshots (a 9 × 9 dot patch at
        650 DN noise: one angle 3° off in 100 without).
    first_pass_sigmas : half-width (band-pass σ) of the central part of the spectral window that
        the first of several frequency passes inverse-transforms (None: the whole window). That
        pass only places the masks and band-passes of the next one: from ±1 σ (W = 27 instead
        of 72 at S = 256, 8 px) the poses are the same to 1e-9 px on ideal images and to the
        printed digits on noisy ones, for rough poses up to 0.7 px, 6° and 10 % of the period
        off, at ≈ 85 % of the time. None for small, very noisy snapshots (a 9 × 9 dot patch at
        650 DN, W = 32, 12 bins at ±1 σ: one estimate in 400 failed).
    search_radius : radius of the spectral peak search around the rough lattice frequency, as
        a fraction of it (0: no search, start from the rough period and angle — for small,
        noisy snapshots whose rough pose is good: a noise peak can win the search there).
    symmetric_passes : passes that re-measure only the centre, from the phases of the
        snapshot's Fourier transform at the lattice frequencies (fixed by the frequency passes)
        after apodisation by the point-symmetric mask placed at the current centre (removes the
        bias of asymmetric content: the corner finder, ID gaps). None:
        :func:`symmetric_pass_count` — one when the snapshot spans at least 12 periods, else
        two (each costs the mask on the symmetric window and a matrix product, S²·2P
        multiply-adds for P lattice components).
    symmetric_side_border : border (modules) of the symmetric mask at the two sides that carry
        no ID. At 0 the mask ends at the code's edge (a negative border reaches into the
        background: ≈ 2 % less noise on isolated codes, but a neighbouring code a module away
        then biases the centre by ≈ 1e-3 px).
    band_window : side (bins) of the spectral window inverse-transformed around each peak
        (None: sized from the rough period by :func:`crop_size`).
    symmetric_window : side (px) of the square around the centre on which the symmetric passes
        evaluate their mask and sum (None: the whole snapshot, or sized from concrete rough
        periods by :func:`symmetric_window_size`: the mask's reach for periods up to 1.25×
        the largest). Smaller than the snapshot, it bounds the period the passes can serve: a
        measured period beyond it gets status "period-range" instead of a clipped mask.
    min_peak : smallest accepted fraction of the snapshot's AC energy in the fundamental bands
        (below: status "weak-signal").
    max_residual : largest accepted weighted rms phase residual of a plane fit (rad; above:
        status "fit-residual"). The two limits are passed to the compiled estimator as values:
        changing them does not recompile it (every other field does).
    margins : the masks' margins (:class:`MaskMargins`).
    """

    layout: str = eqx.field(static=True, default="hp")
    passes: int = eqx.field(static=True, default=2)
    iterations: int = eqx.field(static=True, default=1)
    diagonals: bool = eqx.field(static=True, default=True)
    first_pass_diagonals: bool = eqx.field(static=True, default=False)
    first_pass_sigmas: float | None = eqx.field(static=True, default=1.0)
    search_radius: float = eqx.field(static=True, default=0.25)
    symmetric_passes: int | None = eqx.field(static=True, default=None)
    symmetric_side_border: float = eqx.field(static=True, default=0.0)
    band_window: int | None = eqx.field(static=True, default=None)
    symmetric_window: int | None = eqx.field(static=True, default=None)
    min_peak: float = eqx.field(static=True, default=1e-3)
    max_residual: float = eqx.field(static=True, default=1.0)
    margins: MaskMargins = eqx.field(static=True, default_factory=MaskMargins)

    def __check_init__(self):
        if self.layout not in LAYOUTS:
            raise ValueError(f"EstimatorConfig.layout must be one of {LAYOUTS}, got "
                             f"{self.layout!r}")
        if self.passes < 1 or self.iterations < 1:
            raise ValueError(f"EstimatorConfig needs passes ≥ 1 and iterations ≥ 1, got "
                             f"{self.passes} and {self.iterations}")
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

    def mask(self, n_modules: int) -> CodeMask:
        """The masks of a code of N = ``n_modules`` under these options."""
        return CodeMask(n_modules, self.layout, self.symmetric_side_border, self.margins)


def check_n_modules(n_modules, layout: str = "hp") -> int:
    """N as an int: odd and ≥ 17 for an HP code (its three finders), odd and ≥ 3 for a dot
    patch; else a one-line ValueError."""
    if isinstance(n_modules, bool) or not isinstance(n_modules, (int, np.integer)):
        raise ValueError(f"n_modules must be an integer, got {n_modules!r}")
    n, smallest = int(n_modules), 17 if layout == "hp" else 3
    if n < smallest or n % 2 == 0:
        raise ValueError(f"n_modules must be odd and at least {smallest} for layout "
                         f"{layout!r}, got {n}")
    return n


def fft_size(n: int) -> int:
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
    spectrum around its peak is inverse-transformed: W covers ±3 σ of the Gaussian band-pass
    (σ = 0.3·S/λ bins for a period of λ px, with 10 % slack for the rough period) and is a fast
    FFT size, at most S (``config.band_window`` when set). The demodulated field comes out on
    a grid of S/W px, ≈ one sample per module.
    """
    if config.band_window is not None:
        return int(min(config.band_window, size))
    sigma = BANDWIDTH * size / (0.9 * float(pixel_period))
    need = max(_MIN_CROP, int(np.ceil(2 * CROP_SIGMAS * sigma)) + 2)
    return int(min(size, fft_size(need)))


def first_window(crop: int, config: EstimatorConfig) -> int:
    """Side (bins) of the first of several frequency passes' window: ±``first_pass_sigmas`` σ
    of the band-pass within the W-window (±3 σ), a fast FFT size, at most W."""
    if config.first_pass_sigmas is None:
        return crop
    need = int(np.ceil((crop - 2) * config.first_pass_sigmas / CROP_SIGMAS)) + 2
    return int(min(crop, fft_size(need)))


def search_size(crop: int) -> int:
    """Side (bins) of the window searched for a peak: ±0.3 k (the search radius is ¼ k, k in
    bins ≈ (W − 2)/(2·3·0.3) for a window W sized by :func:`crop_size`)."""
    k_bins = (crop - 2) / (2 * CROP_SIGMAS * BANDWIDTH)
    return int(min(crop, 2 * np.ceil(0.3 * k_bins) + 5))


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
    reach = symmetric_reach(config.mask(n_modules)) * _PERIOD_SLACK * float(pixel_period) / 2
    side = 2 * int(np.ceil(reach)) + 8
    return int(min(size, -(-side // _WINDOW_STEP) * _WINDOW_STEP))


def symmetric_window_limits(size: int, window: int, mask: CodeMask):
    """The largest module (px) a symmetric window of ``window`` px serves (inf for the whole
    snapshot), and whether the snapshot's disc can reach the mask there."""
    if window >= size:
        return np.inf, True
    reach = symmetric_reach(mask)
    module = (window - 8) / 2 / reach
    # the disc weight is 1 within S/2 − 3 − 1.5 modules of the centre (mask_at)
    return module, module * (reach + 1.5) > size / 2 - 3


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


def concrete_periods(pixel_period) -> np.ndarray | None:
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
    a batch's concrete periods as :func:`estimate_phase` chooses them (the smallest period
    sizes the spectral windows, the largest sets the passes and their window), for a caller
    that maps the estimator over traced periods; unchanged when the periods are traced too."""
    periods = concrete_periods(pixel_period)
    if periods is None:
        return config
    return _fixed_config(config, int(size), float(periods.min()), float(periods.max()),
                         int(n_modules))


@functools.lru_cache(maxsize=256)
def _fixed_config(config: EstimatorConfig, size: int, smallest: float, largest: float,
                  n_modules: int) -> EstimatorConfig:
    if config.symmetric_passes is None:
        config = dataclasses.replace(config, symmetric_passes=symmetric_pass_count(
            size, largest, config))
    return with_band_window(config, size, smallest, max_period=largest, n_modules=n_modules)


def static_sizes(size: int, n_modules: int, config: EstimatorConfig) -> tuple[int, int, int]:
    """The spectral window W (bins), symmetric passes and symmetric window (px) of a jitted
    call on snapshots of ``size`` px: the config's where set, else those for unknown periods
    (W = S, two passes, the whole snapshot)."""
    return (crop_size(size, 1.0, config) if config.band_window is not None else size,
            symmetric_pass_count(size, None, config),
            symmetric_window_size(size, None, n_modules, config))
