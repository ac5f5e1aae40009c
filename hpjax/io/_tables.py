"""Result tables: one writer and reader for CSV and JSON lines, and strict JSON documents.

Cells take numpy/JAX scalars and arrays (Python numbers, floats at full precision; arrays as
JSON lists); NaN, ±inf and None give an empty CSV cell or JSON ``null``. A column declared
``int`` in ``types`` is written as an integer (``3``, not ``3.0``) and read back as one.
"""

from __future__ import annotations

import csv
import dataclasses
import io as _io
import json
import math
import os
import re
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

TABLE_FORMATS = ("csv", "jsonl")
"""Formats of :func:`write_table` / :func:`read_table`: CSV with a header line, or JSON lines
(one object per row, keys in column order)."""

_INT = re.compile(r"[+-]?\d+")


def _to_python(obj: Any) -> Any:
    """numpy/JAX scalars and arrays → Python numbers and (nested) lists; NaN/±inf → None."""
    import numpy as np

    if obj is None or isinstance(obj, bool):
        return obj
    if isinstance(obj, str):
        return str(obj)
    if isinstance(obj, float):  # np.float64 included
        return float(obj) if math.isfinite(obj) else None
    if isinstance(obj, int):
        return int(obj)
    if isinstance(obj, np.generic) or (hasattr(obj, "__array__") and hasattr(obj, "dtype")):
        a = np.asarray(obj)
        if a.dtype.kind == "c":
            raise TypeError(f"cannot write complex values ({a.dtype}); split real and imag")
        if a.dtype.kind not in "biuf":
            return _to_python(a.tolist())
        return _to_python(a.item() if a.ndim == 0 else a.tolist())
    if isinstance(obj, os.PathLike):
        return os.fspath(obj)
    if isinstance(obj, Mapping):
        return {str(_to_python(k)): _to_python(v) for k, v in obj.items()}
    if hasattr(obj, "_asdict"):  # NamedTuple
        return _to_python(obj._asdict())
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: _to_python(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, (list, tuple, set, frozenset)):
        return [_to_python(v) for v in obj]
    if isinstance(obj, complex):
        raise TypeError("cannot write complex values; split real and imag")
    raise TypeError(f"cannot write a {type(obj).__name__} ({obj!r:.60})")


def _value(value: Any, kind: type | None) -> Any:
    """The Python value of a cell; integral floats of an ``int`` column become ints."""
    v = _to_python(value)
    if kind is int and isinstance(v, float) and v.is_integer():
        return int(v)
    return v


def _csv_cell(value: Any, kind: type | None = None) -> str:
    v = _value(value, kind)
    if v is None:
        return ""
    if isinstance(v, float):
        return repr(v)
    if isinstance(v, (list, dict)):
        return json.dumps(v, allow_nan=False)
    return str(v)


def table_format(path: str | os.PathLike | None, fmt: str | None = None) -> str:
    """``fmt`` checked, or the format of ``path`` from its extension (``.jsonl``/``.ndjson``:
    JSON lines, anything else CSV)."""
    if fmt is not None:
        if fmt not in TABLE_FORMATS:
            raise ValueError(f"table format must be one of {', '.join(TABLE_FORMATS)}, got "
                             f"{fmt!r}")
        return fmt
    suffix = Path(path).suffix.lower() if path is not None else ""
    return "jsonl" if suffix in (".jsonl", ".ndjson") else "csv"


def table_header(columns: Sequence[str], fmt: str) -> bytes:
    """The first bytes of a table file: the CSV header line (nothing for JSON lines)."""
    if table_format(None, fmt) == "jsonl":
        return b""
    buf = _io.StringIO()
    csv.writer(buf, lineterminator="\n").writerow(columns)
    return buf.getvalue().encode("utf-8")


def encode_rows(rows: Iterable[Mapping[str, Any]], columns: Sequence[str], fmt: str,
                types: Mapping[str, type] | None = None) -> bytes:
    """The bytes of ``rows`` (no header) in ``fmt``; missing keys give empty cells / null.

    ``ValueError`` for a key that is not a column (it would be lost).
    """
    types = types or {}
    known = set(columns)
    if table_format(None, fmt) == "csv":
        buf = _io.StringIO()
        writer = csv.writer(buf, lineterminator="\n")
    lines = []
    for r in rows:
        extra = [str(k) for k in r if str(k) not in known]
        if extra:
            raise ValueError(f"row keys {extra} are not columns ({list(columns)})")
        cells = {str(k): v for k, v in r.items()}
        if fmt == "csv":
            writer.writerow([_csv_cell(cells.get(k), types.get(k)) for k in columns])
        else:
            obj = {k: _value(cells.get(k), types.get(k)) for k in columns}
            lines.append(json.dumps(obj, ensure_ascii=False, allow_nan=False) + "\n")
    text = buf.getvalue() if fmt == "csv" else "".join(lines)
    return text.encode("utf-8")


def table_columns(rows: Iterable[Mapping[str, Any]], leading: Sequence[str] = ()) -> list[str]:
    """``leading`` then every other key of ``rows`` in order of first appearance."""
    names = dict.fromkeys(str(k) for k in leading)
    for r in rows:
        names.update(dict.fromkeys(str(k) for k in r))
    return list(names)


