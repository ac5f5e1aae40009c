"""Studies that reproduce and extend the published HP-code results, installed as ``hpjax_studies``.

Each study is a module with a frozen ``Config`` (``Config.quick()`` its reduced form), ``run``,
``write_csv``, ``plot``, ``summary_lines`` and ``main``; every ``main`` goes through one runner
(:func:`hpjax_studies._common.run_and_write`) that writes ``NAME.csv`` and ``NAME.png`` and prints
the summary. Run one with :func:`run`, ``hpjax study NAME`` or ``python -m hpjax_studies NAME``:

>>> import hpjax_studies
>>> sorted(hpjax_studies.available())  # doctest: +SKIP
['assembly', 'calibration', 'compression', 'efficiency', 'methods', 'noise', 'sizing']
>>> hpjax_studies.run("noise", quick=True, out="results")  # doctest: +SKIP

Importing this package is cheap: the study modules (and JAX) load only in :func:`run`.
"""

from __future__ import annotations

import importlib
from pathlib import Path
from typing import NamedTuple

__all__ = ["StudyInfo", "available", "run"]


class StudyInfo(NamedTuple):
    """One study: ``name`` (the module), ``summary`` (one line), ``quick_seconds`` (s: the
    measured CPU time, user + system, of a ``quick`` run in a fresh process, compilation
    included and no persistent compilation cache; an upper estimate of its wall time on 2 idle
    CPU cores, which JAX keeps busy together), ``shards`` (whether ``devices`` shards it)."""

    name: str
    summary: str
    quick_seconds: float
    shards: bool = False


_STUDIES = (
    StudyInfo("assembly", "Micro-fluidic chip assembly by visual servoing, simulated end to end "
              "(André et al., T-ASE 2022)", 58.0),
    StudyInfo("calibration", "Calibration of the CT-joint force sensor against a reference "
              "sensor (André et al., T-ASE 2022)", 20.0),
    StudyInfo("compression", "Transverse compression of a single fibre with the CT-joint sensor "
              "(André et al., T-ASE 2022)", 16.0),
    StudyInfo("efficiency", "Efficiency of detect and refine against the Cramér–Rao bound over "
              "code designs (N, pixel period)", 52.0),
    StudyInfo("methods", "Finder edges, centroid and phase on a nm square signal "
              "(André et al., T-ASE 2022, Fig. 5)", 58.0),
    StudyInfo("noise", "Static noise, linearity and resolution of the phase method "
              "(André et al., Table I, Fig. 6)", 92.0),
    StudyInfo("sizing", "Pose error against the number of periods, with the CRLB "
              "(André et al., T-ASE 2022, Fig. 4)", 76.0, shards=True),
)
"""The registry; each summary is the first line of its module's docstring."""


def available() -> dict[str, StudyInfo]:
    """The studies, by name (sorted)."""
    return {s.name: s for s in _STUDIES}


def run(name: str, *, quick: bool = False, out: str | Path = ".",
        devices: int | None = None) -> list[Path]:
    """Run study ``name`` (``quick``: its reduced form), write its CSV and PNG into ``out``,
    print its summary; returns the paths written. Runs JAX in float64 (turns
    ``jax_enable_x64`` on, as the ``hpjax`` command does).

    ``devices`` N shards a study that supports it (``StudyInfo.shards``) over N devices; for
    the others a note is printed and it is ignored. ``ValueError`` for an unknown name.
    """
    studies = available()
    if name not in studies:
        raise ValueError(f"unknown study {name!r}; available: {', '.join(studies)}")
    import jax

    jax.config.update("jax_enable_x64", True)
    module = importlib.import_module(f"{__name__}.{name}")
    kwargs = {}
    if devices is not None:
        if studies[name].shards:
            kwargs["devices"] = devices
        else:
            print(f"note: study {name!r} runs on one device; devices={devices} is ignored")
    return module.main(quick=quick, out=out, **kwargs)
