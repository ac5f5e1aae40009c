"""The sensor studies: calibration and compression."""

import csv
import dataclasses
import sys

import numpy as np
import pytest

import hpjax

if "hpjax.sensor" not in sys.modules:  # until hpjax/__init__ imports it under conftest's hook
    from jaxtyping import install_import_hook

    with install_import_hook("hpjax.sensor", "beartype.beartype"):
        import hpjax.sensor  # noqa: F401
import hpjax_studies  # noqa: E402
from hpjax import sensor  # noqa: E402
from hpjax_studies import calibration, compression  # noqa: E402


def _rows(path):
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def test_calibration_study_quick(tmp_path, capsys):
    res = calibration.run(calibration.Config.quick(), progress=True)
    assert "calibration" in capsys.readouterr().err  # the tqdm bar of the chunks
    assert res.summary.overall.n == 60
    paths = [calibration.write_csv(res, tmp_path / "calibration.csv"),
             calibration.plot(res, tmp_path / "calibration.png")]
    assert all(p.is_file() and p.stat().st_size > 0 for p in paths)
    rows = _rows(paths[0])
    fits = [r for r in rows if r["kind"] == "fit"]
    assert len(fits) == 60 and all(r["status"] == "ok" for r in fits)
    (overall,) = [r for r in rows if r["kind"] == "all"]
    assert abs(float(overall["k_N_per_m"]) - 667.0) <= 0.5  # recovered mean k
    assert 0.5 < float(overall["k_se_N_per_m"]) < 1.5  # sensor-to-sensor spread ≈ 1 N/m
    assert float(overall["thickness_diff_pct"]) == pytest.approx(-5.18, abs=0.05)
    (theory,) = [r for r in rows if r["kind"] == "theory"]
    assert float(theory["k_N_per_m"]) == pytest.approx(782.4, abs=0.05)
    (mc,) = [r for r in rows if r["kind"] == "montecarlo"]
    assert 0.85 <= float(mc["se_ratio"]) <= 1.15
    assert 0.63 <= float(mc["coverage"]) <= 0.73
    for r in fits:
        assert 0.2 < float(r["residual_rms_mN"]) < 0.35  # ≈ the 0.27 mN reference noise
    out = "\n".join(calibration.summary_lines(res))
    assert "k = 667" in out and "Monte Carlo" in out


def test_compression_study_quick(tmp_path, capsys):
    paths = hpjax_studies.run("compression", quick=True, out=tmp_path)
    assert [p.name for p in paths] == ["compression.csv", "compression.png"]
    assert all(p.is_file() and p.stat().st_size > 0 for p in paths)
    rows = _rows(paths[0])
    assert len(rows) == 600
    f = np.array([float(r["force_mN"]) for r in rows])
    f_true = np.array([float(r["force_true_mN"]) for r in rows])
    assert np.max(np.abs(f - f_true)) < 0.02  # HP-code force noise ≈ 2 µN
    assert 20 < f.max() < 35
    # contact: the first in-contact row is within 3 samples of the true end of the free phase
    first = next(i for i, r in enumerate(rows) if r["in_contact"] == "1")
    first_true = next(i for i, r in enumerate(rows) if r["phase_true"] != "free")
    assert abs(first - first_true) <= 3
    # the stiffness re-fitted from the CSV's near-linear segment is the law's tangent stiffness
    seg = [r for r in rows if r["in_segment"] == "1"]
    assert len(seg) > 100 and all(r["phase_true"] == "compression" for r in seg)
    x = np.array([float(r["dm_um"]) for r in seg]) * 1e-6
    y = np.array([float(r["force_mN"]) for r in seg]) * 1e-3
    k = np.polyfit(x, y, 1)[0]
    dm_true = np.mean([float(r["dm_true_um"]) for r in seg]) * 1e-6
    cfg = compression.Config.quick()
    k_true = float(sensor.simulate.true_stiffness(cfg.fibre(), dm_true))
    assert abs(k / k_true - 1) < 0.02
    out = capsys.readouterr().out
    assert "fibre transverse stiffness" in out and "contact at sample" in out


def test_compression_rendered_end_to_end():
    """Two codes rendered per frame, measured by hpjax.detect, turned into force/displacement."""
    cfg = dataclasses.replace(compression.Config.quick(), rendered_steps=8)
    r = compression.run_rendered(cfg)
    assert r.n_ok == 8
    assert r.pixel_size == pytest.approx(cfg.pixel_size, rel=1e-3)
    assert r.dy_error_rms < 5e-9  # relative displacement to a few nm from 8-px-period codes
    assert r.dm_error_rms < 5e-9
    assert abs(r.contact_index - r.contact_index_true) <= 1
    assert np.max(np.abs(r.force - r.force_true)) < 5e-6  # N


@pytest.mark.slow
def test_studies_full(tmp_path):
    for name in ("calibration", "compression"):
        paths = hpjax_studies.run(name, out=tmp_path)
        assert all(p.is_file() for p in paths)
