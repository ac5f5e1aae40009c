"""Fabrication exports of an HP code: SVG and GDSII masks, and reading them back.

Every dot-coloured module (every True of :attr:`HPCode.modules`) becomes one square of side λ/2;
squares are never merged, so a re-read recovers the module grid exactly. Coordinates are the code
frame (u, v) in the code's physical unit (µm by convention): the origin is the centre of
the central module.

- SVG: user coordinates are (u, v) directly (+v downward, as in SVG); dots are drawn black on no
  background (a fabrication mask), and the root carries ``data-n-modules``, ``data-period``,
  ``data-marker-id`` and ``data-unit``.
- GDSII (through gdstk, extra ``hpjax[mask]``): x = u, y = −v, so the code looks in a layout
  viewer (+y up) as it does in an image (+v down).
"""

from __future__ import annotations

import math
import os
import re
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np

from .layout import HPCode

_SVG_NS = "http://www.w3.org/2000/svg"
_GDS_HINT = "GDSII export needs gdstk: pip install 'hpjax[mask]'"
_CELL_RE = re.compile(r"^HPCODE_N(\d+)_ID(\d+)$")
_GRID_TOL = 1e-3  # tolerance on module indices (fraction of a module)


def _fmt(x: float) -> str:
    """Short exact-enough decimal (12 significant digits), never ``-0``."""
    return f"{float(x) + 0.0:.12g}"


def _square_origins(code: HPCode) -> tuple[np.ndarray, np.ndarray]:
    """Code-frame (u, v) of the top-left corner of every dot-coloured module."""
    rows, cols = np.nonzero(code.modules)
    m = code.module_size
    half = code.size / 2
    return cols * m - half, rows * m - half


# -- SVG ------------------------------------------------------------------------------------


def code_to_svg(code: HPCode, path: str | os.PathLike | None = None, unit: str = "um") -> str:
    """SVG mask of ``code`` in physical units, one ``<rect>`` per dot-coloured module.

    Parameters
    ----------
    code : the code; ``code.period`` (λ) is in ``unit``.
    path : file to write (UTF-8) when given.
    unit : name of the code's physical unit, written after the width and height
        (``"16.5um"`` for N = 33, λ = 1). ``"um"`` is the fabrication convention but not a CSS
        unit, so browsers ignore it; ``"mm"``, ``"cm"``, ``"in"``… are standard.

    Returns
    -------
    The SVG text. The viewBox is the code square in the code frame, ``-N·λ/4 -N·λ/4 N·λ/2
    N·λ/2``; a module (r, c) is the rect at x = c·λ/2 − N·λ/4, y = r·λ/2 − N·λ/4.
    """
    if not isinstance(unit, str) or not (unit == "" or unit.isalpha()):
        raise ValueError(f"unit must be a unit name such as 'um' or 'mm', got {unit!r}")
    size, m = code.size, code.module_size
    side = f"{_fmt(size)}{unit}"
    x, y = _square_origins(code)
    lines = [
        '<?xml version="1.0" encoding="UTF-8"?>',
        f'<svg xmlns="{_SVG_NS}" version="1.1" width="{side}" height="{side}" '
        f'viewBox="{_fmt(-size / 2)} {_fmt(-size / 2)} {_fmt(size)} {_fmt(size)}" '
        f'data-n-modules="{code.n_modules}" data-period="{code.period!r}" '
        f'data-marker-id="{code.marker_id}" data-unit="{unit}">',
        f"<title>HP code N={code.n_modules} ID={code.marker_id} "
        f"period={code.period!r}{unit}</title>",
        '<g id="dots" fill="#000000" stroke="none" shape-rendering="crispEdges">',
    ]
    w = _fmt(m)
    lines += [
        f'<rect x="{_fmt(a)}" y="{_fmt(b)}" width="{w}" height="{w}"/>'
        for a, b in zip(x, y, strict=True)
    ]
    lines += ["</g>", "</svg>", ""]
    text = "\n".join(lines)
    if path is not None:
        Path(path).write_text(text, encoding="utf-8")
    return text


def _local(tag: str) -> str:
    return tag.rsplit("}", 1)[-1]


def _number(value: str | None, what: str) -> float:
    if value is None:
        raise ValueError(f"SVG is not an HP code: a <rect> has no {what}")
    match = re.fullmatch(r"\s*([-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?)\s*(?:px)?\s*", value)
    if match is None:
        raise ValueError(f"SVG is not an HP code: cannot read {what}={value!r} of a <rect>")
    return float(match.group(1))


