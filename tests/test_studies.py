"""The studies' registry and packaging, and the measurement-performance studies: methods, noise,
sizing, design optimisation.

Each study runs its quick form once per module and its measured numbers are checked against the
published values; the full runs are ``@pytest.mark.slow``.
"""

import csv
import dataclasses
import importlib
import math
import pkgutil
import sys
import tomllib
import types
from pathlib import Path

import numpy as np
import pytest

import hpjax
import hpjax_studies
from hpjax_studies import efficiency, methods, noise, sizing


def _rows(path):
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def _f(v):
    return float(v) if v not in ("", None) else math.nan


@pytest.mark.parametrize("name", sorted(hpjax_studies.available()))
def test_study_contract(name):
    """Every study: a frozen Config with a quick form, run / write_csv / plot / summary_lines /
    main."""
    mod = importlib.import_module(f"hpjax_studies.{name}")
    cfg = mod.Config.quick()
    assert dataclasses.is_dataclass(cfg) and isinstance(cfg, mod.Config)
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.seed = 3
    for fn in ("run", "write_csv", "plot", "summary_lines", "main"):
        assert callable(getattr(mod, fn))
    assert mod.__doc__.splitlines()[0] == hpjax_studies.available()[name].summary + "."


def _quick(tmp_path_factory, name):
    """The quick study through the registry: its paths and CSV rows."""
    paths = hpjax_studies.run(name, quick=True, out=tmp_path_factory.mktemp(name))
    return paths, _rows(paths[0])


def test_registry_lists_every_study():
    """available(): one entry per study module (a module with ``main``), one-line summaries."""
    pkg = Path(hpjax_studies.__file__).parent
    modules = {m.name for m in pkgutil.iter_modules([str(pkg)]) if not m.name.startswith("_")
               and "\ndef main(" in (pkg / f"{m.name}.py").read_text()}
    studies = hpjax_studies.available()
    assert set(studies) == modules == {"assembly", "calibration", "compression", "efficiency",
                                       "methods", "noise", "sizing"}
    for name, info in studies.items():
        assert info.name == name and info.summary and "\n" not in info.summary
        assert 0 < info.quick_seconds <= 600
    assert [n for n, s in studies.items() if s.shards] == ["sizing"]


def test_run_rejects_an_unknown_name():
    with pytest.raises(ValueError, match="available: assembly, calibration"):
        hpjax_studies.run("no_such_study")


def test_run_passes_devices_only_to_sharding_studies(monkeypatch, capsys, tmp_path):
    calls = {}

    def fake(name):
        def main(quick=False, out=".", **kw):
            calls[name] = (quick, out, kw)
            return [Path(out) / f"{name}.csv"]
        return types.SimpleNamespace(main=main)

    for name in ("noise", "sizing"):
        monkeypatch.setitem(sys.modules, f"hpjax_studies.{name}", fake(name))
    assert hpjax_studies.run("noise", quick=True, out=tmp_path, devices=2) == [
        tmp_path / "noise.csv"]
    assert calls["noise"] == (True, tmp_path, {}) and "ignored" in capsys.readouterr().out
    hpjax_studies.run("sizing", out=tmp_path, devices=3)
    assert calls["sizing"] == (False, tmp_path, {"devices": 3})


def test_packaging_lists_every_subpackage():
    """The explicit package list of pyproject.toml (needed to install studies/ as hpjax_studies)
    names every package of the tree."""
    root = Path(__file__).parent.parent
    cfg = tomllib.loads((root / "pyproject.toml").read_text())["tool"]["setuptools"]
    tree = {".".join(p.parent.relative_to(root).parts) for p in root.glob("hpjax/**/__init__.py")}
    assert set(cfg["packages"]) == tree | {"hpjax_studies"}
    assert cfg["package-dir"] == {"hpjax_studies": "studies"}


# -- methods (Fig. 5) ------------------------------------------------------------------------
@pytest.fixture(scope="module")
def methods_quick(tmp_path_factory):
    return _quick(tmp_path_factory, "methods")


@pytest.mark.slow  # a minute or more on 2 cores: kept out of the default run
def test_methods_quick_files(methods_quick):
    paths, rows = methods_quick
    assert [p.name for p in paths] == ["methods.csv", "methods.png"]
    assert all(p.stat().st_size > 0 for p in paths)
    frames = [r for r in rows if r["kind"] == "frame"]
    assert len(frames) == 3 * 5 * 4  # 3 methods × 5 steps × 4 frames
    assert all(np.isfinite(_f(r["measured_nm"])) for r in frames)


