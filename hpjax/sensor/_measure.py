"""Force and displacements from the two codes' pose streams; contact detection.

André et al., "Sensing forces and displacements with HP codes" (IEEE T-ASE 2022): one code on
the part of the sensor fixed to the robot, one on the mobile tip. Their relative pose, in the
fixed code's axes, gives the force ``F = k·δy`` along the sensor axis (the fixed code's v
axis) and the out-of-axis motions δx, δθ (couplings, misalignment, sliding); the mobile
code's own motion after the first contact gives the object's displacement ``δm = y_m − y_mc``.
"""

from __future__ import annotations

import math

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Bool, Float, Int

from .._pose import Pose, wrap_angle
from ._checks import as_float_array, check_finite, check_positive
from ._joint import CTJoint

PoseStream = Pose | Float[ArrayLike, "_T 3"]


def _pose_array(p: PoseStream, name: str) -> Array:
    a = p.as_array() if isinstance(p, Pose) else as_float_array(p, name)
    if a.ndim != 2 or a.shape[-1] != 3:
        raise ValueError(f"{name} must be a batched Pose or a (T, 3) array, got shape {a.shape}")
    check_finite(a, name)
    return a


def relative_pose(
    fixed: PoseStream,
    mobile: PoseStream,
    pixel_size: Float[ArrayLike, "..."],
    *,
    length_unit: float = 1e-6,
) -> Float[Array, "_T 3"]:
    """Pose of the mobile code in the axes of the fixed code: ``[..., (x, y, θ)]`` in m, m, rad.

    ``R(−θ_f)·(p_m − p_f)·s·length_unit`` and ``θ_m − θ_f`` (wrapped), with s the pixel size
    (physical units per px, µm by convention, hence ``length_unit = 1e-6`` m per unit); the
    poses in px and rad (θ clockwise on screen).
    """
    f = _pose_array(fixed, "fixed")
    m = _pose_array(mobile, "mobile")
    if f.shape != m.shape:
        raise ValueError(f"fixed and mobile have mismatched lengths: {f.shape[0]} and {m.shape[0]}")
    s = jnp.broadcast_to(as_float_array(pixel_size, "pixel_size"), f.shape[:1])
    check_positive(s, "pixel_size")
    return _relative_core(f, m, s, float(length_unit))


@eqx.filter_jit
def _relative_core(f, m, s, length_unit):
    c, sn = jnp.cos(f[:, 2]), jnp.sin(f[:, 2])
    dx, dy = m[:, 0] - f[:, 0], m[:, 1] - f[:, 1]
    scale = s * length_unit
    u = (c * dx + sn * dy) * scale
    v = (-sn * dx + c * dy) * scale
    return jnp.stack([u, v, wrap_angle(m[:, 2] - f[:, 2])], axis=-1)


# ------------------------------------------------------------------------------------------
# contact detection


_MAD_DOF = 0.368
"""Effective χ² degrees of freedom per sample of the 1.4826·MAD scale estimate (Gaussian
data: var(σ̂/σ) ≈ 1.36/n, so ν ≈ n/2.72)."""


def _upper_tail(x: np.ndarray) -> np.ndarray:
    return 0.5 * np.vectorize(math.erfc)(np.asarray(x) / math.sqrt(2.0))


def contact_threshold(
    false_alarm: float, n_test: int, n_consecutive: int, n_baseline: int | None = None
) -> float:
    """Threshold h (in σ̂) of the run rule of :func:`detect_contact`.

    An alarm is ``n_consecutive`` (m) samples in a row beyond ``μ̂ ± h·σ̂`` on one side. For
    i.i.d. Gaussian noise and no contact, with μ, σ known, one position starts such a run with
    probability ``2·q^m`` (q = 1 − Φ(h)); the union bound over the ``n_test`` tested positions
    gives P(false alarm in the record) ≤ 2·n_test·q^m. With ``n_baseline`` given, μ̂ (median,
    variance π/2·σ²/n) and σ̂ (1.4826·MAD, σ̂²/σ² ≈ χ²_ν/ν with ν ≈ 0.37·n, Wilson–Hilferty)
    are estimates, and the bound is averaged over their sampling distribution (Gauss–Hermite
    quadrature): a short baseline raises h. h solves ``bound(h) = false_alarm`` (bisection).
    """
    if not 0 < false_alarm < 1:
        raise ValueError(f"false_alarm must be in (0, 1), got {false_alarm}")
    m = int(n_consecutive)
    n_test = max(int(n_test), 1)
    if n_baseline is None:
        e = np.zeros(1)
        r = np.ones(1)
        w = np.ones((1, 1))
    else:
        z, wz = np.polynomial.hermite_e.hermegauss(24)
        wz = wz / wz.sum()
        e = z * math.sqrt(math.pi / (2 * n_baseline))  # (μ̂ − μ)/σ
        nu = max(_MAD_DOF * n_baseline, 1.0)
        a = 2.0 / (9.0 * nu)
        r = np.sqrt(np.maximum(1 - a + z * math.sqrt(a), 1e-3) ** 3)  # σ̂/σ
        w = wz[:, None] * wz[None, :]

    def bound(h: float) -> float:
        up = _upper_tail(h * r[None, :] + e[:, None])
        dn = _upper_tail(h * r[None, :] - e[:, None])
        per = np.minimum(1.0, n_test * (up**m + dn**m))
        return float(np.sum(w * per))

    lo, hi = 0.0, 40.0
    for _ in range(80):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if bound(mid) > false_alarm else (lo, mid)
    return hi


