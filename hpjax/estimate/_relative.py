"""Relative pose of two markers, in the axes of the first (what assembly and sensing use)."""

from __future__ import annotations

from .._pose import Pose


def relative_pose(reference, other) -> Pose:
    """Pose of ``other`` in the code frame of ``reference`` (physical units, rad).

    (u, v) = R(−θ₁)·(p₂ − p₁)·s with s the mean pixel size of the two markers, and
    θ = θ₂ − θ₁ wrapped to (−π, π]. Accepts :class:`Marker` objects.
    """
    p1, p2 = reference.pose, other.pose
    s = 0.5 * (reference.pixel_size + other.pixel_size)
    rel = Pose(float(p1.x), float(p1.y), float(p1.theta)).relative(
        Pose(float(p2.x), float(p2.y), float(p2.theta)), s)
    return Pose(float(rel.x), float(rel.y), float(rel.theta))
