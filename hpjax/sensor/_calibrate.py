"""Calibration of the CT-joint sensor against a reference force sensor, by gradient fitting.

André et al. (IEEE T-ASE 2022) calibrate k from the codes' relative displacement δy and a
reference sensor's force F_ref over 20 compressions of each of three sensors: k = 667 ± 1 N/m,
14.7 % below the theoretical 782 N/m of :class:`CTJoint`, explained by thinner beams.

The fits are Levenberg–Marquardt least squares (optimistix; jaxopt as an optional backend) with
parameters scaled to O(1) and residuals whitened by the reference noise; standard errors come
from the Jacobian at the solution. Everything is jit/vmap-able (use ``throw=False`` inside vmap)
and differentiable through optimistix's implicit adjoint.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
from jaxtyping import Array, ArrayLike, Bool, Float, Int

from ._checks import as_float_array, check_1d_pair, check_positive, is_concrete
from ._joint import CTJoint


class FitStatus(eqx.Enumeration):
    """Outcome of a sensor fit; ``status_code`` is the index of the item."""

    ok = "ok"
    max_steps = "not converged: maximum number of steps reached"
    failed = "failed: the solver diverged or gave non-finite parameters"
    not_moved = "did not move from its start: the start is already a minimum or the solver stalled"
    singular = "singular: the data do not determine the parameters (infinite standard errors)"


STATUS_MESSAGES = tuple(FitStatus[item] for item in FitStatus._name_to_item.values())
"""Meaning of ``status_code`` 0…4 (the messages of :class:`FitStatus`)."""

STIFFNESS_RANGE = (1e-2, 1e7)
"""N/m: stiffnesses outside this range are implausible for a CT-joint sensor (a warning)."""

MAX_DISPLACEMENT = 1e-2
"""m: displacements beyond 1 cm are implausible for a CT-joint (µm given as m?): a warning."""

_BACKENDS = ("optimistix", "jaxopt")


def _status_strings(code: Array) -> str | np.ndarray:
    c = np.asarray(code)
    if c.ndim == 0:
        return STATUS_MESSAGES[int(c)]
    return np.vectorize(lambda i: STATUS_MESSAGES[int(i)], otypes=[object])(c)


class _FitStatus(eqx.Module):
    status_code: Int[Array, "*batch"]
    num_steps: Int[Array, "*batch"]
    moved: Bool[Array, "*batch"]

    def __repr__(self) -> str:
        if isinstance(self.status_code, jax.core.Tracer):
            return f"{type(self).__name__}(traced)"
        status = self.status
        status = status if isinstance(status, str) else list(status)
        parts = [f"{name}={_fmt(getattr(self, name))} {unit}" for name, unit in self._units]
        return f"{type(self).__name__}({', '.join(parts)}, status={status!r})"

    @property
    def converged(self) -> Bool[ArrayLike, "*batch"]:
        """The solver met its tolerances (codes 0 and 3)."""
        return (self.status_code == 0) | (self.status_code == 3)

    @property
    def ok(self) -> Bool[ArrayLike, "*batch"]:
        """Converged and moved from the start (code 0)."""
        return self.status_code == 0

    @property
    def status(self) -> str | np.ndarray:
        """Human-readable status (a string, or an array of strings for a batch of fits)."""
        return _status_strings(self.status_code)


class CalibrationResult(_FitStatus):
    """Result of :func:`calibrate` (SI units); batched when the fit was vmapped.

    Attributes
    ----------
    k, k_se : stiffness (N/m) and its standard error.
    offset, offset_se : force offset (N) of the reference sensor, F = k·δy + offset (+ q·δy²).
    quadratic, quadratic_se : q (N/m²), zero when not fitted.
    covariance : (3, 3) covariance of (k, offset, q) (zeros in the q row/column if not fitted).
    residual_rms : rms of F_ref − model (N).
    chi2 : sum of squared whitened residuals; ``dof`` = n − number of parameters.
    noise_scale : the σ factor applied to the Jacobian covariance: 1 when the reference noise
        was given (then ``chi2/dof`` ≈ 1 checks it), else √(chi2/dof), the residual estimate.
    status_code, num_steps, moved : solver outcome; ``.status``, ``.converged``, ``.ok``.
    """

    k: Float[Array, "*batch"]
    k_se: Float[Array, "*batch"]
    offset: Float[Array, "*batch"]
    offset_se: Float[Array, "*batch"]
    quadratic: Float[Array, "*batch"]
    quadratic_se: Float[Array, "*batch"]
    covariance: Float[Array, "*batch 3 3"]
    residual_rms: Float[Array, "*batch"]
    chi2: Float[Array, "*batch"]
    dof: Int[Array, "*batch"]
    noise_scale: Float[Array, "*batch"]

    _units = (("k", "N/m"), ("k_se", "N/m"), ("offset", "N"), ("offset_se", "N"),
              ("quadratic", "N/m²"), ("residual_rms", "N"))

    @property
    def reduced_chi2(self) -> Float[ArrayLike, "*batch"]:
        return self.chi2 / self.dof


class ThicknessResult(_FitStatus):
    """Result of :func:`fit_thickness`: effective beam thickness (E, w, L fixed), SI units.

    Attributes
    ----------
    t, t_se : fitted thickness (m) and its standard error.
    k, k_se : the stiffness it implies (N/m), standard error by the delta method.
    offset, offset_se : force offset (N).
    t_nominal, k_theory : the joint's nominal thickness (m) and stiffness (N/m).
    thickness_difference, stiffness_difference : 100·(fit − nominal)/nominal (%); negative
        means thinner / softer than theory.
    residual_rms, chi2, dof, noise_scale : as in :class:`CalibrationResult`.
    """

    _units = (("t", "m"), ("t_se", "m"), ("k", "N/m"), ("k_se", "N/m"), ("offset", "N"),
              ("stiffness_difference", "%"), ("residual_rms", "N"))

    t: Float[Array, "*batch"]
    t_se: Float[Array, "*batch"]
    k: Float[Array, "*batch"]
    k_se: Float[Array, "*batch"]
    offset: Float[Array, "*batch"]
    offset_se: Float[Array, "*batch"]
    t_nominal: Float[Array, "*batch"]
    k_theory: Float[Array, "*batch"]
    thickness_difference: Float[Array, "*batch"]
    stiffness_difference: Float[Array, "*batch"]
    residual_rms: Float[Array, "*batch"]
    chi2: Float[Array, "*batch"]
    dof: Int[Array, "*batch"]
    noise_scale: Float[Array, "*batch"]


def _fmt(value) -> str:
    v = np.asarray(value, dtype=np.float64)
    if v.ndim == 0:
        return f"{v.item():.6g}"
    return np.array2string(v, precision=6, threshold=8, separator=", ")


# ------------------------------------------------------------------------------------------
# the least-squares engine


def _import_jaxopt():
    try:
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", category=DeprecationWarning)
            import jaxopt
    except ImportError as e:  # pragma: no cover - depends on the environment
        raise ImportError(
            "backend='jaxopt' needs the optional dependency jaxopt: pip install 'hpjax[jaxopt]'"
        ) from e
    return jaxopt


def _default_tol(dtype) -> float:
    return max(1e-10, 100 * float(jnp.finfo(dtype).eps))


Model = Callable[[Array, Array], Array]


def _residuals(p: Array, args: tuple) -> Array:
    model, scales, d, f, sigma = args
    return (model(p * scales, d) - f) / sigma


def _effective_sigma(model, theta: Array, d: Array, sigma_f: Array, sigma_d: Array) -> Array:
    """Effective variance (Orear 1982): σ_i = √(σ_F² + (dF/dδ(δ_i)·σ_δ)²) at parameters θ."""
    slope = jax.jvp(lambda dd: model(theta, dd), (d,), (jnp.ones_like(d),))[1]
    return jnp.sqrt(sigma_f**2 + (slope * sigma_d) ** 2)


class _Partial(eqx.Module):
    """Wraps a model so it can travel through optimistix's ``args`` (a pytree)."""

    fn: Callable = eqx.field(static=True)

    def __call__(self, theta, d):
        return self.fn(theta, d)


