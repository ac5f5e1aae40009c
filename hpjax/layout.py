"""The HP-code module grid: finders, dots, ID bits, and code-frame geometry.

An HP code is an N×N grid of square modules, N odd ≥ 17 (the published codes are 4k+1, e.g. 33
and 37; fabricated N = 39 codes exist too, whose central module is a gap, not a dot). One period
λ is two modules. Dots
are the modules whose row and column are both even; three 7×7 QR-style finders (ring, gap ring,
3×3 core: 1:1:3:1:1) sit at the top-left ("corner"), top-right ("right") and bottom-left
("bottom") corners; the ID is carried by the row-0 dots at columns 8, 10, …, N−9 (bit b at
column N−9−2b, a removed dot means 1). Layout of André et al., IEEE T-ASE 2022.

:class:`DotPatch` is the finder-less variant: the periodic dot grid alone, P×P dots on
N = 2P − 1 modules (any odd N ≥ 3), for studies of the periodic area's size (their Fig. 4) and
any scene that needs no coarse detection. It renders, bounds and refines like an HP code.
"""

from __future__ import annotations

import dataclasses
import functools
from pathlib import Path

import numpy as np

FINDER_SIZE = 7
"""Finder side (modules)."""

FINDER_NAMES = ("corner", "right", "bottom")

MAX_MODULES = 8191
"""Largest N: the N×N module grid (67 M modules, ≈ 0.5 GB as float64 in the renderer) must fit
in memory; larger codes are rejected on construction."""


def _check_size(n: int) -> int:
    if n > MAX_MODULES:
        raise ValueError(f"n_modules = {n} exceeds the largest supported N = {MAX_MODULES} (its "
                         f"module grid: {n}×{n}, ≈ {8 * n * n / 2**30:.3g} GiB as float64)")
    return n


def _check_period(period) -> float:
    """``period`` as a positive finite float, else ValueError."""
    try:
        value = float(period)
    except (TypeError, ValueError):
        raise ValueError(f"period must be a positive number, got {period!r}") from None
    if not np.isfinite(value) or value <= 0:
        raise ValueError(f"period must be positive and finite, got {period!r}")
    return value


def _check_n_modules(n_modules: int) -> int:
    if isinstance(n_modules, bool) or not isinstance(n_modules, (int, np.integer)):
        raise ValueError(f"n_modules must be an integer, got {n_modules!r}")
    n = int(n_modules)
    if n < 17 or n % 2 == 0:
        raise ValueError(f"n_modules must be odd and at least 17 (e.g. 33, 37, 39), got {n}")
    return _check_size(n)


def id_bit_count(n_modules: int) -> int:
    """Number of ID bits, (N−15)/2, of an N-module code."""
    return (_check_n_modules(n_modules) - 15) // 2


def id_bit_columns(n_modules: int) -> np.ndarray:
    """Column (in row 0) of each ID bit b = 0, 1, …: N−9−2b."""
    n = _check_n_modules(n_modules)
    return np.array([n - 9 - 2 * b for b in range(id_bit_count(n))], dtype=int)


def finder_pattern() -> np.ndarray:
    """The 7×7 finder pattern (True = dot-coloured): ring, gap ring, 3×3 core."""
    r = np.abs(np.arange(FINDER_SIZE) - 3)
    ring = np.maximum(r[:, None], r[None, :])
    return (ring == 3) | (ring <= 1)


def finder_origins(n_modules: int) -> dict[str, tuple[int, int]]:
    """Top-left module (row, col) of each finder."""
    n = _check_n_modules(n_modules)
    return {"corner": (0, 0), "right": (0, n - FINDER_SIZE), "bottom": (n - FINDER_SIZE, 0)}


@functools.lru_cache(maxsize=256)
def _grid(n: int, marker_id: int) -> np.ndarray:
    rows, cols = np.indices((n, n))
    grid = (rows % 2 == 0) & (cols % 2 == 0)
    for r0, c0 in finder_origins(n).values():
        grid[r0 : r0 + FINDER_SIZE, c0 : c0 + FINDER_SIZE] = finder_pattern()
    for b, col in enumerate(id_bit_columns(n)):
        if (marker_id >> b) & 1:
            grid[0, col] = False
    grid.setflags(write=False)
    return grid