def write_table(path: str | os.PathLike, rows: Iterable[Mapping[str, Any]],
                columns: Sequence[str] | None = None, fmt: str | None = None,
                types: Mapping[str, type] | None = None) -> Path:
    """Write rows (dicts) as a CSV (header line) or JSON-lines file.

    Parameters
    ----------
    rows : one mapping per row; missing keys give empty cells (``null``).
    columns : column order; None: the keys in order of first appearance.
    fmt : "csv" or "jsonl"; None: from the extension (:func:`table_format`).
    types : ``{column: int}`` writes integral values of that column as integers.

    Returns
    -------
    The path written.
    """
    p = Path(path)
    rows = list(rows)
    fmt = table_format(p, fmt)
    columns = table_columns(rows) if columns is None else [str(k) for k in columns]
    data = table_header(columns, fmt) + encode_rows(rows, columns, fmt, types)
    p.write_bytes(data)
    return p


def _parse_cell(text: str, kind: type | None) -> Any:
    if text == "":
        return None
    if kind is str:
        return text
    if kind is int or (kind is None and _INT.fullmatch(text)):
        return int(text)
    if kind is float:
        return float(text)
    try:
        return float(text)
    except ValueError:
        return text


def parse_table(
    data: bytes, fmt: str, columns: Sequence[str] | None = None,
    types: Mapping[str, type] | None = None,
) -> tuple[list[str], list[tuple[int, dict]]]:
    """Columns and (end byte offset, row) of every complete (newline-terminated) row of a
    table file's bytes; a partly written last line is ignored.

    ``columns`` given: the CSV header must be exactly these (JSON lines: the keys taken).
    Cells are typed by ``types`` (``{column: int | float | str}``); other CSV cells become an
    int, a float or a string, whichever reads. ``ValueError`` for a file that is not such a
    table.
    """
    types = types or {}
    fmt = table_format(None, fmt)
    pos = 0
    if fmt == "csv":
        end = data.find(b"\n")
        if end < 0:
            raise ValueError("no header line")
        header = next(csv.reader([data[:end].decode("utf-8", "replace")]), [])
        if columns is not None and header != list(columns):
            raise ValueError(f"its header is not {','.join(columns)}")
        columns, pos = header, end + 1
    out = []
    while (end := data.find(b"\n", pos)) >= 0:
        line = data[pos:end].decode("utf-8", "replace")
        try:
            if fmt == "csv":
                cells = next(csv.reader([line]))
                if len(cells) != len(columns):
                    raise ValueError
                row = {k: _parse_cell(v, types.get(k)) for k, v in zip(columns, cells,
                                                                     strict=True)}
            else:
                obj = json.loads(line)
                if not isinstance(obj, dict):
                    raise ValueError
                keys = columns if columns is not None else list(obj)
                row = {k: obj.get(k) for k in keys}
                for k, kind in types.items():
                    if row.get(k) is not None and not isinstance(row[k], kind):
                        raise ValueError
        except (ValueError, StopIteration, TypeError) as err:
            raise ValueError(f"unreadable row at byte {pos}: {line[:60]!r}") from err
        out.append((end + 1, row))
        pos = end + 1
    return list(columns or []), out


def read_table(path: str | os.PathLike, fmt: str | None = None,
               columns: Sequence[str] | None = None,
               types: Mapping[str, type] | None = None) -> list[dict]:
    """The rows of a CSV or JSON-lines table as dicts with typed values (:func:`parse_table`);
    empty cells are None. ``fmt`` None: from the extension."""
    p = Path(path)
    try:
        return [row for _, row in parse_table(p.read_bytes(), table_format(p, fmt), columns,
                                              types)[1]]
    except ValueError as err:
        raise ValueError(f"cannot read table '{p}': {err}") from None


def write_csv(
    path: str | os.PathLike,
    rows: Iterable[Mapping[str, Any]],
    fieldnames: Sequence[str] | None = None,
    append: bool = False,
) -> Path:
    """Write result rows (dicts) to a CSV file with a header line.

    Parameters
    ----------
    rows : one mapping per row; missing keys give empty cells. Values may be numpy/JAX scalars
        (written as Python numbers, floats at full precision) or arrays (JSON lists); NaN, ±inf
        and None give empty cells.
    fieldnames : column order; by default the keys in order of first appearance (or, when
        appending, the existing header).
    append : add to an existing file (its header must match) instead of overwriting.

    Returns
    -------
    The path written.
    """
    p = Path(path)
    rows = list(rows)
    header = None
    if append and p.is_file() and p.stat().st_size > 0:
        with open(p, newline="", encoding="utf-8") as f:
            header = next(csv.reader(f), None)
    if fieldnames is not None:
        fieldnames = [str(k) for k in fieldnames]
        if header is not None and header != fieldnames:
            raise ValueError(f"cannot append to '{p}': its columns are {header}, not {fieldnames}")
    elif header is not None:
        fieldnames = header
    else:
        fieldnames = table_columns(rows)
    try:
        data = encode_rows(rows, fieldnames, "csv")
    except ValueError as err:
        raise ValueError(f"cannot write '{p}': {err}") from None
    if header is None:
        p.write_bytes(table_header(fieldnames, "csv") + data)
    else:
        with open(p, "ab") as f:
            f.write(data)
    return p


def write_json(path: str | os.PathLike, obj: Any, indent: int | None = 2) -> Path:
    """Write ``obj`` as strict JSON (UTF-8).

    numpy/JAX scalars and arrays become numbers and nested lists, NaN and ±inf ``null``,
    NamedTuples and dataclasses (eqx Modules) objects of their fields, paths strings.

    Returns
    -------
    The path written.
    """
    p = Path(path)
    p.write_text(json_text(obj, indent), encoding="utf-8")
    return p


def json_text(obj: Any, indent: int | None = 2) -> str:
    """The strict JSON text :func:`write_json` writes (with a final newline)."""
    return json.dumps(_to_python(obj), indent=indent, allow_nan=False, ensure_ascii=False) + "\n"