class Contact(eqx.Module):
    """Result of :func:`detect_contact` (a batch when vmapped).

    Attributes
    ----------
    index : first sample in contact (``ceil`` of the onset), −1 when not detected.
    onset : sub-sample onset (sample units) from a hinge fit around the alarm.
    alarm : sample at which the run rule fired (−1 when not detected).
    detected : whether the signal left the baseline.
    baseline, sigma : robust baseline level and noise std (median, 1.4826·MAD of the first
        ``n_baseline`` samples), in the signal's unit.
    threshold : h (σ units). false_alarm : the nominal false-alarm probability over the record.
    """

    index: Int[Array, "*batch"]
    onset: Float[Array, "*batch"]
    alarm: Int[Array, "*batch"]
    detected: Bool[Array, "*batch"]
    baseline: Float[Array, "*batch"]
    sigma: Float[Array, "*batch"]
    threshold: Float[Array, "*batch"]
    false_alarm: Float[Array, "*batch"]


def detect_contact(
    signal: Float[ArrayLike, " T"],
    *,
    n_baseline: int = 50,
    false_alarm: float = 1e-3,
    n_consecutive: int = 3,
    threshold: float | None = None,
    lookback: int = 10,
    n_after: int | None = None,
    resolution: int = 8,
) -> Contact:
    """First contact: when the relative displacement (e.g. ``dy``) leaves its rest level.

    Rule: the first ``n_baseline`` samples are contact-free; their median and 1.4826·MAD give a
    robust level μ and noise σ. An alarm is the first run of ``n_consecutive`` samples beyond
    ``threshold``·σ on the same side (after the baseline). The default threshold bounds the
    probability of a false alarm anywhere in a contact-free record of i.i.d. Gaussian noise by
    ``false_alarm``, the baseline estimates' own scatter included (:func:`contact_threshold`;
    measured on 4000 records of 600 samples, 50 of baseline: 0.05 → 0.038, 0.01 → 0.0085). The
    onset is then refined by a least-squares hinge ``μ + β·max(0, i − c)`` over the samples
    from ``lookback`` before the run to ``n_after`` (default ``n_consecutive``) after the alarm,
    c on a grid of 1/``resolution`` sample.

    jit/vmap-able (static sizes); never raises on traced input.
    """
    y = as_float_array(signal, "signal")
    if y.ndim != 1:
        raise ValueError(f"signal must be 1-D, got shape {y.shape}")
    T = y.shape[0]
    m = int(n_consecutive)
    if not 3 <= n_baseline <= T - m:
        raise ValueError(
            f"n_baseline must be in [3, T − n_consecutive] = [3, {T - m}], got {n_baseline}"
        )
    check_finite(y, "signal")
    n_after = m if n_after is None else int(n_after)
    h = (
        contact_threshold(false_alarm, T - n_baseline, m, n_baseline)
        if threshold is None
        else float(threshold)
    )
    return _detect_core(y, n_baseline, m, h, float(false_alarm), int(lookback), n_after,
                        int(resolution))