@pytest.mark.slow  # a minute or more on 2 cores: kept out of the default run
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


# -- noise (Table I, Fig. 6) -----------------------------------------------------------------
@pytest.fixture(scope="module")
def noise_quick(tmp_path_factory):
    return _quick(tmp_path_factory, "noise")


@pytest.mark.slow  # a minute or more on 2 cores: kept out of the default run
def test_noise_quick(noise_quick):
    """Static std near Table I (12 frames: ±40 %), linearity within the published errors, 5 nm
    and 10 µrad steps resolved (one step of 8 frames each)."""
    paths, rows = noise_quick
    assert [p.name for p in paths] == ["noise.csv", "noise.png"]
    static = {r["axis"]: r for r in rows if r["kind"] == "static"}
    for ax, pub in (("x", 1.8), ("y", 2.4), ("theta", 4.56)):
        assert _f(static[ax]["published"]) == pub
        assert 0.6 < _f(static[ax]["ratio"]) < 1.4, (ax, static[ax]["value"])
    lin = {r["axis"]: r for r in rows if r["kind"] == "linearity_error" and r["name"] == "noisy"}
    assert _f(lin["x"]["value"]) <= 0.09
    assert _f(lin["theta"]["value"]) <= 0.005
    ideal = {r["axis"]: _f(r["value"]) for r in rows
             if r["kind"] == "linearity_error" and r["name"] == "ideal"}
    assert 0 <= ideal["x"] < 1e-3 and 0 <= ideal["theta"] < 1e-3  # noise-free: the method's own
    steps = [r for r in rows if r["kind"] == "step"]
    assert {r["axis"] for r in steps} == {"x", "theta"}
    assert all(r["resolved"] == "1" for r in steps)
    calib = {r["name"]: _f(r["value"]) for r in rows if r["kind"] == "calibration"}
    assert calib["gain_e_per_DN"] > 0 and 0 < calib["crlb_x_nm"] < 1.8


@pytest.mark.slow
def test_noise_full(tmp_path):
    """Calibrated model within 20 % of Table I; linearity ≤ 0.09 % and ≤ 0.005 %; steps."""
    rows = _rows(noise.main(quick=False, out=tmp_path)[0])
    for r in (r for r in rows if r["kind"] == "static"):
        assert 0.8 <= _f(r["ratio"]) <= 1.2, r
    lin = {r["axis"]: r for r in rows if r["kind"] == "linearity_error" and r["name"] == "noisy"}
    assert _f(lin["x"]["value"]) <= 0.09 and _f(lin["theta"]["value"]) <= 0.005
    assert all(r["resolved"] == "1" for r in rows if r["kind"] == "step")


# -- sizing (Fig. 4) -------------------------------------------------------------------------
def test_dot_patch_layout():
    p = sizing.DotPatch(9, 5.0)
    assert p.n_periods == 5 and p.modules.sum() == 25 and p.modules[0, 0] and not p.modules[0, 1]
    with pytest.raises(ValueError):
        sizing.DotPatch(8, 5.0)
    assert sizing.Config().snapshot(31) % 8 == 0


@pytest.fixture(scope="module")
def sizing_quick(tmp_path_factory):
    return _quick(tmp_path_factory, "sizing")


@pytest.mark.slow  # ≈ 85 s on 2 cores (it refines), like the other studies' quick runs
def test_sizing_quick(sizing_quick):
    """P = 5 and 17, 24 poses: perfect < 1e-3 px at P = 5 (target 0.01), ≤ 1e-4 px / 5e-6 rad at 17;
    noisy estimator and ML refinement against the CRLB (loose bars: 24 and 12 poses)."""
    paths, rows = sizing_quick
    assert [p.name for p in paths] == ["sizing.csv", "sizing.png"]
    row = {(int(r["periods"]), r["condition"]): r for r in rows}
    assert _f(row[5, "perfect"]["std_x_px"]) < 1e-3 and _f(row[5, "perfect"]["std_y_px"]) < 1e-3
    assert _f(row[17, "perfect"]["std_x_px"]) <= 1e-4 and _f(row[17, "perfect"]["std_y_px"]) <= 1e-4
    assert _f(row[17, "perfect"]["std_theta_rad"]) <= 5e-6
    assert "650" in row[5, "noisy"]["noise"] and "2000" in row[5, "noisy"]["noise"]
    for p in (5, 17):
        n, g = row[p, "noisy"], row[p, "refined"]
        assert 0.9 * _f(n["crlb_x_px"]) < _f(n["std_x_px"])  # no estimator beats the bound
        for ax in ("x", "y", "theta"):
            assert _f(n[f"ratio_{ax}"]) < 2.5, (p, ax, n[f"ratio_{ax}"])
            assert _f(g[f"ratio_{ax}"]) < 1.6, (p, ax, g[f"ratio_{ax}"])
        assert int(g["n_ok"]) >= 0.9 * int(g["n"])  # Gauss–Newton converged
    # the bound shrinks with the number of periods
    assert _f(row[17, "noisy"]["crlb_x_px"]) < 0.5 * _f(row[5, "noisy"]["crlb_x_px"])