def _grid_from_squares(
    left: np.ndarray,
    top: np.ndarray,
    right: np.ndarray,
    bottom: np.ndarray,
    m: float,
    n: int | None,
    what: str,
) -> np.ndarray:
    """Fill an N×N grid from axis-aligned rectangles (top < bottom, module size ``m``)."""
    x0, y0 = left.min(), top.min()
    idx = [(left - x0) / m, (right - x0) / m, (top - y0) / m, (bottom - y0) / m]
    for a in idx:
        if np.any(np.abs(a - np.round(a)) > _GRID_TOL):
            k = int(np.argmax(np.abs(a - np.round(a))))
            raise ValueError(
                f"{what} is not an HP code: shape at ({left[k]:g}, {top[k]:g}) is off the "
                f"{m:g} module grid"
            )
    c0, c1, r0, r1 = (np.round(a).astype(int) for a in idx)
    extent = int(max(c1.max(), r1.max()))
    if n is None:
        n = extent
    elif extent != n:
        raise ValueError(f"{what} is not an HP code: shapes span {extent} modules, not N = {n}")
    grid = np.zeros((n, n), bool)
    for a, b, c, d in zip(r0, r1, c0, c1, strict=True):
        grid[a:b, c:d] = True
    return grid


def svg_to_code(source: str | bytes | os.PathLike) -> HPCode:
    """Read back an SVG written by :func:`code_to_svg` (a path, or the SVG text itself).

    The module size comes from ``data-period`` when present (else from the rect size, λ = 2·side),
    the grid from the rect positions; the result is validated by :meth:`HPCode.from_modules`,
    which also decodes the ID. Transforms are not supported.

    Raises
    ------
    ValueError : the text is not SVG, or not an HP code (missing or misplaced module, rects of
        different sizes, ID differing from ``data-marker-id``…).
    """
    if isinstance(source, bytes):
        text = source.decode("utf-8", errors="replace")
    elif isinstance(source, str) and source.lstrip().startswith("<"):
        text = source
    else:
        p = Path(source)
        if not p.is_file():
            raise FileNotFoundError(f"no such SVG file: '{p}'")
        text = p.read_text(encoding="utf-8", errors="replace")
    try:
        root = ET.fromstring(text)
    except ET.ParseError as err:
        raise ValueError(f"not an SVG file: {err}") from None
    if _local(root.tag) != "svg":
        raise ValueError(f"not an SVG file: root element is <{_local(root.tag)}>")

    meta: dict[str, str] = {}
    rects = []
    for el in root.iter():
        if "transform" in el.attrib:
            raise ValueError("SVG is not an HP code: transforms are not supported")
        for key in ("data-n-modules", "data-period", "data-marker-id"):
            if key in el.attrib:
                meta.setdefault(key, el.attrib[key])
        if _local(el.tag) == "rect":
            fill = el.attrib.get("fill", "").strip().lower()
            if fill not in ("none", "white", "#fff", "#ffffff", "transparent"):
                rects.append(el)
    if not rects:
        raise ValueError("SVG is not an HP code: it has no <rect> modules")

    x = np.array([_number(r.get("x", "0"), "x") for r in rects])
    y = np.array([_number(r.get("y", "0"), "y") for r in rects])
    w = np.array([_number(r.get("width"), "width") for r in rects])
    h = np.array([_number(r.get("height"), "height") for r in rects])
    try:
        period = float(meta["data-period"]) if "data-period" in meta else 2 * float(w.min())
        n = int(meta["data-n-modules"]) if "data-n-modules" in meta else None
        meta_id = int(meta["data-marker-id"]) if "data-marker-id" in meta else None
    except ValueError:
        raise ValueError(f"SVG is not an HP code: bad metadata {meta}") from None
    m = period / 2
    if not (math.isfinite(m) and m > 0):
        raise ValueError(f"SVG is not an HP code: module size {m!r} is not positive")
    if np.any(np.abs(w - m) > _GRID_TOL * m) or np.any(np.abs(h - m) > _GRID_TOL * m):
        raise ValueError(
            f"SVG is not an HP code: rects of {w.min():g}…{w.max():g} × {h.min():g}…{h.max():g}, "
            f"expected squares of side λ/2 = {m:g}"
        )
    grid = _grid_from_squares(x, y, x + w, y + h, m, n, "SVG")
    try:
        code = HPCode.from_modules(grid, period=period)
    except ValueError as err:
        raise ValueError(f"SVG is not an HP code: {err}") from None
    if meta_id is not None and meta_id != code.marker_id:
        raise ValueError(
            f"SVG is not an HP code: its ID bits read {code.marker_id} but data-marker-id is "
            f"{meta_id}"
        )
    return code


# -- GDSII ----------------------------------------------------------------------------------


def _gdstk():
    try:
        import gdstk
    except ImportError:
        raise ImportError(_GDS_HINT) from None
    return gdstk


