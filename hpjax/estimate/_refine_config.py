"""The static configuration of the refinement's compiled fit and the limits it is sized by."""

from __future__ import annotations

import equinox as eqx

MAX_MOVE = 1.0
"""px: a fit that moves any corner of the code farther than this from the start is rejected;
the model's pixels and window reach this far beyond the start."""

SIGMA_HEADROOM = 1.2
"""The model's module window is sized for a PSF σ up to this × the starting σ (beyond, the
truncation at 6.5·1.2 = 7.8 starting σ still leaves an erf tail far below 1e-8 of the contrast
for a σ 50 % larger)."""

FIT_TAIL_SIGMAS = 5.5
"""The fit's model truncates the PSF beyond this many σ of the largest σ it serves (1.2× the
start): erfc(5.5/√2) = 4e-8 of the contrast at most, below the float32 erf sums' own error
(≈ 2e-7); the renderer truncates at ``TAIL_SIGMAS`` = 6.5."""


class Config(eqx.Module):
    """Static configuration of one compiled batch fit (hashable: all fields static)."""

    n_modules: int = eqx.field(static=True)
    period: float = eqx.field(static=True)
    crop: tuple[int, int] = eqx.field(static=True)
    reach: float | None = eqx.field(static=True)
    chunk: int = eqx.field(static=True)
    quadrature: int = eqx.field(static=True)
    fit_psf: bool = eqx.field(static=True)
    max_steps: int = eqx.field(static=True)
    rtol: float = eqx.field(static=True)
    atol: float = eqx.field(static=True)
    n_near: int = eqx.field(static=True)
    near_margin: float = eqx.field(static=True)
    n_fit: int = eqx.field(static=True, default=0)
    std: bool = eqx.field(static=True, default=True)
    full_scale: float | None = eqx.field(static=True, default=None)

    @property
    def n_par(self) -> int:
        return 7 if self.fit_psf else 6
