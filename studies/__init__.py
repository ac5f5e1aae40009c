"""Studies that reproduce and extend the published HP-code results, installed as ``hpjax_studies``.

Each study is a module with a frozen ``Config`` (``Config.quick()`` its reduced form), ``run``,
``write_csv``, ``plot``, ``summary_lines`` and ``main``; every ``main`` goes through one runner
(:func:`hpjax_studies._common.run_and_write`) that writes ``NAME.csv`` and ``NAME.png`` and prints
the summary. Run one with :func:`run`, ``hpjax study NAME`` or ``python -m hpjax_studies NAME``:

>>> import hpjax_studies
>>> sorted(hpjax_studies.available())  # doctest: +SKIP
['assembly', 'calibration', 'compression', 'methods', 'noise', 'sizing']
>>> hpjax_studies.run("noise", quick=True, out="results")  # doctest: +SKIP

Importing this package is cheap: the study modules (and JAX) load only in :func:`run`.
"""

from __future__ import annotations

import importlib
from pathlib import Path
from typing import NamedTuple

__all__ = ["StudyInfo", "available", "run"]


class StudyInfo(NamedTuple):
    """One study: ``name`` (the module), ``summary`` (one line), ``quick_seconds`` (wall time of
    the ``quick`` run measured on 2 CPU cores, s, compilation included), ``shards`` (whether
    ``devices`` shards it)."""

    name: str
    summary: str
    quick_seconds: float
    shards: bool = False


_STUDIES = (
    StudyInfo("assembly", "chip assembly by visual servoing, simulated end to end "
              "(André et al. 2022, §V)", 60.0),
    StudyInfo("calibration", "CT-joint force-sensor calibration against a reference sensor "
              "(André et al. 2022, §IV)", 25.0),
    StudyInfo("compression", "transverse compression of a single fibre with the CT-joint sensor "
              "(André et al. 2022, §IV)", 25.0),
    StudyInfo("methods", "finder edges, centroid and phase on a nm square signal "
              "(André et al. 2022, Fig. 5)", 40.0),
    StudyInfo("noise", "static noise, linearity and resolution of the phase method "
              "(André et al. 2022, Table I, Fig. 6)", 60.0),
    StudyInfo("sizing", "pose error against the number of periods, with the CRLB "
              "(André et al. 2022, Fig. 4)", 90.0, shards=True),
)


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
