"""The fine phase estimator: pose of an HP code from the phases of its dot lattice.

André et al., "Robust phase-based decoding for absolute (X, Y, Θ) positioning by vision",
IEEE T-ASE 2022 (and IJCV 2022): the dot lattice gives spectral peaks at its two fundamental
frequencies k_u, k_v; a Gaussian band-pass around each, an inverse FFT and a least-squares plane
fit of the unwrapped phase give the lattice's sub-pixel position and angle. This implementation
also uses the two diagonal peaks k_u ± k_v, refines each peak frequency from its phase plane and
re-centres the band-pass on it (a band-pass centred exactly on the peak leaves the phase of a
real local amplitude undistorted), weights the fit by the field power, and restricts it to a
mask of the periodic area that is point-symmetric about the code centre, placed in a second pass
from the first pass's pose (phase distortions of a symmetric scene are odd and cancel).

Everything here is pure, static-shaped JAX: ``estimate`` is jit-compiled, vmapped over a batch
and differentiable with respect to the snapshot pixels.
"""

from __future__ import annotations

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
    iterations : band-pass re-centring iterations per pass.
    passes : passes with a Hann window and fit weights masked to the periodic area (the first
        placed from the rough pose, later ones from the previous pass); they give the lattice
        frequencies (angle, period) and a centre.
    symmetric_passes : passes that re-measure only the centre on the snapshot apodised by the
        point-symmetric mask placed at the current centre (removes the bias of asymmetric
        content: the corner finder, ID gaps).
    border_margin : modules excluded along the code border (the ID row and its mirror).
    blur_margin : pixels added to the border margins (the PSF spreads the ID row by a few px).
    id_margin : extra modules excluded on the ID-row side only, in the frequency passes.
    corner_margin : modules excluded around the 8×8 finder corners (all four, for symmetry).
    taper : width (modules) of the mask's soft edges.
    symmetric_border, symmetric_corner, symmetric_taper : the same for the symmetric passes'
        mask (None: as above). Its edges are erf-shaped, so its pixel samples keep the mask's
        symmetry; its border (with ``blur_margin``) keeps the ID row and its mirror out.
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
    min_peak : smallest accepted fraction of the snapshot's AC energy in the fundamental band.
    max_residual : largest accepted weighted rms phase residual of a plane fit (rad).
    """

    window: str = eqx.field(static=True, default="tukey")
    bandwidth: float = eqx.field(static=True, default=0.3)
    diagonals: bool = eqx.field(static=True, default=True)
    iterations: int = eqx.field(static=True, default=2)  # ≥ 1
    passes: int = eqx.field(static=True, default=2)
    symmetric_passes: int = eqx.field(static=True, default=2)
    border_margin: float = eqx.field(static=True, default=1.0)
    blur_margin: float = eqx.field(static=True, default=2.0)
    id_margin: float = eqx.field(static=True, default=2.0)
    corner_margin: float = eqx.field(static=True, default=1.0)
    taper: float = eqx.field(static=True, default=1.0)
    symmetric_border: float | None = eqx.field(static=True, default=1.5)
    symmetric_corner: float | None = eqx.field(static=True, default=0.0)
    symmetric_taper: float | None = eqx.field(static=True, default=1.0)
    symmetric_side_border: float | None = eqx.field(static=True, default=0.0)
    symmetric_mask: str = eqx.field(static=True, default="all")
    slope_corners: str = eqx.field(static=True, default="finders")
    min_peak: float = eqx.field(static=True, default=1e-3)
    max_residual: float = eqx.field(static=True, default=1.0)

    def __check_init__(self):
        for name, allowed in (("window", ("tukey", "hann")), ("symmetric_mask", ("all", "pair")),
                              ("slope_corners", ("finders", "all"))):
            if getattr(self, name) not in allowed:
                raise ValueError(f"EstimatorConfig.{name} must be one of {allowed}, got "
                                 f"{getattr(self, name)!r}")
        if self.iterations < 1:
            raise ValueError(f"EstimatorConfig.iterations must be ≥ 1, got {self.iterations}")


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
    residual_rms : largest weighted rms phase residual of the plane fits (rad).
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
    and need no border.
    For N < 33 the margins and taper shrink (down to ¼ at N = 17) so that some area is left.
    """
    half = n_modules / 2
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
    step = _erf_step if symmetric else _smooth_step
    blur = 0.0 if module_px is None else config.blur_margin / module_px
    # the blur of the ID row reaches a fixed distance in pixels; the sides carry no ID
    side_blur = blur if not symmetric or config.symmetric_side_border is None else 0.0
    tw = taper * shrink
    inner_v = half - (border + blur) * shrink - tw / 2
    inner_u = half - (side + side_blur) * shrink - tw / 2
    body = step((inner_u - jnp.abs(u)) / tw) * step((inner_v - jnp.abs(v)) / tw)
    if not symmetric and config.id_margin:  # the ID row (v < 0) only: slopes need no symmetry
        body = body * step((inner_v - config.id_margin + v) / tw)
    corner_edge = max(half - (FINDER_SIZE + 1) - corner * shrink - tw / 2, 1.0)
    u_neg, u_pos = step((-u - corner_edge) / tw), step((u - corner_edge) / tw)
    v_neg, v_pos = step((-v - corner_edge) / tw), step((v - corner_edge) / tw)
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


