"""Shared plumbing of the studies: CSV rows with a fixed float precision, ``main``, devices."""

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


def study_mesh(devices: int | None):
    """The 1-D device mesh of ``--devices N`` (None → None: one device, no sharding).

    On a CPU machine, N CPU devices are set up first (``jax_num_cpu_devices``, which works only
    before JAX's first computation; ``ValueError`` with the reason otherwise); ``ValueError``
    when fewer than N devices exist. Prints the devices used.
    """
    if devices is None:
        return None
    import jax

    import hpjax

    hpjax.set_cpu_devices(devices)
    mesh = hpjax.device_mesh(int(devices))
    devs = list(mesh.devices.flat)
    print(f"sharding over {len(devs)} {devs[0].platform} device(s) "
          f"({jax.process_count()} process(es))")
    return mesh