@dataclasses.dataclass(frozen=True)
class HPCode:
    """Layout of one HP code.

    Parameters
    ----------
    n_modules : N, modules per side, odd ≥ 17 (33 for the published 17-period code).
    period : λ, the dot period in physical units (µm by convention); a module is λ/2.
    marker_id : the ID, 0 ≤ id < 2**id_bits.

    Hashable and immutable, so it can be a static argument of jit-compiled functions.
    """

    n_modules: int = 33
    period: float = 1.0
    marker_id: int = 0

    def __post_init__(self):
        n = _check_n_modules(self.n_modules)
        period = _check_period(self.period)
        if isinstance(self.marker_id, bool) or not isinstance(self.marker_id, (int, np.integer)):
            raise ValueError(f"marker_id must be an integer, got {self.marker_id!r}")
        bits = id_bit_count(n)
        if not 0 <= int(self.marker_id) < 2**bits:
            raise ValueError(
                f"marker_id {self.marker_id} does not fit the {bits} ID bits of an N = {n} code "
                f"(0…{2**bits - 1})"
            )
        object.__setattr__(self, "n_modules", n)
        object.__setattr__(self, "period", period)
        object.__setattr__(self, "marker_id", int(self.marker_id))

    # -- grid -------------------------------------------------------------------------------
    @property
    def modules(self) -> np.ndarray:
        """N×N bool grid, True = dot-coloured module, indexed [row, col] (read-only)."""
        return _grid(self.n_modules, self.marker_id)

    def grid_factors(self) -> tuple[np.ndarray, np.ndarray] | None:
        """1-D (row, column) bool masks whose outer product is :attr:`modules`, or None when
        the grid is not separable (an HP code's finders and ID bits). The renderer sums a
        separable grid's blurred modules as a product of two 1-D sums."""
        return None

    @property
    def n_periods(self) -> int:
        """Dots per side, (N+1)/2 (17 for N = 33)."""
        return (self.n_modules + 1) // 2

    @property
    def id_bits(self) -> int:
        """Number of ID bits, (N−15)/2."""
        return id_bit_count(self.n_modules)

    @property
    def centre_phase(self) -> float:
        """Lattice phase (rad) of the fundamentals at the code origin: 0, or π when N = 4k+3
        (the central module is then a gap between dots)."""
        return float(np.pi * (((self.n_modules - 1) // 2) % 2))

    @property
    def module_size(self) -> float:
        """Module side, λ/2 (physical units)."""
        return self.period / 2

    @property
    def size(self) -> float:
        """Code side, N·λ/2 (physical units)."""
        return self.n_modules * self.module_size

    def with_id(self, marker_id: int) -> HPCode:
        return dataclasses.replace(self, marker_id=marker_id)

    # -- geometry in the code frame --------------------------------------------------------
    def module_centres(self) -> tuple[np.ndarray, np.ndarray]:
        """(u, v) of every module centre, each N×N, indexed [row, col] (physical units)."""
        idx = (np.arange(self.n_modules) - (self.n_modules - 1) / 2) * self.module_size
        v, u = np.meshgrid(idx, idx, indexing="ij")
        return u, v

    def dot_centres(self) -> np.ndarray:
        """(u, v) of every dot-coloured module centre, shape (n, 2) (physical units)."""
        u, v = self.module_centres()
        m = self.modules
        return np.stack([u[m], v[m]], axis=-1)

    def finder_centres(self) -> dict[str, tuple[float, float]]:
        """(u, v) of the centre of each finder (physical units)."""
        half = (self.n_modules - 1) / 2
        out = {}
        for name, (r0, c0) in finder_origins(self.n_modules).items():
            out[name] = ((c0 + 3 - half) * self.module_size, (r0 + 3 - half) * self.module_size)
        return out

    def id_bit_centres(self) -> np.ndarray:
        """(u, v) of the module centre of each ID bit b = 0, 1, … (physical units)."""
        half = (self.n_modules - 1) / 2
        cols = id_bit_columns(self.n_modules)
        return np.stack(
            [(cols - half) * self.module_size, np.full(cols.shape, -half * self.module_size)],
            axis=-1,
        )

    def periodic_mask(self) -> np.ndarray:
        """N×N bool: modules of the periodic area (outside the finders and their separators)."""
        n = self.n_modules
        mask = np.ones((n, n), bool)
        s = FINDER_SIZE + 1
        mask[:s, :s] = mask[:s, n - s :] = mask[n - s :, :s] = False
        return mask

    # -- bitmaps and exports ---------------------------------------------------------------
    @classmethod
    def from_modules(cls, bitmap, period: float = 1.0) -> HPCode:
        """Read a code back from its module bitmap (1 px per module, True/non-zero = dot).

        Raises ``ValueError`` when the bitmap is not a valid HP code (size, finders, dots).
        """
        grid = np.asarray(bitmap)
        if grid.ndim != 2 or grid.shape[0] != grid.shape[1]:
            raise ValueError(f"a module bitmap must be square 2-D, got shape {grid.shape}")
        grid = grid.astype(bool)
        n = _check_n_modules(grid.shape[0])
        cols = id_bit_columns(n)
        marker_id = int(sum(int(not grid[0, c]) << b for b, c in enumerate(cols)))
        code = cls(n, period, marker_id)
        bad = np.argwhere(code.modules != grid)
        if bad.size:
            r, c = bad[0]
            raise ValueError(
                f"bitmap is not an HP code: {len(bad)} module(s) differ from the layout, "
                f"first at row {r}, col {c}"
            )
        return code

    def to_bitmap(self, pixels_per_module: int = 1, quiet_zone: int = 0, dark_dots: bool = True):
        """uint8 image of the code: dots 0 and background 255 (``dark_dots``) or the reverse.

        ``quiet_zone`` modules of background are added on every side.
        """
        ppm = int(pixels_per_module)
        if ppm < 1 or quiet_zone < 0:
            raise ValueError("pixels_per_module must be ≥ 1 and quiet_zone ≥ 0")
        grid = np.pad(self.modules, quiet_zone)
        img = np.kron(grid, np.ones((ppm, ppm), bool))
        return np.where(img, 0, 255).astype(np.uint8) if dark_dots else img.astype(np.uint8) * 255

    def to_png(self, path, pixels_per_module: int = 10, quiet_zone: int = 2, dark_dots=True):
        """Write a PNG of the code at ``pixels_per_module`` px per module."""
        from skimage.io import imsave

        imsave(str(path), self.to_bitmap(pixels_per_module, quiet_zone, dark_dots),
               check_contrast=False)
        return Path(path)


@functools.lru_cache(maxsize=256)
def _dot_grid(n: int) -> np.ndarray:
    rows, cols = np.indices((n, n))
    grid = (rows % 2 == 0) & (cols % 2 == 0)
    grid.setflags(write=False)
    return grid


@dataclasses.dataclass(frozen=True)
class DotPatch(HPCode):
    """A finder-less patch of P×P dots on N = 2P − 1 modules (dots at even rows and columns).

    The periodic area of an HP code without its finders and ID: the layout of André et al.,
    IEEE T-ASE 2022, Fig. 4 (pose error vs number of periods, P = 5…31), where P < 9 cannot be an
    HP code (N ≥ 17 for the finders). Same code frame, period and module conventions as
    :class:`HPCode`; :func:`hpjax.render_image`, :func:`hpjax.crlb` and
    :func:`hpjax.refine` (``codes=``) / :func:`hpjax.refine_batch` take it. It has no finders, so
    :func:`hpjax.detect` cannot find it: the rough pose must come from elsewhere.

    Parameters
    ----------
    n_modules : N, modules per side, odd ≥ 3 (P = (N+1)/2 dots per side).
    period : λ, the dot period in physical units; a module is λ/2.
    marker_id : must be 0 (a patch carries no ID).
    """

    def __post_init__(self):
        n = self.n_modules
        if isinstance(n, bool) or not isinstance(n, (int, np.integer)):
            raise ValueError(f"n_modules must be an integer, got {n!r}")
        if int(n) < 3 or int(n) % 2 == 0:
            raise ValueError(f"a dot patch needs an odd number of modules ≥ 3, got {n}")
        _check_size(int(n))
        period = _check_period(self.period)
        if isinstance(self.marker_id, bool) or self.marker_id != 0:
            raise ValueError(f"a dot patch carries no ID (marker_id 0), got {self.marker_id!r}")
        object.__setattr__(self, "n_modules", int(n))
        object.__setattr__(self, "period", period)
        object.__setattr__(self, "marker_id", 0)

    @classmethod
    def from_periods(cls, n_periods: int, period: float = 1.0) -> DotPatch:
        """The patch of ``n_periods`` × ``n_periods`` dots (N = 2P − 1 modules)."""
        if isinstance(n_periods, bool) or not isinstance(n_periods, (int, np.integer)):
            raise ValueError(f"n_periods must be an integer, got {n_periods!r}")
        if int(n_periods) < 2:
            raise ValueError(f"a dot patch needs at least 2 periods, got {n_periods}")
        return cls(2 * int(n_periods) - 1, period)

    @property
    def modules(self) -> np.ndarray:
        """N×N bool grid, True at (even row, even column), indexed [row, col] (read-only)."""
        return _dot_grid(self.n_modules)

    def grid_factors(self) -> tuple[np.ndarray, np.ndarray]:
        """(even rows, even columns): the dot grid is their outer product."""
        even = np.arange(self.n_modules) % 2 == 0
        return even, even

    @property
    def id_bits(self) -> int:
        """0: a patch carries no ID."""
        return 0

    def finder_centres(self) -> dict[str, tuple[float, float]]:
        """{}: a patch has no finders."""
        return {}

    def id_bit_centres(self) -> np.ndarray:
        """Empty (0, 2): a patch has no ID bits."""
        return np.zeros((0, 2))

    def periodic_mask(self) -> np.ndarray:
        """N×N bool, all True: every module belongs to the periodic area."""
        return np.ones((self.n_modules, self.n_modules), bool)

    @classmethod
    def from_modules(cls, bitmap, period: float = 1.0) -> DotPatch:
        """Read a patch back from its module bitmap; ``ValueError`` unless it is a dot patch."""
        grid = np.asarray(bitmap)
        if grid.ndim != 2 or grid.shape[0] != grid.shape[1]:
            raise ValueError(f"a module bitmap must be square 2-D, got shape {grid.shape}")
        patch = cls(int(grid.shape[0]), period)
        bad = np.argwhere(patch.modules != grid.astype(bool))
        if bad.size:
            r, c = bad[0]
            raise ValueError(f"bitmap is not a dot patch: {len(bad)} module(s) differ, first at "
                             f"row {r}, col {c}")
        return patch