def _erf_step(t):
    """Gaussian-smoothed step, 10–90 % over |t| < ½: smooth enough that its pixel samples keep
    the continuous mask's symmetry (no aliasing of a sharp edge)."""
    return 0.5 * (1 + jax.scipy.special.erf(1.81 * t))


def _disc_weight(x, y, cx, cy, radius, width):
    r = jnp.sqrt((x - cx) ** 2 + (y - cy) ** 2)
    return _smooth_step((radius - r) / width)


def _peak_search(power, fx, fy, k_expected, radius):
    """Sub-bin location of the largest spectral peak within ``radius`` of ``k_expected``."""
    s = power.shape[0]
    d2 = (fx - k_expected[0]) ** 2 + (fy - k_expected[1]) ** 2
    masked = jnp.where(d2 <= radius**2, power, -1.0)
    idx = jnp.argmax(masked)
    iy, ix = idx // s, idx % s
    logp = jnp.log(power + jnp.finfo(power.dtype).tiny)

    def offset(l_m, l_0, l_p):  # Gaussian (log-parabola) interpolation, bins
        den = l_m - 2 * l_0 + l_p
        return jnp.where(den < 0, jnp.clip(0.5 * (l_m - l_p) / den, -0.5, 0.5), 0.0)

    ox = offset(logp[iy, (ix - 1) % s], logp[iy, ix], logp[iy, (ix + 1) % s])
    oy = offset(logp[(iy - 1) % s, ix], logp[iy, ix], logp[(iy + 1) % s, ix])
    step = 2 * jnp.pi / s
    return jnp.stack([fx[iy, ix] + ox * step, fy[iy, ix] + oy * step])


def _plane_fit(field, k, xs, ys, weight_mask):
    """Weighted plane fit of the demodulated phase of ``field`` around frequency ``k``.

    Returns the refined frequency (rad/px), the phase offset γ with φ(p) = k·p + γ, the sum of
    weights and the weighted rms residual (rad).
    """
    demod = field * jnp.exp(-1j * (k[0] * xs + k[1] * ys))
    # |z|² and a guarded angle: exact zeros of the field must not give NaN derivatives
    w = weight_mask * (demod.real**2 + demod.imag**2)
    sw = jnp.sum(w)
    ref = jnp.sum(w * demod)
    ref = ref / (jnp.abs(ref) + jnp.finfo(xs.dtype).tiny)
    rotated = demod * jnp.conj(ref)
    psi = jnp.angle(jnp.where(rotated == 0, 1, rotated))
    # centred, scaled coordinates (float32 needs them)
    scale = xs.shape[0]
    xm = jnp.sum(w * xs) / sw
    ym = jnp.sum(w * ys) / sw
    xc, yc = (xs - xm) / scale, (ys - ym) / scale
    a = jnp.stack(
        [
            jnp.stack([jnp.sum(w * xc * xc), jnp.sum(w * xc * yc), jnp.sum(w * xc)]),
            jnp.stack([jnp.sum(w * xc * yc), jnp.sum(w * yc * yc), jnp.sum(w * yc)]),
            jnp.stack([jnp.sum(w * xc), jnp.sum(w * yc), sw]),
        ]
    )
    b = jnp.stack([jnp.sum(w * xc * psi), jnp.sum(w * yc * psi), jnp.sum(w * psi)])
    coef = jnp.linalg.solve(a, b)
    beta = coef[:2] / scale
    resid = psi - (coef[0] * xc + coef[1] * yc + coef[2])
    rms = jnp.sqrt(jnp.sum(w * resid**2) / sw)
    k_new = k + beta
    # φ(p) = k·p + angle(ref) + c2 + β·(p − p̄) = k_new·p + γ
    gamma = jnp.angle(ref) + coef[2] - beta[0] * xm - beta[1] * ym
    return k_new, gamma, sw, rms


