"""Transverse compression of a fibre between the sensor tip and a rigid substrate.

The law used to simulate André et al.'s single-fibre test (IEEE T-ASE 2022: a 50 µm
polyamide-11 fibre shows free motion, a nonlinear rigid-body phase, then a near-linear
compression phase). The tip displacement after first contact under a force F is the sum of

* a rigid-body (rolling/sliding) displacement ``s_rb(F) = slip·(1 − exp(−F/slip_force))``: the
  fibre rolls and slides on the substrate until it is seated in full line contact; the motion is
  friction-limited and stops as the load grows. A phenomenological law (stated, not from the
  paper): initial stiffness ``slip_force/slip``, vanishing compliance at high load;
* the elastic diametral compression of a cylinder between two rigid plates, two Hertz line
  contacts: half-width ``a = √(4·F·R/(π·ℓ·E*))`` and
  ``δ_H(F) = (2·F/(π·ℓ·E*))·[2·ln(4·R/a) − 1]``, with R = D/2, ℓ the contact length and
  E* = E/(1 − ν²) (K. L. Johnson, *Contact Mechanics*, Cambridge University Press, 1985,
  line contact of a cylinder, ch. 4–5). The constant in the bracket depends on where the
  far-field displacement is referenced and differs between references (e.g. Puttock &
  Thwaite 1969; Roark's formulas); the stiffness identification does not depend on it.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float

from ._checks import as_float_array, check_positive


def _field(name: str):
    return eqx.field(converter=lambda v: as_float_array(v, name))


class FibreContact(eqx.Module):
    """Force–displacement law of a fibre compressed transversely (SI units).

    Attributes
    ----------
    diameter : fibre diameter D (m), 50 µm.
    length : contact length ℓ along the fibre (m): the tip width it spans.
    modulus : transverse Young's modulus E (Pa); polyamide 11 ≈ 0.5–1.5 GPa.
    poisson : Poisson ratio ν.
    slip : total rigid-body (rolling/sliding) displacement (m) before the fibre is seated.
    slip_force : force scale (N) over which the rigid-body motion saturates.

    Defaults are illustrative (not values from the paper).
    """

    diameter: Float[Array, ""] = _field("diameter")
    length: Float[Array, ""] = _field("length")
    modulus: Float[Array, ""] = _field("modulus")
    poisson: Float[Array, ""] = _field("poisson")
    slip: Float[Array, ""] = _field("slip")
    slip_force: Float[Array, ""] = _field("slip_force")

    def __init__(
        self,
        diameter: Float[ArrayLike, ""] = 50e-6,
        length: Float[ArrayLike, ""] = 100e-6,
        modulus: Float[ArrayLike, ""] = 0.5e9,
        poisson: Float[ArrayLike, ""] = 0.4,
        slip: Float[ArrayLike, ""] = 2e-6,
        slip_force: Float[ArrayLike, ""] = 1e-3,
    ):
        self.diameter = diameter
        self.length = length
        self.modulus = modulus
        self.poisson = poisson
        self.slip = slip
        self.slip_force = slip_force

    def __check_init__(self):
        for name in ("diameter", "length", "modulus", "slip_force"):
            check_positive(getattr(self, name), f"FibreContact.{name}")

    @property
    def modulus_star(self) -> Float[Array, ""]:
        """Plane-strain modulus E* = E/(1 − ν²) (Pa), rigid plates."""
        return self.modulus / (1 - self.poisson**2)

    def _c(self):
        return 2 / (jnp.pi * self.length * self.modulus_star)

    def half_width(self, force: Float[ArrayLike, "*s"]) -> Float[Array, "*s"]:
        """Hertz line-contact half-width a (m) under force F (N)."""
        f = jnp.maximum(jnp.asarray(force), 0.0)
        return jnp.sqrt(4 * f * (self.diameter / 2) / (jnp.pi * self.length * self.modulus_star))

    def hertz(self, force: Float[ArrayLike, "*s"]) -> Float[Array, "*s"]:
        """Elastic diametral compression δ_H (m) under force F (N) (two line contacts)."""
        f = jnp.asarray(force)
        pos = f > 0
        fs = jnp.where(pos, f, 1.0)
        a = self.half_width(fs)
        return jnp.where(pos, self._c() * fs * (2 * jnp.log(2 * self.diameter / a) - 1), 0.0)

    def rigid(self, force: Float[ArrayLike, "*s"]) -> Float[Array, "*s"]:
        """Rigid-body (rolling/sliding) displacement (m) under force F (N)."""
        f = jnp.maximum(jnp.asarray(force), 0.0)
        return self.slip * -jnp.expm1(-f / self.slip_force)

    def displacement(self, force: Float[ArrayLike, "*s"]) -> Float[Array, "*s"]:
        """Tip displacement since first contact (m) under force F (N): rigid + Hertz."""
        return self.rigid(force) + self.hertz(force)

    def compliance(self, force: Float[ArrayLike, "*s"]) -> Float[Array, "*s"]:
        """Tangent compliance dδ/dF (m/N); infinite at F = 0 (line contact)."""
        f = jnp.asarray(force)
        pos = f > 0
        fs = jnp.where(pos, f, 1.0)
        a = self.half_width(fs)
        c_h = self._c() * (2 * jnp.log(2 * self.diameter / a) - 2)
        c_rb = self.slip / self.slip_force * jnp.exp(-fs / self.slip_force)
        return jnp.where(pos, c_h + c_rb, jnp.inf)

    def stiffness(self, force: Float[ArrayLike, "*s"]) -> Float[Array, "*s"]:
        """Tangent stiffness dF/dδ (N/m) at force F (N): the transverse stiffness."""
        return 1 / self.compliance(force)

    def rigid_fraction(self, force: Float[ArrayLike, "*s"]) -> Float[Array, "*s"]:
        """Share of the tangent compliance due to the rigid-body motion (0..1)."""
        f = jnp.asarray(force)
        fs = jnp.where(f > 0, f, 1.0)
        c_rb = self.slip / self.slip_force * jnp.exp(-fs / self.slip_force)
        return jnp.where(f > 0, c_rb / self.compliance(fs), 1.0)

    def force(self, displacement: Float[ArrayLike, "*s"], n_iter: int = 120) -> Float[Array, "*s"]:
        """Inverse law: force (N) at tip displacement δ (m) (geometric bisection, 1e-12–10 N)."""
        d = jnp.asarray(displacement)
        lo = jnp.full(d.shape, jnp.log(1e-12), d.dtype)
        hi = jnp.full(d.shape, jnp.log(10.0), d.dtype)

        def body(_, bounds):
            lo, hi = bounds
            mid = 0.5 * (lo + hi)
            above = self.displacement(jnp.exp(mid)) > d
            return jnp.where(above, lo, mid), jnp.where(above, mid, hi)

        lo, hi = jax.lax.fori_loop(0, n_iter, body, (lo, hi))
        return jnp.where(d > 0, jnp.exp(0.5 * (lo + hi)), 0.0)

    def equilibrium(
        self, travel: Float[ArrayLike, "*s"], stiffness: Float[ArrayLike, ""], n_iter: int = 100
    ) -> Float[Array, "*s"]:
        """Force (N) when the sensor base has travelled ``travel`` (m) past first contact.

        The sensor (stiffness k) and the fibre are in series: ``F/k + δ(F) = travel``, solved by
        bisection on F ∈ [0, k·travel] (the left side increases with F).
        """
        x = jnp.maximum(jnp.asarray(travel), 0.0)
        k = jnp.asarray(stiffness)
        lo = jnp.zeros_like(x)
        hi = k * x

        def body(_, bounds):
            lo, hi = bounds
            mid = 0.5 * (lo + hi)
            above = mid / k + self.displacement(mid) > x
            return jnp.where(above, lo, mid), jnp.where(above, mid, hi)

        lo, hi = jax.lax.fori_loop(0, n_iter, body, (lo, hi))
        return 0.5 * (lo + hi)
