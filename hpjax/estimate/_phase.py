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
asymmetric content (corner finder, ID) or from the band-pass. Under that mask the snapshot's
level and ramp are removed and its contrast gradient divided out first, by fits whose odd
moments the symmetric code does not reach (``_background``): an illumination ramp or gradient,
odd about c, would otherwise move those phases.

Everything here is pure, static-shaped JAX: ``estimate_phase`` is jit-compiled, vmapped over a
batch and differentiable with respect to the snapshot pixels. This module holds the public entry,
the per-snapshot sequence of passes and the one jit entry; the passes are in ``_phase_passes``,
the masks in ``_phase_masks``, the options and the sizes derived from the periods in
``_phase_config``, the result and its statuses in ``_phase_result``.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import ArrayLike, Float

from .._batch import over_batch
from .._pose import Pose, wrap_angle
from ._phase_config import (
    BANDWIDTH,
    EstimatorConfig,
    check_n_modules,
    config_for_periods,
    crop_size,
    first_window,
    search_size,
    static_sizes,
    symmetric_window_limits,
    with_band_window,
)
from ._phase_passes import (
    COMPONENTS,
    FIRST_STEPS,
    LATER_STEPS,
    Bands,
    Lattice,
    apodised_spectrum,
    crop_spectrum,
    frequency_pass,
    peak_search,
    resolution,
    symmetric_pass,
    window_offsets,
)
from ._phase_result import OK, STATUS_NAMES, EstimateStatus, PhaseEstimate, status_code

__all__ = ["OK", "STATUS_NAMES", "EstimateStatus", "EstimatorConfig", "PhaseEstimate",
           "config_for_periods", "crop_size", "estimate_phase", "with_band_window"]

_CHUNK = 8
"""Snapshots per vmapped chunk of a batch."""