@eqx.filter_jit
def _least_squares(
    model: Model,
    p0: Array,
    scales: Array,
    d: Array,
    f: Array,
    sigma_f: Array,
    sigma_d: Array | None,
    noise_known: bool,
    *,
    backend: str,
    rtol: float | None,
    atol: float | None,
    max_steps: int,
    throw: bool,
    move_tol: float,
) -> dict[str, Any]:
    if backend not in _BACKENDS:
        raise ValueError(f"backend must be one of {_BACKENDS}, got {backend!r}")
    rtol = _default_tol(d.dtype) if rtol is None else rtol
    atol = _default_tol(d.dtype) if atol is None else atol
    fn = model if isinstance(model, eqx.Module) else _Partial(model)
    scales = jax.lax.stop_gradient(scales)

    def solve(start, sigma):
        args = (fn, scales, d, f, sigma)
        if backend == "optimistix":
            solver = optx.LevenbergMarquardt(rtol=rtol, atol=atol)
            sol = optx.least_squares(
                _residuals, solver, start, args=args, max_steps=max_steps, throw=throw
            )
            hit_max = (sol.result == optx.RESULTS.nonlinear_max_steps_reached) | (
                sol.result == optx.RESULTS.max_steps_reached
            )
            return sol.value, sol.result == optx.RESULTS.successful, hit_max, jnp.asarray(
                sol.stats["num_steps"]
            )
        jaxopt = _import_jaxopt()
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", category=DeprecationWarning)
            lm = jaxopt.LevenbergMarquardt(
                lambda q, *a: _residuals(q, a),
                maxiter=max_steps,
                tol=atol,
                xtol=rtol,
                gtol=atol,
                stop_criterion="madsen-nielsen",
                solver="cholesky",
                materialize_jac=True,
                implicit_diff=True,
            )
            p, state = lm.run(start, *args)
        steps = jnp.asarray(state.iter_num)
        hit_max = steps >= max_steps
        if throw:
            p = eqx.error_if(p, hit_max, "jaxopt Levenberg-Marquardt did not converge")
        return p, ~hit_max, hit_max, steps

    p, solver_ok, hit_max, steps = solve(p0, sigma_f)
    sigma = sigma_f
    if sigma_d is not None:
        # errors in both variables: fixed effective-variance weights at the first solution,
        # then a second solve from there (one Orear iteration; the weights barely depend on θ)
        sigma = _effective_sigma(fn, p * scales, d, sigma_f, sigma_d)
        p, ok2, hit2, steps2 = solve(p, sigma)
        solver_ok, hit_max, steps = solver_ok & ok2, hit_max | hit2, steps + steps2
    args = (fn, scales, d, f, sigma)

    finite = jnp.all(jnp.isfinite(p))
    moved = jnp.max(jnp.abs(p - p0)) > move_tol
    S = FitStatus
    status = S.where(finite & solver_ok, S.where(moved, S.ok, S.not_moved),
                     S.where(finite & hit_max, S.max_steps, S.failed))

    r = _residuals(p, args)
    jac = jax.jacfwd(_residuals)(p, args)
    n, n_par = jac.shape
    chi2 = jnp.sum(r**2)
    dof = n - n_par
    noise_scale = jnp.asarray(1.0, p.dtype) if noise_known else jnp.sqrt(chi2 / dof)
    jtj = jac.T @ jac
    cov_scaled = jnp.linalg.inv(jtj)
    cov = cov_scaled * jnp.outer(scales, scales) * noise_scale**2
    # an infinite standard error (e.g. a constant displacement under vmap) is not ok: the
    # correlation matrix of the parameters is (numerically) singular
    norm = jnp.sqrt(jnp.diagonal(jtj))
    corr = jtj / jnp.outer(norm, norm)
    singular = ~jnp.all(jnp.isfinite(jnp.diagonal(cov))) | ~jnp.all(norm > 0) | (
        jnp.linalg.eigvalsh(jnp.where(jnp.isfinite(corr), corr, 0.0))[0] < 1e-10)
    code = S.where((status != S.failed) & singular, S.singular, status)._value
    theta = p * scales
    rms = jnp.sqrt(jnp.mean((model(theta, d) - f) ** 2))
    return dict(
        theta=theta,
        cov=cov,
        rms=rms,
        chi2=chi2,
        dof=jnp.asarray(dof),
        noise_scale=noise_scale,
        status_code=code.astype(jnp.int32),
        num_steps=steps.astype(jnp.int32),
        moved=moved,
    )


