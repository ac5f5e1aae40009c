"""The passes of the fine phase estimator on one snapshot: spectral peak search, frequency
passes (band-pass around each lattice component, phase-plane fit, pose solve) and symmetric
passes (centre from the phases of the point-symmetrically masked snapshot).

Every function is pure, static-shaped JAX on one snapshot (the caller vmaps); static sizes
(window sides, bin offsets) are Python ints and numpy arrays.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ._background import flatten_background
from ._phase_masks import CodeMask, mask_at, tukey_window

TWO_PI = 2 * np.pi
COMPONENTS = ((1, 0), (0, 1), (1, 1), (1, -1))
"""Lattice components used: k = m·k_u + n·k_v."""
FIRST_STEPS = 3
"""Gauss–Newton steps of a plane fit from the rough lattice (first frequency pass)."""
LATER_STEPS = 1
"""Steps from a previous pass's frequencies (one gives the same poses to 2 digits on ideal
4…12 px and noisy 8 px sets as three)."""


class Resolution(NamedTuple):
    """A frequency pass's share of the W×W spectral windows: ``pos`` the positions of its bins
    in the W-window (None: the whole), ``offsets`` their frequency offsets from the window's
    centre bin (rad/px, iFFT order), ``grid`` the coarse grid (px) of its inverse FFT."""

    pos: np.ndarray | None
    offsets: jax.Array
    grid: jax.Array


class Bands(NamedTuple):
    """The spectral windows around each lattice component (cropped once at the bins nearest
    its first frequency) and what the band-passes and the pose solve share."""

    windows: jax.Array  # (P, W, W) complex
    carriers: jax.Array  # (P, 2) rad/px: the windows' centre bins
    sigma_f: jax.Array  # σ of the Gaussian band-pass (rad/px)
    coeff: jax.Array  # (P, 2): k_j = m k_u + n k_v
    phase_pol: jax.Array  # (P,) phase (rad) of each component at the code centre


class Lattice(NamedTuple):
    """The state a frequency pass refines: centre (px), angle (rad), period (px), the
    components' frequencies ks (P, 2), the basis k_u, k_v (rad/px), the fundamentals' rms fit
    residual (rad) and their band power."""

    cx: jax.Array
    cy: jax.Array
    theta: jax.Array
    period: jax.Array
    ks: jax.Array
    ku: jax.Array
    kv: jax.Array
    residual: jax.Array
    band_power: jax.Array


def apodised_spectrum(snapshot):
    """rfft2 of the snapshot less its mean times the radial Tukey window, and its total AC
    power Σ|FFT|² over the full plane (Parseval)."""
    s = snapshot.shape[0]
    centred = snapshot - jnp.mean(snapshot)
    apodised = centred * jnp.asarray(tukey_window(s), snapshot.dtype)
    return jnp.fft.rfft2(apodised), s * s * jnp.sum(apodised**2)


def crop_spectrum(spectrum, k, offsets: np.ndarray):
    """Window of the full S×S spectrum (Hermitian: from the rfft half ``spectrum``) at the bins
    nearest ``k`` (rad/px) plus the integer bin ``offsets`` (per axis), and its centre bin's
    frequency (rad/px)."""
    s = spectrum.shape[0]
    k0 = jnp.round(k * (s / TWO_PI)).astype(jnp.int32)
    kx = ((k0[0] + offsets) % s)[None, :]
    ky = ((k0[1] + offsets) % s)[:, None]
    direct = kx <= s // 2
    vals = spectrum[jnp.where(direct, ky, (s - ky) % s), jnp.where(direct, kx, (s - kx) % s)]
    return jnp.where(direct, vals, jnp.conj(vals)), k0.astype(spectrum.real.dtype) * (TWO_PI / s)


def _peak_offset(l_m, l_0, l_p):
    """Sub-bin offset of a peak from the log-powers of three neighbouring bins (Gaussian
    interpolation), in bins."""
    den = l_m - 2 * l_0 + l_p
    return jnp.where(den < 0, jnp.clip(0.5 * (l_m - l_p) / den, -0.5, 0.5), 0.0)


def peak_search(spectrum, k_expected, radius, search: int):
    """Sub-bin location (rad/px) of the largest spectral peak within ``radius`` (rad/px) of
    ``k_expected``, searched on a ``search``-bin square."""
    s = spectrum.shape[0]
    dtype = spectrum.real.dtype
    q_search = np.arange(search) - search // 2  # bin offsets, centred
    q_search_freq = jnp.asarray(q_search * (TWO_PI / s), dtype)
    vals, carrier = crop_spectrum(spectrum, k_expected, q_search)
    power = vals.real**2 + vals.imag**2
    fx, fy = carrier[0] + q_search_freq, carrier[1] + q_search_freq
    d2 = (fx[None, :] - k_expected[0]) ** 2 + (fy[:, None] - k_expected[1]) ** 2
    idx = jnp.argmax(jnp.where(d2 <= radius**2, power, -1.0))
    iy, ix = idx // search, idx % search

    def logp(r, c):  # log-power of a bin (clipped at the window's edge)
        return jnp.log(power[jnp.minimum(jnp.maximum(r, 0), search - 1),
                             jnp.minimum(jnp.maximum(c, 0), search - 1)]
                       + jnp.finfo(dtype).tiny)

    l0 = logp(iy, ix)
    ox = _peak_offset(logp(iy, ix - 1), l0, logp(iy, ix + 1))
    oy = _peak_offset(logp(iy - 1, ix), l0, logp(iy + 1, ix))
    return jnp.stack([fx[ix] + ox * (TWO_PI / s), fy[iy] + oy * (TWO_PI / s)])


def window_offsets(crop: int) -> np.ndarray:
    """Integer bin offsets of a W-bin window, in iFFT order."""
    return np.round(np.fft.fftfreq(crop) * crop).astype(np.int32)


def resolution(width: int, crop: int, size: int, dtype) -> Resolution:
    """The central ``width`` bins of the W = ``crop`` windows of an S = ``size`` spectrum."""
    q = window_offsets(width)
    offsets = jnp.asarray(q * (TWO_PI / size), dtype)
    if width >= crop:
        return Resolution(None, offsets, jnp.asarray(np.arange(crop) * (size / crop), dtype))
    return Resolution(q % crop, offsets, jnp.asarray(np.arange(width) * (size / width), dtype))


def bandpass(vals, carrier, k, offsets, sigma_f):
    """Gaussian band-pass (σ ``sigma_f`` rad/px) at ``k`` of a spectral window ``vals`` centred
    on the bin ``carrier`` (rad/px), its bins at ``offsets`` (rad/px) from it: the filtered
    window and the power in the band Σ|F|²·g."""
    fx, fy = carrier[0] + offsets, carrier[1] + offsets
    gx = jnp.exp(-((fx - k[0]) ** 2) / (2 * sigma_f**2))
    gy = jnp.exp(-((fy - k[1]) ** 2) / (2 * sigma_f**2))
    filtered = vals * gy[:, None] * gx[None, :]
    return filtered, jnp.sum((filtered * jnp.conj(vals)).real)


def plane_fit(base, dk, grid, weight_mask, size, steps: int = FIRST_STEPS):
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

    def step(k):
        ex = jnp.exp(-1j * k[0] * grid)
        ey = jnp.exp(-1j * k[1] * grid)
        cols = weighted @ jnp.stack([ex, ex * gc, ex * gc * gc], axis=1)  # (W, 3): 1, x, x²
        rows = jnp.stack([ey, ey * gc, ey * gc * gc])  # (3, W): 1, y, y²
        mom = rows @ cols  # [a, b] = Σ ω z y^a x^b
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
        return k + beta, gamma, h[0, 0]

    k = dk
    for _ in range(steps):  # unrolled: a loop costs more than its body under vmap
        k, gamma, coherent = step(k)
    # rms from the weighted mean cosine of the residual phase (last step), weights m|z|²
    rms = jnp.sqrt(jnp.maximum(2 * (1 - coherent / sw), 0.0))
    # weight of this component (for the pose solve): Σ m|z|² times its coherence⁵, coherence
    # = Σ m|z|² cos(res) / Σ m|z|² (≈ 1 for a clean field, small where noise dominates): noise
    # adds to Σ m|z|² but not to the coherent part, and a weak component (a diagonal of a
    # small noisy patch) then counts little instead of bringing its 2π errors
    coherence = jnp.clip(coherent / sw, 0.0, 1.0)
    return k - dk, gamma, sw * coherence**5, rms


def fit_components(bands: Bands, ks, weight_mask, res: Resolution, size: int,
                   steps: int = FIRST_STEPS):
    """Band-pass around each component of ``ks`` (the first len(ks) of ``bands``) at once,
    and fit each phase plane on the grid of ``res``: refined frequencies (rad/px), phases at
    the origin, weights, rms residuals, band powers."""
    n = ks.shape[0]
    windows = bands.windows[:n]
    vals = windows if res.pos is None else windows[:, res.pos][:, :, res.pos]
    filtered, band = jax.vmap(bandpass, in_axes=(0, 0, 0, None, None))(
        vals, bands.carriers[:n], ks, res.offsets, bands.sigma_f)
    bases = jnp.fft.ifft2(filtered)
    fit = functools.partial(plane_fit, steps=steps)
    beta, gamma, sw, rms = jax.vmap(fit, in_axes=(0, 0, None, None, None))(
        bases, ks - bands.carriers[:n], res.grid, weight_mask, size)
    return ks + beta, gamma, sw, rms, band


def solve_pose(kmat, gammas, weights, cx, cy, bands: Bands):
    """Centre (px) and lattice basis (k_u, k_v, rad/px) from the components' frequencies
    ``kmat`` (P, 2), phases at the origin and weights; 2kπ ambiguities resolved from (cx, cy)
    with the fundamentals first, then the diagonals from that centre."""
    rhs0 = bands.phase_pol[: kmat.shape[0]] - gammas
    cr = jnp.stack([cx, cy])
    n_f = jnp.round((kmat[:2] @ cr - rhs0[:2]) / (2 * jnp.pi))
    c_f = jnp.linalg.solve(kmat[:2], rhs0[:2] + 2 * jnp.pi * n_f)
    n_all = jnp.round((kmat @ c_f - rhs0) / (2 * jnp.pi))
    rhs = rhs0 + 2 * jnp.pi * n_all
    w = weights / jnp.sum(weights)
    normal = (kmat * w[:, None]).T @ kmat
    centre = jnp.linalg.solve(normal, (kmat * w[:, None]).T @ rhs)
    # lattice basis (k_u, k_v) from all observed components, weighted
    cf = bands.coeff[: kmat.shape[0]]
    basis = jnp.linalg.solve((cf * w[:, None]).T @ cf, (cf * w[:, None]).T @ kmat)
    return centre, basis[0], basis[1]


def frequency_pass(state: Lattice, bands: Bands, mask: CodeMask, res: Resolution, size: int,
                   *, steps: int, n_fit: int, iterations: int) -> Lattice:
    """One frequency pass: the fit weights masked to the periodic area placed at the state's
    pose, ``iterations`` band-pass re-centrings of the first ``n_fit`` components (the last
    with ``steps`` Gauss–Newton steps), the pose solve; the other components follow from the
    new lattice basis."""
    weight_mask = mask_at(mask, state.cx, state.cy, state.theta, state.period,
                          res.grid[None, :], res.grid[:, None], size / 2 - 3.0)
    ks = state.ks[:n_fit]
    for _ in range(iterations - 1):  # static, short: unrolled
        ks = fit_components(bands, ks, weight_mask, res, size)[0]
    ks, gammas, weights, rms, band = fit_components(bands, ks, weight_mask, res, size, steps)
    centre, ku, kv = solve_pose(ks, gammas, weights, state.cx, state.cy, bands)
    if n_fit < bands.coeff.shape[0]:  # the other components from the lattice basis
        ks = bands.coeff @ jnp.stack([ku, kv])
    theta = jnp.arctan2(ku[1] - kv[0], ku[0] + kv[1])
    period = 4 * jnp.pi / (jnp.linalg.norm(ku) + jnp.linalg.norm(kv))
    # the fit residual of the fundamentals (the diagonals of a small noisy patch can be
    # noise-dominated; they then weigh little in the pose, and need not fail it)
    return Lattice(centre[0], centre[1], theta, period, ks, ku, kv, jnp.max(rms[:2]),
                   band[0] + band[1])


def _window_at(snapshot, cx, cy, side: int):
    """The symmetric passes' ``side``-px window of the snapshot about (cx, cy) and its pixel
    coordinates (x, y): from even coordinates (the level's pixel subset is the same as on the
    whole snapshot)."""
    s = snapshot.shape[0]
    dtype = snapshot.dtype
    if side >= s:
        pix = jnp.arange(s, dtype=dtype)
        return snapshot, pix, pix

    def start(c):
        return jnp.clip(2 * jnp.round((c - (side - 1) / 2) / 2), 0, s - side).astype(jnp.int32)

    x0, y0 = start(cx), start(cy)
    offsets = jnp.arange(side, dtype=dtype)
    return (jax.lax.dynamic_slice(snapshot, (y0, x0), (side, side)),
            x0.astype(dtype) + offsets, y0.astype(dtype) + offsets)


def symmetric_pass(snapshot, cx, cy, lattice: Lattice, phase_pol, mask: CodeMask, *,
                   side: int, with_disc: bool):
    """New centre (px) from the phases, at the lattice frequencies, of the snapshot apodised by
    the point-symmetric mask placed at the current centre (cx, cy), on a ``side``-px window
    (``with_disc``: times the snapshot's disc).

    The transform of a real scene point-symmetric about c is e^(−i k·c) times a real function,
    so at each lattice frequency k_j (fixed from the frequency passes) the phase of
    D_j = Σ_p m(p)·f(p)·e^(−i k_j·(p − c₀)) is φ_j − k_j·(c − c₀) (φ_j the component's
    phase at the centre: polarity, odd centre), f the snapshot less its level and ramp and
    divided by its contrast gradient, fitted under the mask (``_background``: odd about c₀,
    they would move the phases). A separable sum: one (S, S) × (S, 2P) real matrix product,
    then P dot products along y.
    """
    ks = lattice.ks
    part, px_x, px_y = _window_at(snapshot, cx, cy, side)
    full_mask = mask_at(mask, cx, cy, lattice.theta, lattice.period, px_x[None, :],
                        px_y[:, None], snapshot.shape[0] / 2 - 3.0, symmetric=True,
                        disc=with_disc)
    masked = flatten_background(part, full_mask, px_x - cx, px_y - cy)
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