@pytest.mark.slow
def test_sizing_full(tmp_path):
    rows = _rows(sizing.main(quick=False, out=tmp_path)[0])
    row = {(int(r["periods"]), r["condition"]): r for r in rows}
    periods = sorted({p for p, _ in row})
    assert periods[0] == 5 and periods[-1] >= 31 and len(periods) >= 14
    assert _f(row[5, "perfect"]["std_x_px"]) < 0.01
    for p in (q for q in periods if q >= 17):
        f = row[p, "perfect"]
        assert _f(f["std_x_px"]) <= 1e-4 and _f(f["std_y_px"]) <= 1e-4, p
        assert _f(f["std_theta_rad"]) <= 5e-6, p
    # regression bars of the noisy estimator (measured 0.96–1.44 in x, y, 0.93–1.29 in θ)
    for p in periods:
        n = row[p, "noisy"]
        assert max(_f(n["ratio_x"]), _f(n["ratio_y"])) <= 1.5 and _f(n["ratio_theta"]) <= 1.8, p
    for p in (q for q in periods if (q, "refined") in row):
        g = row[p, "refined"]
        assert max(_f(g[f"ratio_{ax}"]) for ax in ("x", "y", "theta")) <= 1.5, p
    # the targets: the estimator within 1.4× (x, y) and 1.8× (θ) of the bound at every
    # count, the refinement within 1.1× (measured ≤ 1.28 / 1.29 and 0.98–1.05, 400 poses)
    missed = [(p, c, ax, round(_f(row[p, c][f"ratio_{ax}"]), 2)) for (p, c) in row
              if c in ("noisy", "refined") for ax in ("x", "y", "theta")
              if _f(row[p, c][f"ratio_{ax}"]) > (1.1 if c == "refined" else
                                                  1.8 if ax == "theta" else 1.4)]
    assert not missed, f"efficiency targets missed (count, condition, axis, ratio): {missed}"
    assert all(int(row[p, "refined"]["n"]) >= 400 for p in periods if (p, "refined") in row)


# -- efficiency map ---------------------------------------------------------------------------
def test_efficiency_geometry():
    """Image sizes; the cells beyond detect's largest snapshot; the periodic-area weights: at
    one pixel per module, the modules of the periodic area less the ID row."""
    assert efficiency.image_side(33, 8.0) == 224 and efficiency.image_side(41, 32.0) == 1008
    cfg = efficiency.Config()
    assert "1024 px" in efficiency.impossible(cfg, 33, 48.0)
    assert efficiency.impossible(cfg, 41, 32.0) == efficiency.impossible(cfg, 25, 48.0) == ""
    code = hpjax.HPCode(17, 2.0)  # 1 px modules
    w = efficiency.periodic_weights(code, hpjax.Pose(15.0, 15.0, 0.0), (31, 31))  # code: 7…23
    assert set(np.unique(w)) == {0.0, 1.0}
    # 17² − 3 finder blocks of 8² = 97 periodic modules, less the one in the ID row
    assert w.sum() == code.periodic_mask()[1:].sum() == 96
    assert w[15, 15] == 1 and w[7, 15] == 0 and w[10, 10] == 0 and w[20, 20] == 1
    assert w[:7].sum() == w[:, :7].sum() == w[24:].sum() == 0  # background
    # rotated by π/2 about the centre: the same count (module centres stay on pixel centres)
    turned = efficiency.periodic_weights(code, hpjax.Pose(15.0, 15.0, np.pi / 2), (31, 31))
    assert turned.sum() == 96 and turned[15, 23] == 0 and turned[15, 7] == 1  # ID row: right
    assert turned[10, 20] == 0 and turned[20, 10] == 1  # finder, plain corner


