"""The ``hpjax`` command, run in-process through ``hpjax.cli.main`` (and once as a subprocess).

The scenes share one compiled detector: N = 33 codes with a 6 px period (snapshot 256), two
per image, float64, as in the hidden ``hpjax demo --size small``.
"""

import csv
import json
import subprocess
import sys
import types

import numpy as np
import pytest

from hpjax import HPCode, cli
from hpjax.io import read_image, write_image

POSES = [(90.4321, 128.1234, 0.2), (226.789, 125.55, -1.3)]  # x, y (px), θ (rad)
IDS = [3, 300]


def _run(capsys, *argv):
    code = cli.main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


def _angle_diff(a, b):
    return float(np.angle(np.exp(1j * (a - b))))


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    """Two noise-free 12-bit codes rendered by ``hpjax render`` on a 256×320 image."""
    path = tmp_path_factory.mktemp("cli") / "scene.png"
    argv = ["render", "--out", path, "--shape", 256, 320, "--period", 6.0]
    for (x, y, th), i in zip(POSES, IDS, strict=True):
        argv += ["--pose", x, y, th, "--id", i]
    assert cli.main([str(a) for a in argv]) == 0
    return path


def test_python_m_help_subprocess():
    res = subprocess.run([sys.executable, "-m", "hpjax", "--help"], capture_output=True,
                         text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    for name in ("demo", "detect", "render", "export", "study", "jax_enable_x64"):
        assert name in res.stdout
    assert res.stderr == ""


@pytest.mark.parametrize("command", ["demo", "detect", "track", "render", "export", "study"])
def test_subcommand_help_has_an_example(capsys, command):
    code, out, err = _run(capsys, command, "--help")
    assert code == 0 and err == ""
    assert "example" in out and f"hpjax {command}" in out


def test_no_command_prints_help_and_version(capsys):
    code, out, _ = _run(capsys)
    assert code == 0 and "commands" in out
    code, out, _ = _run(capsys, "--version")
    assert code == 0 and out.startswith("hpjax ")


def test_demo_small(capsys, tmp_path):
    code, out, err = _run(capsys, "demo", "--size", "small", "--out", tmp_path, "--seed", 1)
    assert code == 0, err
    image = read_image(tmp_path / "hpjax_demo.png")
    assert image.dtype == np.uint16 and image.shape == (256, 320)
    # it shows in an image viewer: the 12-bit data × 16, 99th percentile above 25 % of 65535
    assert np.all(image % 16 == 0) and np.percentile(image, 99) > 0.25 * 65535
    assert "× 16" in out
    assert "wrote" in out and "pose of code 2 in the axes of code 1" in out
    # the table of error / CRLB σ (x, y, θ, pixel size of both codes): noisy but not wild
    lines = out.splitlines()
    start = next(i for i, line in enumerate(lines) if line.rstrip().endswith("error/σ"))
    table = lines[start + 1 : lines.index("", start)]
    ratios = [float(line.split()[-1]) for line in table]
    assert len(ratios) == 8
    assert max(ratios) < 6


def test_render_detect_round_trip_csv_json_overlay(capsys, scene, tmp_path):
    csv_path = tmp_path / "poses.csv"
    overlay = tmp_path / "overlay.png"
    code, out, err = _run(capsys, "detect", scene, "--period", 6.0, "--out", csv_path,
                          "--overlay", overlay, "--n-modules", 33)
    assert code == 0, err
    assert "wrote 2 markers" in out and "overlay" in out
    with open(csv_path, newline="") as f:
        rows = list(csv.DictReader(f))
    code, out, err = _run(capsys, "detect", scene, "--period", 6.0, "--format", "json")
    assert code == 0, err
    objects = json.loads(out)  # stdout holds only the JSON
    assert isinstance(objects, list) and len(objects) == 2 == len(rows)
    for table in (rows, objects):
        by_id = {int(r["id"]): r for r in table}
        assert sorted(by_id) == IDS
        for (x, y, th), i in zip(POSES, IDS, strict=True):
            r = by_id[i]
            assert r["status"] == "ok" and r["file"] == str(scene)
            assert abs(float(r["x"]) - x) < 1e-3
            assert abs(float(r["y"]) - y) < 1e-3
            assert abs(_angle_diff(float(r["theta"]), th)) < 1e-5
            assert abs(float(r["pixel_size"]) - 1.0) < 1e-4
            assert int(r["n_modules"]) == 33 and r["polarity"] == "bright"
    drawn = read_image(overlay, gray=False)
    assert drawn.ndim == 3 and drawn.shape[0] > 100


def test_detect_refine(capsys, scene):
    """--refine: ML refinement of the detected markers (the 12-bit rounding is the only
    noise here, so the refined poses stay within 1e-3 px of the truth)."""
    code, out, err = _run(capsys, "detect", scene, "--period", 6.0, "--refine",
                          "--format", "json")
    assert code == 0, err
    by_id = {int(r["id"]): r for r in json.loads(out)}
    for (x, y, th), i in zip(POSES, IDS, strict=True):
        r = by_id[i]
        assert r["refine_status"] == "converged"
        assert abs(float(r["x"]) - x) < 1e-3 and abs(float(r["y"]) - y) < 1e-3
        assert abs(_angle_diff(float(r["theta"]), th)) < 1e-5


def test_detect_table_several_images(capsys, scene, tmp_path):
    copy = tmp_path / "copy.png"
    copy.write_bytes(scene.read_bytes())
    code, out, err = _run(capsys, "detect", scene, copy, "--period", 6.0, "--overlay",
                          tmp_path / "ov.png")
    assert code == 0, err
    lines = out.splitlines()
    assert lines[0].split()[:3] == ["file", "id", "status"]
    assert sum(" ok " in line for line in lines) == 4
    assert len(list(tmp_path.glob("ov_*.png"))) == 2


def test_export_svg_png_gds(capsys, tmp_path):
    from hpjax.mask import svg_to_code

    code, out, _ = _run(capsys, "export", "--n-modules", 37, "--id", 5, "--period", 8,
                        "--out", tmp_path / "c.svg")
    assert code == 0 and "wrote" in out
    assert svg_to_code(tmp_path / "c.svg") == HPCode(37, 8.0, 5)
    code, _, _ = _run(capsys, "export", "--id", 7, "--period", 8, "--out", tmp_path / "c.png",
                      "--pixels-per-module", 3)
    assert code == 0
    png = read_image(tmp_path / "c.png")
    assert png.shape == ((33 + 4) * 3,) * 2
    assert HPCode.from_modules(png[6::3, 6::3][:33, :33] < 128, 8.0) == HPCode(33, 8.0, 7)
    pytest.importorskip("gdstk")
    code, _, _ = _run(capsys, "export", "--period", 8, "--out", tmp_path / "c.gds")
    assert code == 0 and (tmp_path / "c.gds").stat().st_size > 0


def test_render_and_export_json(capsys, tmp_path):
    """--format json prints one JSON object (the truth of a render, the layout of an export)."""
    code, out, err = _run(capsys, "render", "--out", tmp_path / "r.tif", "--shape", 96, 128,
                          "--period", 4, "--pose", 60.25, 47.5, 0.3, "--id", 9, "--bits", 0,
                          "--format", "json")
    assert code == 0, err
    info = json.loads(out)
    assert info["shape"] == [96, 128] and info["dtype"] == "float32" and info["bits"] is None
    assert info["codes"] == [{"id": 9, "n_modules": 33, "period": 4.0, "x": 60.25, "y": 47.5,
                              "theta": 0.3, "pixel_size": 1.0, "x_phys": 60.25, "y_phys": 47.5}]
    assert read_image(tmp_path / "r.tif").shape == (96, 128)
    code, out, err = _run(capsys, "export", "--id", 5, "--period", 8, "--out",
                          tmp_path / "c.svg", "--format", "json")
    assert code == 0, err
    info = json.loads(out)
    assert (info["format"], info["n_modules"], info["id"], info["id_bits"]) == ("svg", 33, 5, 9)
    assert info["side"] == 132.0 and info["module"] == 4.0


def test_study_list(capsys):
    for argv in (["study", "--list"], ["study"]):
        code, out, err = _run(capsys, *argv)
        assert code == 0 and err == ""
        assert "calibration" in out and "compression" in out


def test_study_runs_main_and_devices(capsys, tmp_path, monkeypatch):
    """The study contract: main(quick=, out=) → paths; --devices passed only when accepted."""
    calls = []

    def with_devices(quick, out, devices=1):
        calls.append((quick, out, devices))
        return [out / "a.csv"]

    def without(quick=False, out="."):
        calls.append((quick, out))
        return [out / "b.csv", out / "b.png"]

    for name, fn in (("fake_dev", with_devices), ("fake_plain", without)):
        monkeypatch.setitem(sys.modules, f"studies.{name}", types.SimpleNamespace(main=fn))
    monkeypatch.setattr(cli.study, "_studies", lambda: {"fake_dev": "", "fake_plain": ""})
    code, out, _ = _run(capsys, "study", "fake_dev", "--quick", "--devices", 3, "--out", tmp_path)
    assert code == 0 and calls[-1] == (True, tmp_path, 3)
    assert str(tmp_path / "a.csv") in out and "finished in" in out
    code, out, _ = _run(capsys, "study", "fake_plain", "--devices", 2, "--out", tmp_path)
    assert code == 0 and calls[-1] == (False, tmp_path)
    assert "ignored" in out and str(tmp_path / "b.png") in out


@pytest.fixture(scope="module")
def bad_files(tmp_path_factory):
    d = tmp_path_factory.mktemp("bad")
    (d / "corrupt.png").write_bytes(b"\x89PNG\r\n\x1a\nnot really a png")
    (d / "notes.txt").write_text("hello")
    write_image(d / "flat.png", np.full((64, 64), 1000, np.uint16))
    return d


USER_ERRORS = [
    ("detect", "{d}/missing.png", "--period", "8"),
    ("detect", "{d}/corrupt.png", "--period", "8"),
    ("detect", "{d}/notes.txt", "--period", "8"),
    ("detect", "{d}/flat.png", "--period", "-1"),
    ("detect", "{d}/flat.png", "--period", "abc"),
    ("detect", "{d}/flat.png", "--period", "nan"),
    ("detect", "{d}/flat.png"),
    ("detect", "{d}/flat.png", "--period", "8", "--n-modules", "34"),
    ("detect", "{d}/flat.png", "--period", "8", "--bits", "8"),
    ("detect", "{d}/flat.png", "--period", "8", "--bits", "40"),
    ("detect", "{d}/flat.png", "--period", "8", "--format", "xml"),
    ("detect", "{d}/flat.png", "--period", "8", "--overlay", "{d}/ov.jpg"),
    ("detect", "{d}/flat.png", "--period", "8", "--out", "{d}/no/such/folder/x.csv"),
    ("detect", "{d}/", "--period", "8", "--out", "{d}"),
    ("render", "--out", "{d}/x.bmp"),
    ("render", "--out", "{d}/x.png", "--bits", "0"),
    ("render", "--out", "{d}/x.png", "--pose", "1", "2"),
    ("render", "--out", "{d}/x.png", "--pose", "1", "2", "3", "--id", "1", "--id", "2",
     "--pose", "4", "5", "6", "--id", "3"),
    ("render", "--out", "{d}/x.png", "--id", "100000"),
    ("render", "--out", "{d}/x.png", "--psf", "0"),
    ("render", "--out", "{d}/x.png", "--shape", "10", "10"),
    ("export", "--period", "8", "--id", "999", "--out", "{d}/c.svg"),
    ("export", "--period", "8", "--out", "{d}/c.txt"),
    ("export", "--period", "0", "--out", "{d}/c.svg"),
    ("export", "--out", "{d}/c.svg"),
    ("study", "no_such_study"),
    ("study", "../etc"),
    ("demo", "--seed", "-1"),
    ("frobnicate",),
]


@pytest.mark.parametrize("argv", USER_ERRORS, ids=lambda a: " ".join(a)[:60])
def test_user_errors_exit_2_with_one_line(capsys, bad_files, argv):
    code, out, err = _run(capsys, *(a.format(d=bad_files) for a in argv))
    assert code == 2
    lines = err.splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith("hpjax: error: ")
    assert "Traceback" not in err and "Traceback" not in out
