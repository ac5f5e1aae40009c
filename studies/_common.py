"""Shared plumbing of the studies: CSV rows with a fixed float precision, and ``main``."""

from __future__ import annotations

import csv
from collections.abc import Callable, Iterable, Mapping, Sequence
from pathlib import Path

import numpy as np


def write_rows(path: Path, columns: Sequence[str], rows: Iterable[Mapping],
               digits: int = 8) -> Path:
    """Write ``rows`` (dicts) to ``path`` as CSV with header ``columns``; floats with
    ``digits`` significant digits."""
    with path.open("w", newline="") as fh:
        w = csv.DictWriter(fh, columns)
        w.writeheader()
        for row in rows:
            w.writerow({k: (f"{float(v):.{digits}g}" if isinstance(v, (float, np.floating))
                            else v) for k, v in row.items()})
    return path


def run_and_write(name: str, config, run: Callable, write_csv: Callable, plot: Callable,
                  summary_lines: Callable, out: str | Path) -> list[Path]:
    """Run a study, write ``NAME.csv`` and ``NAME.png`` into ``out``, print its summary."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    results = run(config)
    paths = [write_csv(results, out / f"{name}.csv"), plot(results, out / f"{name}.png")]
    for line in summary_lines(results):
        print(line)
    return paths
