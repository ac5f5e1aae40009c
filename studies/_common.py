"""Shared plumbing of the studies: the runner behind every ``main``, tables, progress, devices."""

from __future__ import annotations

from collections.abc import Callable, Iterable, Mapping, Sequence
from pathlib import Path

import numpy as np

from hpjax import io


def significant(v, digits: int | None):
    """A float ``v`` rounded to ``digits`` significant digits (None, other types, NaN and ±inf:
    ``v`` as it is)."""
    if digits is not None and isinstance(v, (float, np.floating)) and np.isfinite(v):
        return float(f"{float(v):.{digits}g}")
    return v


def write_table(path: str | Path, columns: Sequence[str], rows: Iterable[Mapping],
                digits: int | None = None) -> Path:
    """Write ``rows`` (dicts) as CSV with header ``columns`` through :func:`hpjax.io.write_csv`;
    floats rounded to ``digits`` significant digits first (None: full precision). NaN and ±inf
    give empty cells."""
    return io.write_csv(path, ({k: significant(v, digits) for k, v in row.items()}
                               for row in rows), fieldnames=columns)


def progress_bar(total: int, name: str, unit: str, enabled: bool | None = None):
    """A :mod:`tqdm` bar on stderr for a study's long phase; ``enabled`` None: only when stderr
    is a terminal."""
    from tqdm import tqdm

    return tqdm(total=total, desc=name, unit=unit,
                disable=None if enabled is None else not enabled)


def figure(nrows: int, ncols: int, figsize: tuple[float, float], **kw):
    """A matplotlib ``Figure`` and its ``nrows`` × ``ncols`` axes, without pyplot (the caller's
    backend and open figures stay as they are); ``kw`` go to ``Figure.subplots``."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=figsize)
    return fig, fig.subplots(nrows, ncols, **kw)


def save_figure(fig, path: str | Path, dpi: int = 110) -> Path:
    """Tight layout, then ``fig`` written to ``path`` (PNG, ``dpi``)."""
    fig.tight_layout()
    fig.savefig(path, dpi=dpi)
    return Path(path)


def run_and_write(name: str, config, run: Callable, write_csv: Callable, plot: Callable,
                  summary_lines: Callable, out: str | Path,
                  extra: Callable | None = None) -> list[Path]:
    """The runner of every study's ``main``: ``results = run(config)``, then ``NAME.csv``
    (``write_csv``) and ``NAME.png`` (``plot``) into ``out`` (created), the paths of
    ``extra(results, out)`` if given, and the ``summary_lines`` printed. Returns the paths."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    results = run(config)
    paths = [write_csv(results, out / f"{name}.csv"), plot(results, out / f"{name}.png")]
    if extra is not None:
        paths += extra(results, out)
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
