"""Simulations of the CT-joint sensor experiments of André et al. (IEEE T-ASE 2022).

(a) :func:`simulate_calibration`: compressions against a noisy reference force sensor;
(b) :func:`simulate_rigid_support`: both codes on one rigid part (repeatability);
(c) :func:`simulate_compression`: transverse compression of a single fibre (free motion,
    rolling/sliding, compression; contact law :class:`~hpjax.sensor.FibreContact`), as code
    pose streams with HP-code measurement noise, plus a noisy reference force.

Pure JAX functions of a PRNG key (vmap over keys for Monte-Carlo studies), SI units except the
poses (px, rad, θ clockwise on screen) with the pixel size in µm/px.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float, Int, PRNGKeyArray

from .._pose import Pose, wrap_angle
from ._fibre import FibreContact
from ._joint import CTJoint

K_MEASURED = 667.0
"""Calibrated stiffness (N/m) of André et al.'s sensors (667 ± 1 N/m)."""
PUBLISHED_JOINT = (169e9, 500e-6, 100e-6, 6e-3)
"""(E, w, t, L) of the published CT-joint (SI): k = 782 N/m in theory."""
REFERENCE_NOISE = 0.27e-3
"""Reference force sensor noise (N), 200 mN range."""
REPEATABILITY = (111e-9, 41e-9, 69e-6)
"""Rigid-support repeatability (x, y: m; θ: rad) over 10 runs."""


def published_joint() -> CTJoint:
    """The CT-joint of André et al.: E = 169 GPa, w = 500 µm, t = 100 µm, L = 6 mm."""
    return CTJoint(*PUBLISHED_JOINT)


def _spread_offsets(n: int, spread: float) -> np.ndarray:
    if n == 1:
        return np.zeros(1)
    u = np.linspace(-1.0, 1.0, n)
    return spread * u / np.std(u, ddof=1)


# ------------------------------------------------------------------------------------------
# (a) calibration


class CalibrationData(NamedTuple):
    """Simulated calibration compressions, arrays (n_sensors, n_compressions, n_points).

    ``displacement``: measured δy (m, HP-code noise included); ``force``: reference force (N);
    ``displacement_true``; ``k_true`` (n_sensors,) N/m; ``offset_true`` (n_sensors,
    n_compressions) N; ``force_noise``, ``displacement_noise`` the stds used.
    """

    displacement: Float[Array, "S C N"]
    force: Float[Array, "S C N"]
    displacement_true: Float[Array, "S C N"]
    k_true: Float[Array, " S"]
    offset_true: Float[Array, "S C"]
    force_noise: float
    displacement_noise: float


@eqx.filter_jit
def simulate_calibration(
    key: PRNGKeyArray,
    *,
    stiffness: float = K_MEASURED,
    k_spread: float = 1.0,
    n_sensors: int = 3,
    n_compressions: int = 20,
    n_points: int = 100,
    force_max: float = 0.2,
    force_noise: float = REFERENCE_NOISE,
    displacement_noise: float = 60e-9,
    offset_std: float = 0.5e-3,
    dtype=None,
) -> CalibrationData:
    """Compressions of several sensors against a reference force sensor.

    Sensor s has stiffness ``stiffness + k_spread·u_s`` with u symmetric and of sample std 1
    (so the sensors' mean is exactly ``stiffness`` and their std ``k_spread``). Each compression
    loads the tip from 0 to ``force_max`` in ``n_points`` equal displacement steps; the reference
    reads ``k·δy + offset + N(0, force_noise²)`` (a tare offset per compression, std
    ``offset_std``) and the codes read ``δy + N(0, displacement_noise²)`` (60 nm: the paper's
    0.04 mN HP-code force noise at 667 N/m).
    """
    dtype = jnp.result_type(float) if dtype is None else dtype
    k = jnp.asarray(stiffness + _spread_offsets(n_sensors, k_spread), dtype)
    k1, k2, k3 = jax.random.split(key, 3)
    u = jnp.linspace(0.0, 1.0, n_points, dtype=dtype)
    u = jnp.broadcast_to(u, (n_sensors, n_compressions, n_points))
    d_true = (force_max / k)[:, None, None] * u
    offset = offset_std * jax.random.normal(k1, (n_sensors, n_compressions), dtype)
    f = k[:, None, None] * d_true + offset[:, :, None]
    f = f + force_noise * jax.random.normal(k2, f.shape, dtype)
    d = d_true + displacement_noise * jax.random.normal(k3, f.shape, dtype)
    return CalibrationData(d, f, d_true, k, offset, force_noise, displacement_noise)


# ------------------------------------------------------------------------------------------
# (b) rigid support


