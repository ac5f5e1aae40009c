"""``Marker``: one HP code found and measured in an image (host-side result of ``detect``)."""

from __future__ import annotations

import dataclasses

import numpy as np

from .._pose import Pose
from ..layout import HPCode

STATUS_OK = "ok"


@dataclasses.dataclass(frozen=True)
class Marker:
    """A detected HP code.

    Attributes
    ----------
    id : decoded marker ID (−1 when it could not be read).
    pose : image pose (px, rad) of the code centre.
    pixel_size : measured pixel size (physical units per px), ``period / pixel_period``.
    n_modules : N.
    polarity : "bright" or "dark".
    period : the code period λ (physical units) the measurement used.
    status : "ok" when measured; otherwise why not ("border", "weak-signal", "fit-residual",
        "non-finite", "coarse-only", …).
    quality : figures of merit (peak power, plane residual rms (rad), per-direction periods
        and angles, non-orthogonality (rad), ID confidence, …).
    """

    id: int
    pose: Pose
    pixel_size: float
    n_modules: int
    polarity: str
    period: float
    status: str = STATUS_OK
    quality: dict = dataclasses.field(default_factory=dict)

    @property
    def ok(self) -> bool:
        return self.status == STATUS_OK

    @property
    def code(self) -> HPCode:
        return HPCode(self.n_modules, self.period, max(self.id, 0))

    @property
    def physical_position(self) -> tuple[float, float]:
        """(x, y) of the centre in physical units (pixel position × pixel size)."""
        return float(self.pose.x) * self.pixel_size, float(self.pose.y) * self.pixel_size

    @property
    def corners(self) -> np.ndarray:
        """(4, 2) image coordinates (x, y) in px of the code's outer corners, in the order of
        the corner finder, the right finder, the free corner, the bottom finder (code axes:
        (u, v) = (∓, ∓)·N·λ/4 mapped by the pose and the pixel size)."""
        half = self.n_modules * self.period / 4  # physical units
        uv = np.array([[-1.0, -1.0], [1.0, -1.0], [1.0, 1.0], [-1.0, 1.0]]) * half
        c, s = np.cos(float(self.pose.theta)), np.sin(float(self.pose.theta))
        x = float(self.pose.x) + (c * uv[:, 0] - s * uv[:, 1]) / self.pixel_size
        y = float(self.pose.y) + (s * uv[:, 0] + c * uv[:, 1]) / self.pixel_size
        return np.stack([x, y], axis=1)

    @property
    def outline(self) -> np.ndarray:
        """(5, 2) closed polygon (x, y) in px along the code's border: :attr:`corners` and
        the first corner again (for plotting)."""
        corners = self.corners
        return np.concatenate([corners, corners[:1]])

    def as_dict(self) -> dict:
        """Flat dict for CSV/JSON output."""
        px, py = self.physical_position
        out = {
            "id": self.id,
            "x": float(self.pose.x),
            "y": float(self.pose.y),
            "theta": float(self.pose.theta),
            "pixel_size": self.pixel_size,
            "x_phys": px,
            "y_phys": py,
            "n_modules": self.n_modules,
            "polarity": self.polarity,
            "status": self.status,
        }
        for k, v in self.quality.items():
            out[k] = float(v) if np.ndim(v) == 0 and not isinstance(v, str) else v
        return out