def _prepare(
    displacement: ArrayLike,
    force: ArrayLike,
    force_noise: ArrayLike | None,
    displacement_noise: ArrayLike | None,
    n_params: int,
) -> tuple[Array, Array, Array, Array | None, bool, Array]:
    d = as_float_array(displacement, "displacement")
    f = as_float_array(force, "force")
    # work in the wider of the input and default float dtypes (with x64 on, float32 input is
    # fitted in float64: optimistix's damping terms would otherwise mix dtypes); results are
    # cast back to the input dtype by _cast
    dtype = jnp.promote_types(jnp.result_type(d, f), jnp.result_type(float))
    d, f = d.astype(dtype), f.astype(dtype)
    check_1d_pair(d, f, ("displacement", "force"), min_points=max(3, n_params + 1))
    if is_concrete(d) and float(np.ptp(np.asarray(d))) == 0.0:
        raise ValueError("displacement has zero variance: k is not identifiable")
    f_std = jnp.std(f)
    f_scale = jax.lax.stop_gradient(jnp.where(f_std > 0, f_std, 1.0))
    if force_noise is None:
        if displacement_noise is not None:
            raise ValueError(
                "displacement_noise needs force_noise (the effective variance mixes both)"
            )
        sigma_f = f_scale
        noise_known = False
    else:
        sigma_f = as_float_array(force_noise, "force_noise").astype(dtype)
        _check_noise_shape(sigma_f, d, "force_noise")
        check_positive(sigma_f, "force_noise")
        noise_known = True
    if displacement_noise is None:
        sigma_d = None
    else:
        sigma_d = as_float_array(displacement_noise, "displacement_noise").astype(dtype)
        _check_noise_shape(sigma_d, d, "displacement_noise")
        sd = np.asarray(sigma_d) if is_concrete(sigma_d) else None
        if sd is not None and (not np.all(np.isfinite(sd)) or np.any(sd < 0)):
            raise ValueError(f"displacement_noise must be finite and ≥ 0, got {sigma_d}")
    return d, f, sigma_f, sigma_d, noise_known, f_scale