def code_to_gds(
    code: HPCode,
    path: str | os.PathLike,
    unit: float = 1e-6,
    layer: int = 1,
    cell: str | None = None,
    precision: float | None = None,
) -> Path:
    """GDSII mask of ``code``: one rectangle per dot-coloured module, through gdstk.

    Parameters
    ----------
    code : the code; ``code.period`` is in the library's user unit.
    path : the ``.gds`` file to write.
    unit : the user unit in metres (1e-6: the period is in µm).
    layer : GDSII layer of the rectangles (datatype 0).
    cell : cell name, by default ``HPCODE_N{n}_ID{id}``.
    precision : database unit in metres, by default ``unit / 1000`` (1 nm for µm).

    Returns
    -------
    The path written.

    Notes
    -----
    The code is centred at the origin: module (r, c) covers x ∈ (c − (N−1)/2)·λ/2 ± λ/4 and
    y ∈ −(r − (N−1)/2)·λ/2 ± λ/4, i.e. x = u and y = −v (image +v downward → GDS −y), so the
    corner finder is top-left in a layout viewer, as in an image.
    """
    gdstk = _gdstk()
    if not (unit > 0 and math.isfinite(unit)):
        raise ValueError(f"unit must be positive (metres), got {unit!r}")
    precision = unit / 1000 if precision is None else float(precision)
    if not 0 < precision <= unit:
        raise ValueError(f"precision must be in (0, unit], got {precision!r}")
    if code.module_size * unit / precision < 1:
        raise ValueError(
            f"module size λ/2 = {code.module_size:g} user units is below the database unit"
        )
    name = cell or f"HPCODE_N{code.n_modules}_ID{code.marker_id}"
    m = code.module_size
    u, v = _square_origins(code)  # top-left corner in the code frame
    top = gdstk.Cell(name)
    for a, b in zip(u.tolist(), v.tolist(), strict=True):
        top.add(gdstk.rectangle((a, -b - m), (a + m, -b), layer=layer, datatype=0))
    lib = gdstk.Library(name="HPJAX", unit=unit, precision=precision)
    lib.add(top)
    path = Path(path)
    lib.write_gds(str(path))
    return path


def gds_to_code(
    path: str | os.PathLike,
    period: float | None = None,
    cell: str | None = None,
    layer: int | None = None,
) -> HPCode:
    """Read back a GDSII mask of an HP code (bounding boxes of rectangles → module grid).

    Parameters
    ----------
    path : the ``.gds`` file.
    period : λ in the file's user unit; by default twice the smallest rectangle side (every code
        has single-module dots). Rectangles may cover several modules.
    cell : the cell to read; by default the only top-level cell (or the one named
        ``HPCODE_N…_ID…``). References are flattened.
    layer : read only this layer (default: all).

    Raises
    ------
    ValueError : the file holds no HP code (non-rectangular polygons, shapes off the grid,
        invalid layout, ID differing from the cell name).
    """
    gdstk = _gdstk()
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"no such GDSII file: '{p}'")
    try:
        lib = gdstk.read_gds(str(p))
    except Exception as err:  # gdstk raises bare RuntimeError/OSError on bad files
        raise ValueError(f"cannot read GDSII '{p}': {err}") from None
    cells = lib.top_level() if cell is None else [c for c in lib.cells if c.name == cell]
    if cell is None and len(cells) > 1:
        named = [c for c in cells if _CELL_RE.match(c.name)]
        cells = named if len(named) == 1 else cells
    if len(cells) != 1:
        names = ", ".join(c.name for c in lib.cells) or "none"
        raise ValueError(f"'{p}': choose the code's cell with cell= (cells: {names})")
    top = cells[0]
    polys = [q for q in top.get_polygons() if layer is None or q.layer == layer]
    if not polys:
        raise ValueError(f"GDSII '{p}' is not an HP code: cell {top.name} has no polygons")
    boxes = np.array([np.ravel(q.bounding_box()) for q in polys])  # xmin, ymin, xmax, ymax
    areas = np.array([abs(q.area()) for q in polys])
    box_area = (boxes[:, 2] - boxes[:, 0]) * (boxes[:, 3] - boxes[:, 1])
    if np.any(np.abs(areas - box_area) > 1e-6 * box_area):
        raise ValueError(f"GDSII '{p}' is not an HP code: a polygon is not an axis-aligned box")
    if period is None:
        dbu = lib.precision / lib.unit  # database unit in user units
        m = float(np.min(boxes[:, 2:] - boxes[:, :2]))
        scale = round(1 / dbu)
        m = round(m / dbu) / scale if abs(scale * dbu - 1) < 1e-9 else m
        period = 2 * m
    m = float(period) / 2
    # image rows grow downward: top = −ymax, bottom = −ymin
    grid = _grid_from_squares(
        boxes[:, 0], -boxes[:, 3], boxes[:, 2], -boxes[:, 1], m, None, f"GDSII '{p}'"
    )
    try:
        code = HPCode.from_modules(grid, period=period)
    except ValueError as err:
        raise ValueError(f"GDSII '{p}' is not an HP code: {err}") from None
    named = _CELL_RE.match(top.name)
    if named and (int(named[1]), int(named[2])) != (code.n_modules, code.marker_id):
        raise ValueError(
            f"GDSII '{p}': the shapes read N = {code.n_modules}, ID {code.marker_id}, but the "
            f"cell is named {top.name}"
        )
    return code
