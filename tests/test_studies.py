"""The measurement-performance studies (issue 6): methods, noise, sizing, design optimisation.

Each runs its ``--quick`` form once per module (``main(quick=True)``) and checks measured numbers
against the thresholds of the issue; the full runs are ``@pytest.mark.slow``.
"""

import csv
import dataclasses
import math

import numpy as np
import pytest

from studies import methods

STUDIES = (methods,)


def _rows(path):
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def _f(v):
    return float(v) if v not in ("", None) else math.nan


def test_study_contract():
    for mod in STUDIES:
        cfg = mod.Config.quick()
        assert dataclasses.is_dataclass(cfg) and isinstance(cfg, mod.Config)
        with pytest.raises(dataclasses.FrozenInstanceError):
            cfg.seed = 3
        for name in ("run", "write_csv", "plot", "main"):
            assert callable(getattr(mod, name))


# -- methods (Fig. 5) ------------------------------------------------------------------------
@pytest.fixture(scope="module")
def methods_quick(tmp_path_factory):
    out = tmp_path_factory.mktemp("methods")
    paths = methods.main(quick=True, out=out)
    return paths, _rows(paths[0])


def test_methods_quick_files(methods_quick):
    paths, rows = methods_quick
    assert [p.name for p in paths] == ["methods.csv", "methods.png"]
    assert all(p.stat().st_size > 0 for p in paths)
    frames = [r for r in rows if r["kind"] == "frame"]
    assert len(frames) == 3 * 5 * 4  # 3 methods × 5 steps × 4 frames
    assert all(np.isfinite(_f(r["measured_nm"])) for r in frames)


def test_methods_quick_resolution(methods_quick):
    """Phase resolves 50 nm (and 10 nm); finder edges and centroid do not resolve 10 nm."""
    _, rows = methods_quick
    summ = {r["method"]: r for r in rows if r["kind"] == "summary"}
    steps = [r for r in rows if r["kind"] == "step"]

    def resolved(m, a):
        return all(r["resolved"] == "1" for r in steps
                   if r["method"] == m and _f(r["amplitude_nm"]) == a)

    assert resolved("phase", 50.0) and resolved("phase", 10.0)
    assert _f(summ["phase"]["smallest_resolved_nm"]) == 10.0
    for m in ("finder", "centroid"):
        assert not resolved(m, 10.0)
        s = _f(summ[m]["smallest_resolved_nm"])
        assert math.isnan(s) or s >= 20.0
    # noise: phase ≈ the 2 nm of Table I; the finder and centroid several times more
    assert 1.2 < _f(summ["phase"]["noise_std_nm"]) < 3.5
    assert _f(summ["finder"]["noise_std_nm"]) > 2 * _f(summ["phase"]["noise_std_nm"])
    assert _f(summ["centroid"]["noise_std_nm"]) > 2 * _f(summ["phase"]["noise_std_nm"])
    assert "0.69 um/px" in summ["phase"]["condition"]


@pytest.mark.slow
def test_methods_full(tmp_path):
    paths = methods.main(quick=False, out=tmp_path)
    rows = _rows(paths[0])
    summ = {r["method"]: r for r in rows if r["kind"] == "summary"}
    assert _f(summ["phase"]["smallest_resolved_nm"]) <= 50.0
    for m in ("finder", "centroid"):
        s = _f(summ[m]["smallest_resolved_nm"])
        assert math.isnan(s) or s >= 20.0