def _check_noise_shape(sigma: Array, d: Array, name: str) -> None:
    if sigma.shape not in ((), d.shape):
        raise ValueError(f"{name} must be a scalar or one value per point ({d.shape[0]}), got "
                         f"shape {sigma.shape}")


def _check_options(max_steps, rtol, atol, move_tol, starts) -> None:
    """One-line errors for the solver options and concrete non-finite starts."""
    if isinstance(max_steps, bool) or not isinstance(max_steps, (int, np.integer)):
        raise TypeError(f"max_steps must be an integer, got {max_steps!r}")
    if int(max_steps) < 1:
        raise ValueError(f"max_steps must be ≥ 1, got {max_steps}")
    for name, tol in (("rtol", rtol), ("atol", atol)):
        if tol is not None and not (np.isfinite(tol) and tol > 0):
            raise ValueError(f"{name} must be positive and finite, got {tol!r}")
    if not (np.isfinite(move_tol) and move_tol >= 0):
        raise ValueError(f"move_tol must be finite and ≥ 0, got {move_tol!r}")
    for name, value in starts.items():
        if value is not None and is_concrete(value):
            if np.ndim(value) != 0 or not np.isfinite(np.asarray(value, dtype=float)):
                raise ValueError(f"{name} must be a finite scalar, got {value!r}")