@eqx.filter_jit
def _detect_core(y, n_baseline, m, h, false_alarm, lookback, n_after, resolution):
    T = y.shape[0]
    base = y[:n_baseline]
    mu = jnp.median(base)
    sigma = 1.4826 * jnp.median(jnp.abs(base - mu))
    sigma = jnp.where(sigma > 0, sigma, jnp.finfo(y.dtype).tiny)
    z = (y - mu) / sigma

    def runs(mask):
        c = jnp.concatenate([jnp.zeros((1,), jnp.int32), jnp.cumsum(mask.astype(jnp.int32))])
        i = jnp.arange(T)
        lo = jnp.clip(i + 1 - m, 0, T)
        return (c[i + 1] - c[lo]) == m

    i = jnp.arange(T)
    alarm_mask = (runs(z > h) | runs(z < -h)) & (i >= n_baseline + m - 1)
    detected = jnp.any(alarm_mask)
    alarm = jnp.argmax(alarm_mask)
    first = alarm - m + 1

    # hinge refinement on a grid of onsets c in [first - lookback - 1, first]
    n_grid = (lookback + 1) * resolution + 1
    c = (first - lookback - 1).astype(y.dtype) + jnp.arange(n_grid, dtype=y.dtype) / resolution
    window = (i >= first - 2 * lookback - 1) & (i <= alarm + n_after)
    r = jnp.where(window, y - mu, 0.0)
    x = jnp.maximum(i[None, :].astype(y.dtype) - c[:, None], 0.0) * window[None, :]
    sxx = jnp.sum(x * x, axis=1)
    sxy = jnp.sum(x * r[None, :], axis=1)
    sse = jnp.sum(r * r) - sxy**2 / jnp.where(sxx > 0, sxx, 1.0)
    onset = c[jnp.argmin(sse)]
    index = jnp.clip(jnp.ceil(onset).astype(jnp.int32), 0, T - 1)
    index = jnp.where(detected, index, -1)
    return Contact(
        index=index,
        onset=jnp.where(detected, onset, jnp.nan),
        alarm=jnp.where(detected, alarm, -1).astype(jnp.int32),
        detected=detected,
        baseline=mu,
        sigma=sigma,
        threshold=jnp.asarray(h, y.dtype),
        false_alarm=jnp.asarray(false_alarm, y.dtype),
    )


# ------------------------------------------------------------------------------------------
# the sensor reading


class Reading(eqx.Module):
    """Sensor quantities of a stream of T frames (SI units), from :func:`measure`.

    Attributes
    ----------
    dx, dy, dtheta : relative pose of the mobile code in the fixed code's axes minus its rest
        value (m, m, rad): dy along the sensor axis, dx and dtheta out of axis.
    force : force on the object (N), ``−direction·k·dy`` (positive in compression).
    dm : object displacement (m) ``δm = y_m − y_mc``: the mobile code's motion along the push
        direction since the contact sample (0 there; before contact it is the approach).
    contact : :class:`Contact` found on ``dy``.
    rest : the rest relative pose (m, m, rad): median over the baseline samples.
    stiffness : k used (N/m).
    """

    dx: Float[Array, " T"]
    dy: Float[Array, " T"]
    dtheta: Float[Array, " T"]
    force: Float[Array, " T"]
    dm: Float[Array, " T"]
    contact: Contact
    rest: Float[Array, "3"]
    stiffness: Float[Array, ""]