def code_noise_from_repeatability(
    rep_x: float = REPEATABILITY[0], rep_y: float = REPEATABILITY[1],
    rep_theta: float = REPEATABILITY[2],
) -> tuple[float, float, float]:
    """Per-code noise (σ_xy in m, σ_θ in rad) and code separation (m) that explain a relative
    repeatability (x, y, θ) when the codes are separated along the sensor axis y.

    Model: independent isotropic position noise σ_xy and angle noise σ_θ on each code; the
    relative pose in the fixed code's axes then has std √2·σ_xy along y, √2·σ_θ in θ and
    √(2σ_xy² + (σ_θ·d)²) along x (the fixed code's angle noise swings the mobile code, d away).
    For the published 111 nm, 41 nm, 69 µrad: σ_xy = 29 nm, σ_θ = 49 µrad, d = 2.1 mm.
    """
    if not rep_x > rep_y > 0 or rep_theta <= 0:
        raise ValueError("need rep_x > rep_y > 0 and rep_theta > 0")
    s_xy = rep_y / math.sqrt(2)
    s_th = rep_theta / math.sqrt(2)
    return s_xy, s_th, math.sqrt(rep_x**2 - rep_y**2) / s_th


class PoseStreams(NamedTuple):
    """Simulated code poses (px, rad) with the pixel size (µm/px) and ground truth."""

    fixed: Pose
    mobile: Pose
    pixel_size: float


def _code_poses(
    key, base_xy_um, theta0, rel_uv_um, rel_theta, pixel_size, code_noise, angle_noise, dtype
):
    """Image poses of the two codes (+ noise): fixed at base_xy (µm, image frame), mobile at
    base + R(θ_f)·rel_uv in the fixed code's axes."""
    kf, km, kt1, kt2 = jax.random.split(key, 4)
    shape = base_xy_um.shape[:-1]
    th_f = theta0 + angle_noise * jax.random.normal(kt1, shape, dtype)
    c, s = jnp.cos(theta0), jnp.sin(theta0)
    mx = base_xy_um[..., 0] + c * rel_uv_um[..., 0] - s * rel_uv_um[..., 1]
    my = base_xy_um[..., 1] + s * rel_uv_um[..., 0] + c * rel_uv_um[..., 1]
    noise_px = code_noise * 1e6 / pixel_size
    nf = noise_px * jax.random.normal(kf, shape + (2,), dtype)
    nm = noise_px * jax.random.normal(km, shape + (2,), dtype)
    fixed = Pose(
        base_xy_um[..., 0] / pixel_size + nf[..., 0], base_xy_um[..., 1] / pixel_size + nf[..., 1],
        wrap_angle(th_f),
    )
    # the measured mobile pose is expressed through the fixed code's *true* axes; the angle noise
    # of the fixed code enters the relative pose when the user rotates into its measured axes
    th_m = theta0 + rel_theta + angle_noise * jax.random.normal(kt2, shape, dtype)
    mobile = Pose(mx / pixel_size + nm[..., 0], my / pixel_size + nm[..., 1], wrap_angle(th_m))
    return fixed, mobile


@eqx.filter_jit
def simulate_rigid_support(
    key: PRNGKeyArray,
    *,
    n_runs: int = 10,
    n_frames: int = 50,
    pixel_size: float = 0.5,
    code_noise: float | None = None,
    angle_noise: float | None = None,
    separation: float | None = None,
    theta0: float = 0.01,
    stroke: float = 100e-6,
    dtype=None,
) -> PoseStreams:
    """Rigid-support test: both codes on one rigid part moved by the robot, ``n_runs`` runs.

    Each run moves the part through the same ``n_frames`` positions along a ``stroke`` (m)
    along the sensor axis; the codes are ``separation`` (m) apart along y. Noise defaults come
    from :func:`code_noise_from_repeatability` of the published repeatability. Poses have shape
    (n_runs, n_frames); measure with :func:`hpjax.sensor.repeatability`.
    """
    dtype = jnp.result_type(float) if dtype is None else dtype
    s_xy, s_th, sep = code_noise_from_repeatability()
    code_noise = s_xy if code_noise is None else code_noise
    angle_noise = s_th if angle_noise is None else angle_noise
    separation = sep if separation is None else separation
    t = jnp.linspace(0.0, 1.0, n_frames, dtype=dtype)
    travel_um = stroke * 1e6 * t
    base = jnp.stack(
        [1000.0 - math.sin(theta0) * travel_um, 1000.0 + math.cos(theta0) * travel_um], -1
    )
    base = jnp.broadcast_to(base, (n_runs, n_frames, 2))
    rel = jnp.broadcast_to(jnp.asarray([0.0, separation * 1e6], dtype), (n_runs, n_frames, 2))
    fixed, mobile = _code_poses(
        key, base, theta0, rel, jnp.zeros((), dtype), pixel_size, code_noise, angle_noise, dtype
    )
    return PoseStreams(fixed, mobile, pixel_size)


# ------------------------------------------------------------------------------------------
# (c) single-fibre compression


PHASES = ("free", "rigid-body", "compression")
"""Phase labels of :class:`CompressionData`: 0 free motion, 1 rolling/sliding, 2 compression
(the rigid-body motion carries < 5 % of the fibre's tangent compliance)."""