def _unit(x: Array) -> Array:
    """A power of two near max|x| (1 for zeros): dividing by it is exact and brings the data to
    O(1), so the fit gives the same relative answer in any unit (m or µm, N or mN)."""
    top = jax.lax.stop_gradient(jnp.max(jnp.abs(x)))
    return jnp.where(top > 0, jnp.exp2(jnp.round(jnp.log2(jnp.where(top > 0, top, 1.0)))), 1.0)


def _plausibility(result: CalibrationResult, d: Array) -> None:
    """Warnings for CT-joint data that look like a unit slip (host side, concrete values)."""
    if not is_concrete(result.k, d):
        return
    top = float(np.max(np.abs(np.asarray(d))))
    if top > MAX_DISPLACEMENT:
        warnings.warn(f"calibrate: displacements up to {top:.3g} m are implausible for a CT-joint "
                      "(SI units expected: were they given in µm?)", UserWarning, stacklevel=3)
    k = np.asarray(result.k, dtype=float)
    lo, hi = STIFFNESS_RANGE
    if k.ndim == 0 and bool(result.ok) and np.isfinite(k) and not lo <= abs(k) <= hi:
        warnings.warn(f"calibrate: k = {float(k):.3g} N/m is outside the plausible range "
                      f"{STIFFNESS_RANGE[0]:g}…{STIFFNESS_RANGE[1]:g} N/m of a CT-joint (check the "
                      "units: m and N)", UserWarning, stacklevel=3)


def _cast(result, like: Array, *data: ArrayLike):
    """Cast the floating leaves of ``result`` to the inputs' dtype."""
    dtype = jnp.result_type(*[as_float_array(x, "input") for x in data])
    return jax.tree.map(
        lambda a: a.astype(dtype) if jnp.issubdtype(a.dtype, jnp.floating) else a, result
    )


def _line(theta: Array, d: Array) -> Array:
    return theta[0] * d + theta[1] + theta[2] * d**2