def measure(
    fixed: PoseStream,
    mobile: PoseStream,
    joint: CTJoint | Float[ArrayLike, ""],
    pixel_size: Float[ArrayLike, "..."],
    *,
    length_unit: float = 1e-6,
    direction: int = 1,
    n_baseline: int = 50,
    false_alarm: float = 1e-3,
    n_consecutive: int = 3,
    threshold: float | None = None,
) -> Reading:
    """Force, displacements and contact from the fixed and mobile codes' pose streams.

    Parameters
    ----------
    fixed, mobile : (T,) batched :class:`hpjax.Pose` (px, rad) or (T, 3) arrays, one frame per
        sample; the first ``n_baseline`` frames must be free of force (before contact).
    joint : a :class:`CTJoint` or a calibrated stiffness k (N/m).
    pixel_size : physical units per px (µm/px by convention), scalar or per frame.
    length_unit : metres per physical unit (1e-6 for µm).
    direction : +1 when the robot pushes the tip along the fixed code's +v axis, −1 along −v.
        Pushing, the tip lags behind the base, so ``force = −direction·k·dy`` ≥ 0 and
        ``dm = direction·(y_m − y_mc)`` ≥ 0 in compression.
    n_baseline, false_alarm, n_consecutive, threshold : contact rule, see :func:`detect_contact`.

    Notes
    -----
    δm is measured along the sensor axis (the fixed code's v axis at rest) in the camera frame,
    which assumes a camera fixed with respect to the object (André et al.).
    """
    if direction not in (1, -1):
        raise ValueError(f"direction must be +1 or -1, got {direction}")
    f = _pose_array(fixed, "fixed")
    mob = _pose_array(mobile, "mobile")
    if f.shape != mob.shape:
        raise ValueError(
            f"fixed and mobile have mismatched lengths: {f.shape[0]} and {mob.shape[0]}"
        )
    T = f.shape[0]
    if not 3 <= n_baseline <= T - n_consecutive:
        raise ValueError(
            f"n_baseline must be in [3, T − n_consecutive] = [3, {T - n_consecutive}], got "
            f"{n_baseline}"
        )
    s = jnp.broadcast_to(as_float_array(pixel_size, "pixel_size"), (T,))
    check_positive(s, "pixel_size")
    k = joint.stiffness if isinstance(joint, CTJoint) else as_float_array(joint, "joint")
    h = (
        contact_threshold(false_alarm, T - n_baseline, n_consecutive, n_baseline)
        if threshold is None
        else float(threshold)
    )
    return _measure_core(f, mob, k, s, float(length_unit), direction, int(n_baseline),
                         float(false_alarm), int(n_consecutive), h)


@eqx.filter_jit
def _measure_core(f, mob, k, s, length_unit, direction, n_baseline, false_alarm,
                  n_consecutive, h):
    rel = _relative_core(f, mob, s, length_unit)
    rest = jnp.median(rel[:n_baseline], axis=0)
    d = rel - rest[None, :]
    dtheta = wrap_angle(d[:, 2])
    contact = detect_contact(
        d[:, 1], n_baseline=n_baseline, false_alarm=false_alarm, n_consecutive=n_consecutive,
        threshold=h,
    )
    # the mobile code's position along the sensor axis (camera frame), in m
    theta0 = jnp.median(f[:n_baseline, 2])
    ym = (-jnp.sin(theta0) * mob[:, 0] + jnp.cos(theta0) * mob[:, 1]) * s * length_unit
    i_c = jnp.where(contact.index >= 0, contact.index, 0)
    dm = direction * (ym - ym[i_c])
    return Reading(
        dx=d[:, 0],
        dy=d[:, 1],
        dtheta=dtheta,
        force=-direction * k * d[:, 1],
        dm=dm,
        contact=contact,
        rest=rest,
        stiffness=jnp.asarray(k),
    )


def repeatability(
    fixed: Pose | Float[ArrayLike, "_R _T 3"],
    mobile: Pose | Float[ArrayLike, "_R _T 3"],
    pixel_size: Float[ArrayLike, ""],
    *,
    length_unit: float = 1e-6,
) -> Float[Array, "3"]:
    """Run-to-run repeatability (std over R runs, rms over the T frames) of the relative pose.

    For the rigid-support test of André et al. (two codes on one rigid part, R = 10 runs of the
    same robot motion): returns the std of (x, y, θ) of the relative pose in m, m, rad (they
    report 111 nm, 41 nm, 69 µrad). Std with ddof = 1.
    """
    f = fixed.as_array() if isinstance(fixed, Pose) else as_float_array(fixed, "fixed")
    m = mobile.as_array() if isinstance(mobile, Pose) else as_float_array(mobile, "mobile")
    if f.ndim != 3 or f.shape != m.shape or f.shape[0] < 2:
        raise ValueError(
            f"fixed and mobile must be (R ≥ 2, T, 3) runs of the same shape, got {f.shape} and "
            f"{m.shape}"
        )
    check_finite(f, "fixed")
    check_finite(m, "mobile")
    s = as_float_array(pixel_size, "pixel_size")
    check_positive(s, "pixel_size")
    return _repeatability_core(f, m, s, float(length_unit))


@eqx.filter_jit
def _repeatability_core(f, m, pixel_size, length_unit):
    R, T = f.shape[:2]
    rel = relative_pose(
        f.reshape(R * T, 3), m.reshape(R * T, 3), pixel_size, length_unit=length_unit
    ).reshape(R, T, 3)
    rel = rel.at[..., 2].set(wrap_angle(rel[..., 2] - rel[:1, :, 2]))
    return jnp.sqrt(jnp.mean(jnp.var(rel, axis=0, ddof=1), axis=0))


