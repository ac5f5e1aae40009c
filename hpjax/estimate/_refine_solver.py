"""The refinement's least-squares solver: Levenberg–Marquardt with a kept Jacobian, and the
standard errors of its result."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from ._refine_config import Config

SOLVED, MAX_STEPS, FAILED = 0, 1, 2
"""Outcomes of :func:`gauss_newton`."""

FROZEN_SD = 0.1
"""The steps with a kept Jacobian stop once every parameter's step is below this fraction of
its standard error (or below the tolerances ``atol + rtol·|p|``, whichever is larger): smaller
steps change the cost by less than the float32 model's rounding in it."""

POLISH_SD = 0.5
"""The fit ends with one Gauss–Newton step from a fresh, exact Jacobian when that step is below
this fraction of every standard error (or below the tolerances): its error is then second
order in the step (measured: 0.002 standard errors left after a step of 0.3)."""

MAX_REFRESH = 6
"""Exact Jacobians one fit may take (each ends a run of frozen-Jacobian steps)."""


def gauss_newton(system, evaluate, predict, n_par: int, dtype, noiseless, cfg: Config):
    """Minimise Σ r(p)² from p = 0: Levenberg–Marquardt (Marquardt's scaling; Madsen, Nielsen &
    Tingleff, *Methods for non-linear least squares problems*, 2004, §3.2) with a Jacobian that
    is kept between steps, each ended by one exact Gauss–Newton step.

    ``system(p, exact)`` gives the cost at p, the gradient Jᵀr, JᵀJ and ``jac`` (what
    ``evaluate`` and ``predict`` need of the Jacobian and the residuals there), from a cheap
    Jacobian (one node per pixel; only at the start) or the exact one; ``evaluate(p, jac)`` the
    cost and gradient at p with the kept Jacobian ``jac``: one model evaluation (several times
    cheaper than a Jacobian); ``predict(step, jac)`` the cost after ``step`` from the point of
    ``jac`` in the linearised model.

    A run of steps with the kept Jacobian converges linearly (to a point a little off the
    optimum, as the Jacobian is not the one there) and ends when a step is below ``FROZEN_SD``
    of the standard errors or the tolerances. The exact Jacobian at that point then gives the
    Gauss–Newton step to the optimum; when it is below ``POLISH_SD`` of the standard errors (or
    the tolerances) it is taken and the fit ends (its error is second order in it), else a new
    run starts with the exact Jacobian kept. A fit from a phase estimate takes one cheap and
    one exact Jacobian and 2–4 model evaluations. Returns p, the cost, JᵀJ at the last exact
    Jacobian (the standard errors), the steps (model evaluations) and :data:`SOLVED`,
    :data:`MAX_STEPS` or :data:`FAILED` (the damping ran away: no step lowered the cost).
    """
    tiny = jnp.finfo(dtype).tiny

    def solve(h, g, lam):
        diag = jnp.maximum(jnp.diagonal(h), tiny)
        return jnp.linalg.solve(h + lam * jnp.diag(diag), -g)

    def std_of(h):
        d = jnp.sqrt(jnp.maximum(jnp.diagonal(h), tiny))
        cov = jnp.linalg.inv(h / (d[:, None] * d[None, :])) / (d[:, None] * d[None, :])
        sd = jnp.sqrt(jnp.abs(jnp.diagonal(cov)))
        return jnp.where(noiseless | ~jnp.isfinite(sd), 0.0, sd)

    def tol(q, sd, frac):
        return jnp.maximum(cfg.atol + cfg.rtol * jnp.abs(q), frac * sd)

    def finite_cost(c):
        return jnp.where(jnp.isfinite(c), c, jnp.inf)

    p0 = jnp.zeros(n_par, dtype)
    cost0, g0, h0, jac0 = system(p0, exact=False)
    lam0 = jnp.asarray(1e-3, dtype)
    sd0 = std_of(h0)
    step0 = solve(h0, g0, lam0)

    def inner(state):
        """Steps with the kept Jacobian until one is small (then taken untested)."""
        def cond(st):
            p, cost, g, lam, step, steps, lam_in = st
            small = jnp.all(jnp.abs(step) <= tol(p + step, sd, FROZEN_SD))
            return ~small & (steps < cfg.max_steps) & (lam < 1e3 * lam_in) & (lam <= 1e12)

        def body(st):
            p, cost, g, lam, step, steps, lam_in = st
            q = p + step
            cq, gq = evaluate(q, jac)
            cq = finite_cost(cq)
            accept = cq <= cost
            p, cost, g = (jnp.where(accept, new, old) for new, old in ((q, p), (cq, cost),
                                                                       (gq, g)))
            lam = jnp.where(accept, jnp.maximum(lam / 4, 1e-9), lam * 8)
            return p, cost, g, lam, solve(h, g, lam), steps + 1, lam_in

        p, cost, g, h, jac, sd, lam, step, steps = state
        p, cost, g, lam, step, steps, _ = jax.lax.while_loop(
            cond, body, (p, cost, g, lam, step, steps, lam))
        small = jnp.all(jnp.abs(step) <= tol(p + step, sd, FROZEN_SD)) & jnp.all(
            jnp.isfinite(step))
        return jnp.where(small, p + step, p), lam, steps

    def cond(state):
        *_, refresh, done = state[9:]
        steps, lam = state[8], state[6]
        return ~done & (steps < cfg.max_steps) & (lam <= 1e12) & (refresh < MAX_REFRESH)

    def body(state):
        p, lam, steps = inner(state[:9])
        cost, g, h, jac = system(p, exact=True)
        sd = std_of(h)
        step = solve(h, g, lam)
        done = jnp.all(jnp.abs(step) <= tol(p + step, sd, POLISH_SD)) & jnp.all(
            jnp.isfinite(step))
        return (p, finite_cost(cost), g, h, jac, sd, lam, step, steps, state[9] + 1, done)

    init = (p0, finite_cost(cost0), g0, h0, jac0, sd0, lam0, step0, jnp.asarray(0, jnp.int32),
            jnp.asarray(0, jnp.int32), jnp.asarray(False))
    p, cost, g, h, jac, sd, lam, step, steps, _, done = jax.lax.while_loop(cond, body, init)
    # the last exact step, taken when small: the cost it predicts (the model is linear there)
    cost_after = predict(step, jac)
    p = jnp.where(done, p + step, p)
    cost = jnp.where(done, cost_after, cost)
    failed = ~done & (lam > 1e12)
    outcome = jnp.where(done, SOLVED, jnp.where(failed, FAILED, MAX_STEPS))
    return p, cost, h, steps, outcome


def fit_uncertainty(cost, fisher, dof, noiseless, cfg: Config):
    """Reduced χ² and the Gauss–Newton standard errors of the scaled parameters from the cost
    Σ r² and the Fisher information JᵀJ at the fit (× √χ²_red when the noise is unknown; NaN
    without ``cfg.std``)."""
    chi2 = cost / dof
    if not cfg.std:
        return chi2, jnp.full(cfg.n_par, jnp.nan, fisher.dtype)
    d = jnp.sqrt(jnp.diagonal(fisher))
    cov = jnp.linalg.inv(fisher / (d[:, None] * d[None, :])) / (d[:, None] * d[None, :])
    cov = cov * jnp.where(noiseless, chi2, 1.0)
    return chi2, jnp.sqrt(jnp.diagonal(cov))