def _initial_bands(spectrum, rough, pixel_period, sign, n_modules: int,
                   config: EstimatorConfig, crop: int):
    """The fundamentals near the rough lattice (spectral peak search, or the rough lattice as
    it is), every component's frequency and spectral window, and the phases at the centre."""
    dtype = spectrum.real.dtype
    k0 = 2 * np.pi / pixel_period
    c0, s0 = jnp.cos(rough.theta), jnp.sin(rough.theta)
    if config.search_radius > 0:
        search = search_size(crop)
        ku = peak_search(spectrum, k0 * jnp.stack([c0, s0]), config.search_radius * k0, search)
        kv = peak_search(spectrum, k0 * jnp.stack([-s0, c0]), config.search_radius * k0, search)
    else:  # the rough lattice as it is (a small, noisy snapshot has no reliable peak)
        ku, kv = k0 * jnp.stack([c0, s0]), k0 * jnp.stack([-s0, c0])
    comps = COMPONENTS if config.diagonals else COMPONENTS[:2]
    coeff = jnp.asarray(comps, dtype)  # (P, 2): k_i = m k_u + n k_v
    ks = coeff @ jnp.stack([ku, kv])  # (P, 2)
    sigma_f = BANDWIDTH * 0.5 * (jnp.linalg.norm(ku) + jnp.linalg.norm(kv))
    # phase of each component at the code origin: π for dark dots, and π per fundamental when
    # the central module is a gap (N = 4k+3)
    h = ((n_modules - 1) // 2) % 2
    origin_phase = jnp.asarray([np.pi * h * (m + n) for m, n in comps], dtype)
    phase_pol = origin_phase + jnp.where(sign > 0, 0.0, jnp.pi).astype(dtype)
    # the spectral windows, cropped once at the bins nearest the components' first
    # frequencies: the passes re-centre the band-pass within them (by a fraction of a bin)
    offsets = window_offsets(crop)
    windows, carriers = jax.vmap(lambda k: crop_spectrum(spectrum, k, offsets))(ks)
    return Bands(windows, carriers, sigma_f, coeff, phase_pol), ks, ku, kv


def _status(lattice: Lattice, peak_power, sign, size: int, module_limit: float, limits):
    """The estimate's :class:`EstimateStatus` code: the first failing check (``limits``: the
    config's ``min_peak`` and ``max_residual``, traced)."""
    values = jnp.stack([lattice.cx, lattice.cy, lattice.theta, lattice.period, lattice.residual])
    period = lattice.period
    s = EstimateStatus
    status = s.where(lattice.residual > limits[1], s.fit_residual, s.ok)
    status = s.where(peak_power < limits[0], s.weak_signal, status)
    # (a period beyond the symmetric window's: its mask would have been clipped)
    status = s.where((period < 3.0) | (period > size / 3) | (period > 2 * module_limit),
                     s.period_range, status)
    status = s.where(~jnp.all(jnp.isfinite(values)), s.non_finite, status)
    status = s.where((sign != 1) & (sign != -1), s.bad_polarity, status)
    return status_code(status)


def _estimate_one(snapshot, rough, pixel_period, sign, limits, n_modules: int,
                  config: EstimatorConfig, crop: int, symmetric_passes: int,
                  symmetric_window: int) -> PhaseEstimate:
    """The estimator on one snapshot: frequency passes, then symmetric passes."""
    dtype = snapshot.dtype
    s = snapshot.shape[0]
    mask = config.mask(n_modules)
    spectrum, total_power = apodised_spectrum(snapshot)
    bands, ks, ku, kv = _initial_bands(spectrum, rough, pixel_period, sign, n_modules, config,
                                       crop)
    full_res = resolution(crop, crop, s, dtype)
    first_res = resolution(first_window(crop, config), crop, s, dtype)
    zero = jnp.zeros((), dtype)
    lattice = Lattice(rough.x, rough.y, rough.theta, jnp.asarray(pixel_period, dtype), ks, ku,
                      kv, zero, zero)
    for i in range(config.passes):  # static, short: unrolled (faster than a loop under vmap)
        first = i == 0 and i < config.passes - 1
        # the first of several passes may fit the fundamentals alone (first_pass_diagonals)
        n_fit = 2 if first and not config.first_pass_diagonals else len(bands.coeff)
        lattice = frequency_pass(lattice, bands, mask, first_res if first else full_res, s,
                                 steps=FIRST_STEPS if i == 0 else LATER_STEPS, n_fit=n_fit,
                                 iterations=config.iterations)
    # the symmetric passes work on a window around the centre that holds their mask (static
    # side); where it stays inside the snapshot's disc, the disc is 1 on it and is left out
    module_limit, with_disc = symmetric_window_limits(s, symmetric_window, mask)
    cx, cy = lattice.cx, lattice.cy
    for _ in range(symmetric_passes):
        cx, cy = symmetric_pass(snapshot, cx, cy, lattice, bands.phase_pol, mask,
                                side=symmetric_window, with_disc=with_disc)
    lattice = lattice._replace(cx=cx, cy=cy, theta=wrap_angle(lattice.theta))
    ku, kv = lattice.ku, lattice.kv
    theta_u = jnp.arctan2(ku[1], ku[0])
    # both half-planes hold the peaks (real image): count the band and its mirror
    peak_power = 2 * lattice.band_power / (total_power + jnp.finfo(dtype).tiny)
    return PhaseEstimate(
        pose=Pose(cx, cy, lattice.theta),
        pixel_period=lattice.period,
        period_u=2 * jnp.pi / jnp.linalg.norm(ku),
        period_v=2 * jnp.pi / jnp.linalg.norm(kv),
        theta_u=theta_u,
        theta_v=wrap_angle(jnp.arctan2(kv[1], kv[0]) - jnp.pi / 2),
        non_orthogonality=wrap_angle(jnp.arctan2(kv[1], kv[0]) - theta_u - jnp.pi / 2),
        peak_power=peak_power,
        residual_rms=lattice.residual,
        status=_status(lattice, peak_power, sign, s, module_limit, limits),
    )


def _estimate_batch_impl(snapshots, rough, pixel_period, sign, limits, n_modules: int,
                         config: EstimatorConfig) -> PhaseEstimate:
    """The batched estimator (B, S, S): the spectral window, symmetric passes and their window
    from ``config`` where set, else those for unknown periods (W = S: exact at any period, and
    slow; inside a caller's ``jit`` fix them with :func:`with_band_window`); the status limits
    from ``limits`` (min_peak, max_residual)."""
    n_modules = check_n_modules(n_modules, config.layout)
    crop, n_symmetric, window = static_sizes(snapshots.shape[-1], n_modules, config)

    def one(args):
        return _estimate_one(*args, limits, n_modules, config, crop, n_symmetric, window)

    # vmapped chunks of 8, in sequence: a chunk's full-size arrays stay in cache (≈ 1.4× faster
    # on a CPU than one vmap over 64 snapshots of 256²); one snapshot: no loop to trace
    chunk = min(_CHUNK, snapshots.shape[0])
    return over_batch(one, (snapshots, rough, pixel_period, sign),
                      lambda f, a: jax.lax.map(f, a, batch_size=chunk))


# The one jit entry: N and the config (less its status limits) static (hashable), the rest
# arrays. jax.jit's C++ dispatch costs ≈ 0.3 ms a call against ≈ 1.2 ms for eqx.filter_jit's
# pytree partition.
_estimate_jit = jax.jit(_estimate_batch_impl, static_argnums=(5, 6))
_LIMITS = ("min_peak", "max_residual")
_DEFAULT_LIMITS = {name: getattr(EstimatorConfig(), name) for name in _LIMITS}


@functools.lru_cache(maxsize=256)
def _split_limits(config: EstimatorConfig) -> tuple[EstimatorConfig, tuple[float, float]]:
    """The config with default status limits (one compilation whatever the limits) and its
    limits (min_peak, max_residual)."""
    limits = tuple(float(getattr(config, name)) for name in _LIMITS)
    return dataclasses.replace(config, **_DEFAULT_LIMITS), limits


def _estimate_batch(snapshots, rough, pixel_period, sign, n_modules: int,
                    config: EstimatorConfig) -> PhaseEstimate:
    """The batched estimator, for :func:`estimate_phase` and for callers inside their own jit
    (Tracker, servo): the status limits are traced, so changing them does not recompile."""
    static, limits = _split_limits(config)
    return _estimate_jit(snapshots, rough, pixel_period, sign,
                         np.asarray(limits, snapshots.dtype), n_modules, static)


def _polarity_sign(polarity):
    """+1/−1 from "bright"/"dark", or the given signs checked where concrete (traced signs
    other than ±1 give status "bad-polarity")."""
    message = "polarity must be 'bright', 'dark', +1 or -1"
    if isinstance(polarity, str):
        if polarity not in ("bright", "dark"):
            raise ValueError(f"{message}, got {polarity!r}")
        return 1.0 if polarity == "bright" else -1.0
    try:
        values = np.asarray(polarity, dtype=float)
    except (jax.errors.TracerArrayConversionError, jax.errors.ConcretizationTypeError):
        return polarity
    except (TypeError, ValueError):
        raise ValueError(f"{message}, got {polarity!r}") from None
    bad = ~((values == 1.0) | (values == -1.0))
    if np.any(bad):
        raise ValueError(f"{message}, got {np.atleast_1d(values)[np.atleast_1d(bad)][:3]}")
    return polarity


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
        (:func:`symmetric_pass_count`); when it is traced (``estimate_phase`` called inside
        ``jit``), the windows are the whole spectrum (S) and the passes two, unless ``config``
        sets them (:func:`with_band_window`).
    n_modules : N (static): odd, ≥ 17 for an HP code (≥ 3 for ``layout="patch"``).
    polarity : "bright", "dark", or a per-element sign (+1 bright, −1 dark; a traced sign other
        than ±1 gives status "bad-polarity").
    config : static :class:`EstimatorConfig`.

    Returns
    -------
    :class:`PhaseEstimate` with a per-element ``status``; one bad element never raises.
    """
    config = EstimatorConfig() if config is None else config
    n_modules = check_n_modules(n_modules, config.layout)
    sign = _polarity_sign(polarity)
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
    config = config_for_periods(config, batch.shape[-1], pixel_period, n_modules)

    def field(v):
        if isinstance(v, jax.Array):
            return jnp.broadcast_to(v.astype(dtype), (b,))
        return np.broadcast_to(np.asarray(v, dtype), (b,))

    rough_b = Pose(field(rough.x), field(rough.y), field(rough.theta))
    out = _estimate_batch(batch, rough_b, field(pixel_period), field(sign), n_modules, config)
    return jax.tree_util.tree_map(lambda a: a[0], out) if single else out