def calibrate(
    displacement: Float[ArrayLike, " _n"],
    force: Float[ArrayLike, " _n"],
    *,
    force_noise: Float[ArrayLike, "*_s"] | None = None,
    displacement_noise: Float[ArrayLike, "*_s"] | None = None,
    quadratic: bool = False,
    k0: Float[ArrayLike, ""] | None = None,
    offset0: Float[ArrayLike, ""] | None = None,
    backend: str = "optimistix",
    rtol: float | None = None,
    atol: float | None = None,
    max_steps: int = 256,
    throw: bool = True,
    move_tol: float = 1e-12,
) -> CalibrationResult:
    """Fit ``F_ref = k·δy + offset (+ q·δy²)`` by Levenberg–Marquardt least squares.

    Parameters
    ----------
    displacement : (n,) relative displacement δy of the codes (m), e.g. ``measure(...).dy``.
    force : (n,) reference force (N).
    force_noise : std of the reference sensor (N), a scalar or one per point, e.g. 0.27 mN in
        André et al. Given, it
        whitens the residuals and the standard errors use it as is; omitted, they use the
        residual estimate √(χ²/(n − p)) (dof-corrected).
    displacement_noise : std of δy (m); needs ``force_noise``. Residuals are then whitened by
        the effective variance √(σ_F² + (dF/dδy·σ_δ)²) (errors in both variables, Orear 1982),
        its slope taken from a first fit whitened by σ_F alone, then refitted (one iteration:
        the weights barely depend on the parameters, and fixed weights keep the LM problem a
        plain linear least squares, which converges cleanly).
    quadratic : also fit a small nonlinearity q (N/m²).
    k0, offset0 : start; default the null model k = 0, offset = 0 (the fit must leave it).
    backend : ``"optimistix"`` (default) or ``"jaxopt"`` (optional extra ``hpjax[jaxopt]``).
    rtol, atol : solver tolerances (default max(1e-10, 100·eps) of the dtype).
    max_steps : solver step limit.
    throw : raise when the solver fails (as optimistix); use ``throw=False`` under vmap, then
        read ``.status``.
    move_tol : the solution must differ from the start by more than this (scaled units), else
        the status says it did not move.

    Returns
    -------
    CalibrationResult, with ``.k`` (N/m), ``.k_se``, ``.offset`` (N), ``.residual_rms`` (N),
    ``.status`` / ``.converged`` (:class:`FitStatus`; "singular" when a standard error is not
    finite, e.g. a constant displacement inside ``vmap``).

    Raises one-line ``ValueError``/``TypeError`` for bad data (non-finite, mismatched, too
    short, constant δy), ``max_steps`` < 1, non-finite ``k0``/``offset0`` and noise arrays that
    are neither scalars nor one value per point. Warns (``UserWarning``) when concrete
    displacements exceed 1 cm or the fitted k lies outside 0.01…1e7 N/m: CT-joint data in
    µm instead of m look so.

    Notes
    -----
    The data are first divided by powers of two near max|δy| and max|F| (exact), so any unit
    gives the same relative answer; then the parameters are scaled to O(1) by
    k_s = std(F)/std(δy), F_s = std(F) and q_s = k_s/max|δy|;
    the covariance is ``σ²·(JᵀJ)⁻¹`` with J the Jacobian of the whitened residuals at the
    solution. Gradients of ``.k`` with respect to the data flow through optimistix's implicit
    adjoint (the scales are held constant, which leaves the derivative unchanged).
    """
    n_params = 3 if quadratic else 2
    _check_options(max_steps, rtol, atol, move_tol, {"k0": k0, "offset0": offset0})
    d_in, f_in, _, _, _, _ = _prepare(displacement, force, force_noise, displacement_noise,
                                      n_params)
    # exact power-of-two units: the fit runs on O(1) data whatever the caller's units
    du, fu = _unit(d_in), _unit(f_in)
    d, f, sigma_f, sigma_d, noise_known, f_scale = _prepare(
        d_in / du, f_in / fu, None if force_noise is None else jnp.asarray(force_noise) / fu,
        None if displacement_noise is None else jnp.asarray(displacement_noise) / du, n_params)
    d_std = jax.lax.stop_gradient(jnp.std(d))
    k_scale = f_scale / jnp.where(d_std > 0, d_std, 1.0)
    d_max = jax.lax.stop_gradient(jnp.max(jnp.abs(d)))
    q_scale = k_scale / jnp.where(d_max > 0, d_max, 1.0)
    zero = jnp.zeros((), d.dtype)
    p_k = zero if k0 is None else jnp.asarray(k0, d.dtype) * du / fu / k_scale
    p_b = zero if offset0 is None else jnp.asarray(offset0, d.dtype) / fu / f_scale
    if quadratic:
        scales = jnp.stack([k_scale, f_scale, q_scale])
        p0 = jnp.stack([p_k, p_b, zero])
        model = _line
    else:
        scales = jnp.stack([k_scale, f_scale])
        p0 = jnp.stack([p_k, p_b])
        model = _line2
    out = _least_squares(
        model, p0, scales, d, f, sigma_f, sigma_d, noise_known, backend=backend, rtol=rtol,
        atol=atol, max_steps=max_steps, throw=throw, move_tol=move_tol,
    )
    theta, cov = out["theta"], out["cov"]
    if not quadratic:
        theta = jnp.concatenate([theta, zero[None]])
        cov = jnp.pad(cov, ((0, 1), (0, 1)))
    unit = jnp.stack([fu / du, fu, fu / du**2])  # back to the caller's units
    se = jnp.sqrt(jnp.diagonal(cov)) * unit  # before the covariance, which may underflow
    theta, cov = theta * unit, cov * jnp.outer(unit, unit)
    result = _cast(CalibrationResult(
        k=theta[0], k_se=se[0], offset=theta[1], offset_se=se[1], quadratic=theta[2],
        quadratic_se=se[2], covariance=cov, residual_rms=out["rms"] * fu, chi2=out["chi2"],
        dof=out["dof"], noise_scale=out["noise_scale"],
        status_code=out["status_code"], num_steps=out["num_steps"], moved=out["moved"],
    ), d, displacement, force)
    _plausibility(result, d_in)
    return result