def _estimate_one(snapshot, rough, pixel_period, sign, n_modules: int, config: EstimatorConfig):
    dtype = snapshot.dtype
    s = snapshot.shape[0]
    cdtype = jnp.result_type(dtype, jnp.complex64)
    xs = jnp.broadcast_to(jnp.arange(s, dtype=dtype)[None, :], (s, s))
    ys = jnp.broadcast_to(jnp.arange(s, dtype=dtype)[:, None], (s, s))
    freqs = jnp.asarray(2 * np.pi * np.fft.fftfreq(s), dtype)
    fx = jnp.broadcast_to(freqs[None, :], (s, s))
    fy = jnp.broadcast_to(freqs[:, None], (s, s))

    if config.window == "hann":
        hann = jnp.sin(jnp.pi * (jnp.arange(s, dtype=dtype) + 0.5) / s) ** 2
        window = hann[:, None] * hann[None, :]
    else:  # radial Tukey: flat core, cosine taper over the outer eighth of the radius
        r = jnp.sqrt((xs - (s - 1) / 2) ** 2 + (ys - (s - 1) / 2) ** 2) / (s / 2)
        window = jnp.where(r < 0.875, 1.0, jnp.cos(jnp.clip((r - 0.875) / 0.125, 0, 1)
                                                    * jnp.pi / 2) ** 2).astype(dtype)
    centred = snapshot - jnp.mean(snapshot)
    spectrum = jnp.fft.fft2((centred * window).astype(cdtype))
    power = jnp.abs(spectrum) ** 2

    # fundamental peaks near the rough lattice
    k0 = 2 * jnp.pi / pixel_period
    c0, s0 = jnp.cos(rough.theta), jnp.sin(rough.theta)
    ku = _peak_search(power, fx, fy, k0 * jnp.stack([c0, s0]), 0.25 * k0)
    kv = _peak_search(power, fx, fy, k0 * jnp.stack([-s0, c0]), 0.25 * k0)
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

    def fit_all(spec, ks, weight_mask):
        """Band-pass around every component at once, and fit each phase plane."""
        g = jnp.exp(-((fx[None] - ks[:, 0, None, None]) ** 2
                      + (fy[None] - ks[:, 1, None, None]) ** 2) / (2 * sigma_f**2))
        fields = jnp.fft.ifft2(spec[None] * g)
        return jax.vmap(_plane_fit, in_axes=(0, 0, None, None, None))(
            fields, ks, xs, ys, weight_mask
        )

    def mask_for(cx, cy, theta, period, symmetric=False):
        m_px = period / 2
        c, sn = jnp.cos(theta), jnp.sin(theta)
        u = (c * (xs - cx) + sn * (ys - cy)) / m_px
        v = (-sn * (xs - cx) + c * (ys - cy)) / m_px
        return periodic_area_weight(u, v, n_modules, config, symmetric, m_px) * _disc_weight(
            xs, ys, cx, cy, disc_radius - m_px, m_px
        )

    def solve_pose(kmat, gammas, weights, cx, cy):
        rhs0 = phase_pol - gammas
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
        basis = jnp.linalg.solve((coeff * w[:, None]).T @ coeff, (coeff * w[:, None]).T @ kmat)
        return centre, basis[0], basis[1]

    def hann_pass(_, carry):
        cx, cy, theta, period, ks, ku, kv, residual = carry
        weight_mask = mask_for(cx, cy, theta, period)

        def iterate(_, ks):
            return fit_all(spectrum, ks, weight_mask)[0]

        ks = jax.lax.fori_loop(0, config.iterations - 1, iterate, ks)
        ks, gammas, weights, rms = fit_all(spectrum, ks, weight_mask)
        centre, ku, kv = solve_pose(ks, gammas, weights, cx, cy)
        theta = jnp.arctan2(ku[1] - kv[0], ku[0] + kv[1])
        period = 4 * jnp.pi / (jnp.linalg.norm(ku) + jnp.linalg.norm(kv))
        return centre[0], centre[1], theta, period, ks, ku, kv, jnp.max(rms)

    def symmetric_pass(_, carry):
        # apodise the snapshot itself with the point-symmetric mask placed at the current
        # centre: the band-passed phases of a symmetric scene are odd about its centre, so the
        # fitted planes vanish exactly there (for any real band-pass). Slopes stay from above.
        cx, cy = carry
        weight_mask = mask_for(cx, cy, theta, period, symmetric=True)
        level = jnp.sum(weight_mask * snapshot) / jnp.sum(weight_mask)
        sym_spectrum = jnp.fft.fft2(((snapshot - level) * weight_mask).astype(cdtype))
        # the apodisation scales signal and noise alike: weight by |d|²/W² (regularised), not
        # by |d|² alone, so the tapered edges keep their share of the information
        fit_weight = weight_mask / (weight_mask**2 + 0.02)
        k_fit, gammas, weights, _ = fit_all(sym_spectrum, ks, fit_weight)
        # planes re-expressed with the fixed frequencies, at the current centre
        gammas = gammas + (k_fit - ks) @ jnp.stack([cx, cy])
        centre, _, _ = solve_pose(ks, gammas, weights, cx, cy)
        return centre[0], centre[1]

    carry = (rough.x, rough.y, rough.theta, jnp.asarray(pixel_period, dtype), ks, ku, kv,
             jnp.zeros((), dtype))
    cx, cy, theta, period, ks, ku, kv, residual = jax.lax.fori_loop(
        0, config.passes, hann_pass, carry
    )
    cx, cy = jax.lax.fori_loop(0, config.symmetric_passes, symmetric_pass, (cx, cy))

    theta_u = jnp.arctan2(ku[1], ku[0])
    theta_v = wrap_angle(jnp.arctan2(kv[1], kv[0]) - jnp.pi / 2)
    non_orth = wrap_angle(jnp.arctan2(kv[1], kv[0]) - theta_u - jnp.pi / 2)
    band = jnp.exp(-((fx - ku[0]) ** 2 + (fy - ku[1]) ** 2) / (2 * sigma_f**2)) + jnp.exp(
        -((fx - kv[0]) ** 2 + (fy - kv[1]) ** 2) / (2 * sigma_f**2)
    )
    # both half-planes hold the peaks (real image): count the band and its mirror
    peak_power = 2 * jnp.sum(power * band) / (jnp.sum(power) + jnp.finfo(dtype).tiny)
    theta = wrap_angle(theta)
    values = jnp.stack([cx, cy, theta, period, residual])
    status = jnp.where(
        ~jnp.all(jnp.isfinite(values)),
        NON_FINITE,
        jnp.where(
            (period < 3.0) | (period > s / 3),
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


@eqx.filter_jit
def _estimate_batch(snapshots, rough, pixel_period, sign, n_modules, config):
    fn = lambda im, r, p, sg: _estimate_one(im, r, p, sg, n_modules, config)
    return jax.vmap(fn)(snapshots, rough, pixel_period, sign)


def estimate(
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
    pixel_period : rough lattice period (px), within about 20 %; 4 px … S/4 px.
    n_modules : N (static).
    polarity : "bright", "dark", or a per-element sign (+1 bright, −1 dark).
    config : static :class:`EstimatorConfig`.

    Returns
    -------
    :class:`PhaseEstimate` with a per-element ``status``; one bad element never raises.
    """
    config = EstimatorConfig() if config is None else config
    snapshots = jnp.asarray(snapshots)
    if not jnp.issubdtype(snapshots.dtype, jnp.floating):
        snapshots = snapshots.astype(jnp.result_type(float))
    if snapshots.ndim not in (2, 3) or snapshots.shape[-1] != snapshots.shape[-2]:
        raise ValueError(f"snapshots must be (S, S) or (B, S, S), got shape {snapshots.shape}")
    single = snapshots.ndim == 2
    batch = snapshots[None] if single else snapshots
    b = batch.shape[0]
    dtype = batch.dtype

    def field(v):
        return jnp.broadcast_to(jnp.asarray(v, dtype), (b,))

    rough_b = Pose(field(rough.x), field(rough.y), field(rough.theta))
    if isinstance(polarity, str):
        if polarity not in ("bright", "dark"):
            raise ValueError(f"polarity must be 'bright' or 'dark', got {polarity!r}")
        polarity = 1.0 if polarity == "bright" else -1.0
    out = _estimate_batch(batch, rough_b, field(pixel_period), field(polarity), int(n_modules),
                          config)
    return jax.tree_util.tree_map(lambda a: a[0], out) if single else out