@pytest.fixture(scope="module")
def efficiency_quick(tmp_path_factory):
    return _quick(tmp_path_factory, "efficiency")


@pytest.mark.slow  # ≈ 80 s on 2 cores: the map's quick run
def test_efficiency_quick(efficiency_quick):
    """N = 33 at 8 px, 16 frames, 8 refined: every frame detected and refined; detect and
    refine within the sampling spread of a std from 16 and 8 frames about their measured
    efficiency (nothing beats the bound by more than noise); the confined bound above the
    full one; the cell beyond detect's largest snapshot reported, not measured."""
    paths, rows = efficiency_quick
    assert [p.name for p in paths] == ["efficiency.csv", "efficiency.png"]
    assert all(p.stat().st_size > 10_000 for p in paths[1:])
    row = {(int(r["n_modules"]), _f(r["pixel_period_px"])): r for r in rows}
    r = row[33, 8.0]
    assert int(r["n_detected"]) == 16 and int(r["n_refined"]) == int(r["n_refine"]) == 8
    assert r["note"] == "" and "650 DN" in r["condition"]
    for ax in ("x", "y", "theta"):
        # a std from 16 frames lies within × 0.48 … 1.59 of the true one (0.1 % quantiles),
        # from 8 within × 0.29 … 1.86; detect here: 1.3–1.7 × the bound (40 frames)
        assert 0.5 <= _f(r[f"detect_ratio_{ax}"]) <= 2.7, (ax, r[f"detect_ratio_{ax}"])
        assert 0.3 <= _f(r[f"refine_ratio_{ax}"]) <= 1.9, (ax, r[f"refine_ratio_{ax}"])
        assert 1.0 < _f(r[f"confined_ratio_{ax}"]) < 1.6, (ax, r[f"confined_ratio_{ax}"])
        assert abs(_f(r[f"detect_bias_{ax}"])) < 3 * _f(r[f"detect_std_{ax}"]) / 4  # σ/√16
    assert 0.01 < _f(r["crlb_x_px"]) < 0.02 and 0.01 < _f(r["crlb_y_px"]) < 0.02
    far = row[41, 48.0]
    assert "1024 px" in far["note"] and far["detect_ratio_x"] == "" and far["crlb_x_px"] == ""


# -- design optimisation notebook ------------------------------------------------------------
@pytest.mark.slow  # a minute or more on 2 cores: kept out of the default run
def test_design_notebook_quick():
    """The notebook runs in its reduced form (QUICK = True); both gradient optima agree with the
    brute-force grids within a grid step (the notebook asserts it; here from its results)."""
    import json
    from pathlib import Path

    import nbformat
    from nbclient import NotebookClient

    path = Path(sizing.__file__).with_name("design_optimisation.ipynb")
    nb = nbformat.read(path, as_version=4)
    (param,) = [c for c in nb.cells if "parameters" in c.metadata.get("tags", [])]
    param.source = "QUICK = True"
    NotebookClient(nb, timeout=900, kernel_name="python3",
                   resources={"metadata": {"path": str(path.parent.parent)}}).execute()
    text = "".join(o.get("text", "") for c in nb.cells if c.cell_type == "code"
                   for o in c.get("outputs", []))
    res = json.loads(text.split("RESULTS ", 1)[1].splitlines()[0])
    a, b = res["a"], res["b"]
    assert abs(a["p_opt_px"] - a["p_grid_px"]) <= a["grid_step_px"]
    assert 3.0 < a["p_opt_px"] < 12.0 and a["periods_in_window"] > 3
    assert abs(math.log(b["L_opt_mm"] / b["L_grid_mm"])) <= math.log(b["grid_ratio_L"])
    assert abs(math.log(b["t_opt_um"] / b["t_grid_um"])) <= math.log(b["grid_ratio_t"])
    assert b["resolution_uN"] == pytest.approx(10.0, rel=1e-6)
    assert b["range_mN"] == pytest.approx(200.0, rel=1e-6)
    assert abs(b["L_opt_mm"] / b["L_exact_mm"] - 1) < 1e-3  # the closed-form optimum
