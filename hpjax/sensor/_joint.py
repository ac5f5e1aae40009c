"""The CT-joint (compliant translation joint) stiffness model.

André et al., "Sensing forces and displacements with HP codes" (IEEE T-ASE 2022): a silicon
compliant structure of eight bending beams guides the mobile tip along y; a force on the tip
moves the two codes relative to each other by δy with F = k·δy and k = 2·E·w·t³/L³.
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float

from ._checks import as_float_array, check_positive


def _field(name: str):
    return eqx.field(converter=lambda v: as_float_array(v, name))


class CTJoint(eqx.Module):
    """Stiffness model of the CT-joint force sensor (SI units, differentiable in every field).

    ``k = 2·E·w·t³/L³`` (André et al., IEEE T-ASE 2022). A fixed-guided beam has the stiffness
    ``E·w·t³/L³`` (= 12·E·I/L³ with I = w·t³/12); the factor 2 is that of two stages of four
    parallel beams in series, which is the beam arrangement the stress rule below assumes.

    Attributes
    ----------
    E : Young's modulus (Pa), 169 GPa for ⟨110⟩ silicon in the paper.
    w : beam width (m), perpendicular to the bending plane (500 µm).
    t : beam thickness (m), along the force (100 µm).
    L : beam length (m) (6 mm).

    Fields may be arrays of one shape (a batch of joints). Non-positive or non-finite concrete
    geometry raises ``ValueError``.
    """

    E: Float[Array, "*batch"] = _field("E")
    w: Float[Array, "*batch"] = _field("w")
    t: Float[Array, "*batch"] = _field("t")
    L: Float[Array, "*batch"] = _field("L")

    def __check_init__(self):
        for name in ("E", "w", "t", "L"):
            check_positive(getattr(self, name), f"CTJoint.{name}")

    @property
    def stiffness(self) -> Float[Array, "*batch"]:
        """k = 2·E·w·t³/L³ (N/m)."""
        return 2 * self.E * self.w * self.t**3 / self.L**3

    def force(self, displacement: Float[ArrayLike, "*shape"]) -> Float[Array, "*shape"]:
        """Force (N) F = k·δy for a relative displacement δy (m) of the codes along y."""
        return self.stiffness * jnp.asarray(displacement)

    def displacement(self, force: Float[ArrayLike, "*shape"]) -> Float[Array, "*shape"]:
        """Relative displacement (m) δy = F/k under a force F (N)."""
        return jnp.asarray(force) / self.stiffness

    def thickness_for_stiffness(
        self, stiffness: Float[ArrayLike, "*shape"]
    ) -> Float[Array, "*shape"]:
        """Beam thickness (m) that gives ``stiffness`` (N/m), E, w and L fixed.

        ``t = (k·L³/(2·E·w))^(1/3)``; e.g. the measured 667 N/m gives 94.8 µm, a 5.2 % deficit on
        the nominal 100 µm (André et al. explain the 14.7 % stiffness deficit this way).
        """
        k = jnp.asarray(stiffness)
        return jnp.cbrt(k * self.L**3 / (2 * self.E * self.w))

    def with_stiffness(self, stiffness: Float[ArrayLike, ""]) -> CTJoint:
        """The same joint with the thickness that gives ``stiffness`` (N/m)."""
        return CTJoint(self.E, self.w, self.thickness_for_stiffness(stiffness), self.L)

    def max_stress(self, displacement: Float[ArrayLike, "*shape"]) -> Float[Array, "*shape"]:
        """Peak bending stress (Pa) in the beams at a relative displacement δy (m).

        Each fixed-guided beam deflects δy/2 (two stages in series); its end moment
        M = 6·E·I·(δy/2)/L² gives σ = M·(t/2)/I = 1.5·E·t·|δy|/L².
        """
        return 1.5 * self.E * self.t * jnp.abs(jnp.asarray(displacement)) / self.L**2

    def displacement_at_stress(self, stress: Float[ArrayLike, "*shape"]) -> Float[Array, "*shape"]:
        """Relative displacement (m) at which the peak beam stress reaches ``stress`` (Pa)."""
        return jnp.asarray(stress) * self.L**2 / (1.5 * self.E * self.t)

    def force_resolution(
        self, displacement_noise: Float[ArrayLike, "*shape"], n_sigma: float | int = 1.0
    ) -> Float[Array, "*shape"]:
        """Force resolution (N): ``n_sigma·k·σ_δ`` for a relative-displacement noise σ_δ (m, std).

        The rule: the smallest force change that stands ``n_sigma`` standard deviations above
        the displacement noise of the *relative* measurement (both codes' noise included). The
        paper's 0.04 mN at 667 N/m corresponds to σ_δ = 60 nm.
        """
        return n_sigma * self.stiffness * jnp.asarray(displacement_noise)

    def force_range(
        self,
        max_displacement: Float[ArrayLike, ""] | None = None,
        max_stress: Float[ArrayLike, ""] | None = None,
    ) -> Float[Array, "*batch"]:
        """Largest measurable force (N): k times the smallest of the displacement limits given.

        ``max_displacement`` (m): the stroke the codes allow (field of view, mechanical stop);
        ``max_stress`` (Pa): allowable beam stress, converted by :meth:`displacement_at_stress`.
        At least one must be given.
        """
        limits = []
        if max_displacement is not None:
            limits.append(jnp.asarray(max_displacement))
        if max_stress is not None:
            limits.append(self.displacement_at_stress(max_stress))
        if not limits:
            raise ValueError("force_range needs max_displacement and/or max_stress")
        d = limits[0] if len(limits) == 1 else jnp.minimum(limits[0], limits[1])
        return self.stiffness * d

    def dynamic_range(
        self,
        displacement_noise: Float[ArrayLike, ""],
        max_displacement: Float[ArrayLike, ""] | None = None,
        max_stress: Float[ArrayLike, ""] | None = None,
    ) -> Float[Array, "*batch"]:
        """Range over 1σ resolution (dimensionless): ``force_range / force_resolution``."""
        return self.force_range(max_displacement, max_stress) / self.force_resolution(
            displacement_noise
        )