def _line2(theta: Array, d: Array) -> Array:
    return theta[0] * d + theta[1]


class _ThicknessModel(eqx.Module):
    E: Array
    w: Array
    L: Array

    def __call__(self, theta: Array, d: Array) -> Array:
        k = 2 * self.E * self.w * theta[0] ** 3 / self.L**3
        return k * d + theta[1]


def fit_thickness(
    displacement: Float[ArrayLike, " _n"],
    force: Float[ArrayLike, " _n"],
    joint: CTJoint,
    *,
    force_noise: Float[ArrayLike, "*_s"] | None = None,
    displacement_noise: Float[ArrayLike, "*_s"] | None = None,
    backend: str = "optimistix",
    rtol: float | None = None,
    atol: float | None = None,
    max_steps: int = 256,
    throw: bool = True,
    move_tol: float = 1e-12,
) -> ThicknessResult:
    """Fit the effective beam thickness t of ``joint`` (E, w, L fixed) to (δy, F_ref).

    Model ``F = 2·E·w·t³/L³·δy + offset`` (André et al., IEEE T-ASE 2022), nonlinear in t:
    Levenberg–Marquardt from the nominal thickness (scaled t/t_nominal, start 1). Arguments
    as in :func:`calibrate`. The result reports the % difference to the nominal thickness and
    theoretical stiffness.
    """
    _check_options(max_steps, rtol, atol, move_tol, {})
    d, f, sigma_f, sigma_d, noise_known, f_scale = _prepare(
        displacement, force, force_noise, displacement_noise, 2
    )
    t_nom = jnp.asarray(joint.t, d.dtype)
    if t_nom.ndim != 0:
        raise ValueError("fit_thickness needs a scalar joint (vmap for a batch)")
    model = _ThicknessModel(joint.E, joint.w, joint.L)
    scales = jnp.stack([jax.lax.stop_gradient(t_nom), f_scale])
    p0 = jnp.stack([jnp.ones((), d.dtype), jnp.zeros((), d.dtype)])
    out = _least_squares(
        model, p0, scales, d, f, sigma_f, sigma_d, noise_known, backend=backend, rtol=rtol,
        atol=atol, max_steps=max_steps, throw=throw, move_tol=move_tol,
    )
    theta, cov = out["theta"], out["cov"]
    se = jnp.sqrt(jnp.diagonal(cov))
    t = theta[0]
    k = 2 * joint.E * joint.w * t**3 / joint.L**3
    k_se = 3 * k * se[0] / t
    k_th = joint.stiffness
    return _cast(ThicknessResult(
        t=t, t_se=se[0], k=k, k_se=k_se, offset=theta[1], offset_se=se[1], t_nominal=t_nom,
        k_theory=k_th, thickness_difference=100 * (t - t_nom) / t_nom,
        stiffness_difference=100 * (k - k_th) / k_th, residual_rms=out["rms"],
        chi2=out["chi2"], dof=out["dof"], noise_scale=out["noise_scale"],
        status_code=out["status_code"], num_steps=out["num_steps"], moved=out["moved"],
    ), d, displacement, force)