class CompressionData(NamedTuple):
    """A simulated fibre compression: code pose streams and ground truth, T samples.

    ``fixed``, ``mobile``: Pose (T,) (px, rad); ``pixel_size`` µm/px; ``time`` (s);
    ``force`` true force (N); ``reference_force`` noisy reference (N); ``dm`` true object
    displacement (m, 0 before contact); ``dy``, ``dx``, ``dtheta`` true relative displacements
    (m, m, rad); ``contact_time`` (samples, continuous); ``contact_index`` first sample in
    contact; ``phase`` (T,) labels (``PHASES``); ``stiffness`` k (N/m); ``fibre``.
    """

    fixed: Pose
    mobile: Pose
    pixel_size: float
    time: Float[Array, " T"]
    force: Float[Array, " T"]
    reference_force: Float[Array, " T"]
    dm: Float[Array, " T"]
    dy: Float[Array, " T"]
    dx: Float[Array, " T"]
    dtheta: Float[Array, " T"]
    contact_time: Float[Array, ""]
    contact_index: Int[Array, ""]
    phase: Int[Array, " T"]
    stiffness: Float[Array, ""]
    fibre: FibreContact


@eqx.filter_jit
def simulate_compression(
    key: PRNGKeyArray,
    *,
    fibre: FibreContact | None = None,
    stiffness: float = K_MEASURED,
    n_samples: int = 600,
    contact_sample: float = 150.0,
    step: float = 0.1e-6,
    dt: float = 0.05,
    code_noise: float = 2e-9,
    angle_noise: float = 2e-6,
    reference_noise: float = REFERENCE_NOISE,
    pixel_size: float = 0.5,
    separation: float = 2.1e-3,
    theta0: float = 0.01,
    coupling_x: float = 0.01,
    slide_x: float = 0.2,
    coupling_theta: float = 2.0,
    direction: int = 1,
    dtype=None,
) -> CompressionData:
    """Transverse compression of a fibre by the sensor tip, driven by the robot at constant
    speed (``step`` m per sample of ``dt`` s) along the push ``direction`` (±1, the fixed code's
    v axis).

    Before contact (at ``contact_sample`` plus a uniform random fraction of a sample) both codes
    move together; after it, the base travel x splits into the sensor deflection F/k and the
    fibre's displacement δ(F) (:meth:`FibreContact.equilibrium`). The tip lags the base:
    relative ``dy = −direction·F/k``; out of axis ``dx = coupling_x·|dy| + slide_x·s_rb(F)``
    (misalignment + lateral slip while the fibre rolls/slides) and ``dtheta =
    coupling_theta·|dy|`` (rad/m). Each code pose gets N(0, code_noise²) per axis (m) and
    N(0, angle_noise²) (rad); the reference force gets N(0, reference_noise²).
    """
    if direction not in (1, -1):
        raise ValueError(f"direction must be +1 or -1, got {direction}")
    dtype = jnp.result_type(float) if dtype is None else dtype
    fibre = FibreContact() if fibre is None else fibre
    kc, kn, kr = jax.random.split(key, 3)
    t_c = contact_sample + jax.random.uniform(kc, (), dtype)
    i = jnp.arange(n_samples, dtype=dtype)
    travel = jnp.maximum(i - t_c, 0.0) * step
    k = jnp.asarray(stiffness, dtype)
    force = fibre.equilibrium(travel, k)
    dm = travel - force / k
    dy = -direction * force / k
    s_rb = fibre.rigid(force)
    dx = coupling_x * jnp.abs(dy) + slide_x * s_rb
    dtheta = coupling_theta * jnp.abs(dy)
    phase = jnp.where(
        i <= t_c, 0, jnp.where(fibre.rigid_fraction(force) > 0.05, 1, 2)
    ).astype(jnp.int32)
    # robot: the base moves along direction·v of the fixed code (image frame, µm)
    base_travel_um = direction * i * step * 1e6
    base = jnp.stack(
        [2000.0 - math.sin(theta0) * base_travel_um, 1000.0 + math.cos(theta0) * base_travel_um],
        -1,
    )
    rel = jnp.stack([dx * 1e6, (direction * separation + dy) * 1e6], -1)
    fixed, mobile = _code_poses(
        kn, base, theta0, rel, dtheta, pixel_size, code_noise, angle_noise, dtype
    )
    ref = force + reference_noise * jax.random.normal(kr, force.shape, dtype)
    return CompressionData(
        fixed=fixed, mobile=mobile, pixel_size=pixel_size, time=i * dt, force=force,
        reference_force=ref, dm=dm, dy=dy, dx=dx, dtheta=dtheta, contact_time=t_c,
        contact_index=jnp.ceil(t_c).astype(jnp.int32), phase=phase, stiffness=k,
        fibre=fibre,
    )


def true_stiffness(fibre: FibreContact, dm: Float[ArrayLike, "*s"]) -> Float[Array, "*s"]:
    """The fibre's tangent transverse stiffness (N/m) at object displacement δm (m)."""
    return fibre.stiffness(fibre.force(jnp.asarray(dm)))
