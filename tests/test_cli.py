"""The ``hpjax`` command, run in-process through ``hpjax.cli.main`` (and once as a subprocess).

The scenes share one compiled detector: N = 33 codes with a 6 px period (snapshot 256), two
per image, float64, as in the hidden ``hpjax demo --size small``.
"""

import csv
import json
import os
import subprocess
import sys
from pathlib import Path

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
    """The registry's studies with their measured quick run time, in --list and --help."""
    import hpjax_studies

    studies = hpjax_studies.available()
    for argv in (["study", "--list"], ["study"], ["study", "--help"]):
        code, out, err = _run(capsys, *argv)
        assert code == 0 and err == ""
        for name, info in studies.items():
            line = next(line for line in out.splitlines() if line.split()[:1] == [name])
            assert f"{info.quick_seconds:.0f} s" in line and info.summary[:30] in line


def test_study_runs_through_the_registry(capsys, tmp_path, monkeypatch):
    """hpjax study NAME → hpjax_studies.run(NAME, quick=, out=, devices=); its paths printed;
    an existing NAME.csv needs --overwrite."""
    import hpjax_studies

    calls = []

    def fake_run(name, *, quick=False, out=".", devices=None):
        calls.append((name, quick, out, devices))
        return [out / f"{name}.csv", out / f"{name}.png"]

    monkeypatch.setattr(hpjax_studies, "run", fake_run)
    code, out, _ = _run(capsys, "study", "sizing", "--quick", "--devices", 3, "--out", tmp_path)
    assert code == 0 and calls[-1] == ("sizing", True, tmp_path, 3)
    assert str(tmp_path / "sizing.png") in out and "finished in" in out
    code, out, _ = _run(capsys, "study", "noise", "--out", tmp_path / "new")
    assert code == 0 and calls[-1] == ("noise", False, tmp_path / "new", None)
    (tmp_path / "noise.csv").write_text("old")
    code, _, err = _run(capsys, "study", "noise", "--out", tmp_path)
    assert code == 2 and "--overwrite" in err and len(calls) == 2
    assert _run(capsys, "study", "noise", "--out", tmp_path, "--overwrite")[0] == 0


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


# -- data safety and batch policy: the fault cases, one row each --------------------------------


def _detect_fixture(scene, tmp_path):
    """tmp_path/a.png (the scene), tmp_path/frames/ (scene, an empty file, scene), results.csv."""
    a = tmp_path / "a.png"
    a.write_bytes(scene.read_bytes())
    frames = tmp_path / "frames"
    frames.mkdir()
    (frames / "f1.png").write_bytes(scene.read_bytes())
    (frames / "f2.png").write_bytes(b"")
    (frames / "f3.png").write_bytes(scene.read_bytes())
    (tmp_path / "results.csv").write_text("old results\n")
    (tmp_path / "old.png").write_bytes(b"old picture")
    (tmp_path / "old.svg").write_text("<svg/>")
    return a


# argv (with {t} the test folder), expected exit status, files that must be left unchanged
REFUSED = [
    (("detect", "{t}/a.png", "--period", "6", "--out", "{t}/a.png"), ["a.png"]),
    (("detect", "{t}/a.png", "--period", "6", "--overlay", "{t}/a.png"), ["a.png"]),
    (("detect", "{t}/a.png", "--period", "6", "--overlay", "{t}/a.png", "--overwrite"),
     ["a.png"]),
    (("detect", "{t}/frames", "--period", "6", "--out", "{t}/frames/f3.png", "--overwrite"),
     ["frames/f3.png"]),
    (("detect", "{t}/frames/*.png", "--period", "6", "--format", "csv", "--out",
      "{t}/frames/f1.png"), ["frames/f1.png"]),
    (("detect", "{t}/a.png", "--period", "6", "--out", "{t}/results.csv"), ["results.csv"]),
    (("detect", "{t}/a.png", "--period", "6", "--overlay", "{t}/old.png"), ["old.png"]),
    (("detect", "{t}/a.png", "--period", "6", "--out", "{t}/x.csv", "--overlay", "{t}/x.csv"),
     []),
    (("render", "--out", "{t}/old.png", "--shape", "64", "64"), ["old.png"]),
    (("render", "--out", "{t}/frames/f{{frame}}.png", "--shape", "64", "64", "--frames", "3"),
     ["frames/f1.png"]),
    (("export", "--period", "8", "--out", "{t}/old.svg"), ["old.svg"]),
    (("export", "--period", "8", "--out", "{t}/old.png"), ["old.png"]),
    (("render", "--out", "{t}/big.png", "--shape", "60000", "60000"), []),
    (("render", "--out", "{t}/r.png", "--pixel-size", "1e308"), []),
    (("detect", "{t}/a.png", "--period", "1e308"), []),
    (("detect", "{t}/a.png", "--period", "inf"), []),
    (("render", "--out", "{t}/r.png", "--background", "1e300"), []),
    (("render", "--out", "{t}/r.png", "--frames", "0"), []),
    (("render", "--out", "{t}/r.png", "--frames", "2", "--step", "1", "0", "0", "--step", "1",
      "0", "0"), []),
]


@pytest.mark.parametrize("argv, unchanged", REFUSED, ids=lambda a: " ".join(a)[:70]
                         if isinstance(a, tuple) else None)
def test_refused_outputs_and_numbers(capsys, scene, tmp_path, argv, unchanged):
    """Exit 2 with one line and nothing written: an output onto an input (whatever
    --overwrite says), onto an existing file without --overwrite, twice the same output,
    absurd numbers (a memory estimate before allocating, ranges instead of 300-digit output)."""
    _detect_fixture(scene, tmp_path)
    before = {name: (tmp_path / name).read_bytes() for name in unchanged}
    listing = sorted(p.name for p in tmp_path.rglob("*"))
    code, out, err = _run(capsys, *(a.format(t=tmp_path) for a in argv))
    assert code == 2, (out, err)
    lines = err.splitlines()
    assert len(lines) == 1 and lines[0].startswith("hpjax: error: "), err
    assert len(lines[0]) < 400
    assert {name: (tmp_path / name).read_bytes() for name in unchanged} == before
    assert sorted(p.name for p in tmp_path.rglob("*")) == listing  # nothing new either


def test_demo_refuses_to_replace_its_image(capsys, tmp_path):
    (tmp_path / "hpjax_demo.png").write_bytes(b"mine")
    code, _, err = _run(capsys, "demo", "--size", "small", "--out", tmp_path)
    assert code == 2 and "--overwrite" in err
    assert (tmp_path / "hpjax_demo.png").read_bytes() == b"mine"


@pytest.mark.parametrize("fmt", ["table", "csv", "json", "jsonl"])
def test_batch_with_an_unreadable_image(capsys, scene, tmp_path, fmt):
    """good, empty, good (a folder, a list of files): both good images measured, a status row
    for the empty one in every format, exit 1 at the end; --overwrite replaces the old table."""
    from hpjax.io import read_table

    _detect_fixture(scene, tmp_path)
    frames = tmp_path / "frames"
    for sources in ([frames], [frames / "f1.png", frames / "f2.png", frames / "f3.png"]):
        out = tmp_path / f"results.{'txt' if fmt == 'table' else fmt}"
        code, text, err = _run(capsys, "detect", *sources, "--period", 6.0, "--format", fmt,
                               "--out", out, "--overwrite")
        assert code == 1, err
        assert "unreadable: " in err and "f2.png" in err and "1 of 3 image(s)" in err
        data = out.read_text()
        if fmt == "table":
            lines = data.splitlines()
            assert sum(" ok " in line for line in lines) == 4
            assert [line.split()[2] for line in lines if "f2.png" in line] == ["unreadable"]
            continue
        rows = json.loads(data) if fmt == "json" else read_table(out, fmt)
        assert [(Path(r["file"]).name, r["status"]) for r in rows] == [
            ("f1.png", "ok"), ("f1.png", "ok"), ("f2.png", "unreadable"), ("f3.png", "ok"),
            ("f3.png", "ok")]
        bad = rows[2]
        assert "empty file" in bad["note"] and bad["x"] is None and bad["id"] is None
        for r in rows[:2] + rows[3:]:
            # integer columns are integers in every format
            assert type(r["id"]) is int and type(r["n_modules"]) is int
            assert type(r["snapshot"]) is int and r["snapshot"] in (128, 160)
            assert abs(r["x"] - POSES[IDS.index(r["id"])][0]) < 1e-3


def test_csv_integer_cells(capsys, scene, tmp_path):
    out = tmp_path / "p.csv"
    assert _run(capsys, "detect", scene, "--period", 6.0, "--out", out)[0] == 0
    with open(out, newline="") as f:
        rows = list(csv.DictReader(f))
    assert {r["snapshot"] for r in rows} <= {"128", "160"}
    assert {r["n_modules"] for r in rows} == {"33"}
    assert {r["id"] for r in rows} == {str(i) for i in IDS}


def test_overlay_of_an_image_without_code(capsys, scene, bad_files, tmp_path):
    """--overlay with a code-free image among good ones: every overlay is written, the
    results too, a 'no-code' row, exit 1 (not a usage error)."""
    ov = tmp_path / "ov.png"
    code, out, err = _run(capsys, "detect", scene, bad_files / "flat.png", "--period", 6.0,
                          "--overlay", ov, "--format", "json")
    assert code == 1, err
    rows = json.loads(out)
    assert [r["status"] for r in rows] == ["ok", "ok", "no-code"]
    assert "no HP code measured with period 6" in rows[2]["note"]
    drawn = sorted(tmp_path.glob("ov_*.png"))
    assert len(drawn) == 2
    # full resolution: one overlay pixel per image pixel
    assert read_image(drawn[0], gray=False).shape[:2] == (256, 320)
    assert read_image(drawn[1], gray=False).shape[:2] == (64, 64)
    code, _, err = _run(capsys, "detect", bad_files / "flat.png", "--period", 6.0,
                        "--overlay", tmp_path / "one.png")
    assert code == 1 and (tmp_path / "one.png").exists()
    assert "Traceback" not in err


def test_detect_holds_one_frame_at_a_time(capsys, scene, tmp_path, monkeypatch):
    """A folder is decoded frame by frame: when a frame is measured, the earlier frames'
    images are gone (weak references dead)."""
    import gc
    import weakref

    import hpjax

    folder = tmp_path / "many"
    folder.mkdir()
    for k in range(4):
        write_image(folder / f"f{k}.png", np.full((40, 50), 100 + k, np.uint16))
    seen = []

    def fake_detect(image, *, period, **kwargs):
        gc.collect()
        assert all(ref() is None for ref in seen), "an earlier frame is still in memory"
        seen.append(weakref.ref(image))
        return []

    monkeypatch.setattr(hpjax, "detect", fake_detect)
    code, _, _ = _run(capsys, "detect", folder, "--period", 6.0, "--format", "csv")
    assert code == 1 and len(seen) == 4


def test_negative_numbers_and_frames(capsys, tmp_path):
    """--background -1e6 and --pose … -1e-3 are values, not options; --frames renders a
    sequence in one process, frame k at pose + k·step with seed + k, equal to single renders."""
    code, out, err = _run(capsys, "render", "--out", tmp_path / "n.tif", "--shape", 64, 64,
                          "--pose", 31.5, 31.5, "-1e-3", "--background", "-1e6", "--bits", 0,
                          "--period", 2, "--format", "json")
    assert code == 0, err
    info = json.loads(out)
    assert info["codes"][0]["theta"] == -1e-3 and info["camera"]["background"] == -1e6
    image = read_image(tmp_path / "n.tif")
    assert image.min() == pytest.approx(-1e6)  # the substrate; the dots blurred (1 px modules)
    assert -1e6 + 1000 < image.max() <= -1e6 + 2000
    code, out, err = _run(capsys, "render", "--out", tmp_path / "s{frame}.tif", "--shape", 64,
                          64, "--frames", 3, "--pose", 31.5, 31.5, 0.1, "--step", 0.25, -0.5,
                          "-1e-2", "--period", 2, "--read-noise", 3, "--seed", 5, "--format",
                          "json")
    assert code == 0, err
    infos = json.loads(out)
    assert [i["file"] for i in infos] == [str(tmp_path / f"s{k}.tif") for k in range(3)]
    assert [i["noise"]["seed"] for i in infos] == [5, 6, 7]
    x, y, th = infos[2]["codes"][0]["x"], infos[2]["codes"][0]["y"], infos[2]["codes"][0]["theta"]
    assert (x, y, th) == pytest.approx((32.0, 30.5, 0.08), abs=1e-12)
    code, _, err = _run(capsys, "render", "--out", tmp_path / "single.tif", "--shape", 64, 64,
                        "--pose", x, y, th, "--period", 2, "--read-noise", 3, "--seed", 7)
    assert code == 0, err
    np.testing.assert_array_equal(read_image(tmp_path / "s2.tif"),
                                  read_image(tmp_path / "single.tif"))
    assert not np.array_equal(read_image(tmp_path / "s1.tif"), read_image(tmp_path / "s2.tif"))


_CACHE_CHECKS = """
import os, sys
from pathlib import Path
import jax
import hpjax
from hpjax._cache import compilation_cache_dir
tmp = Path(sys.argv[1])
os.environ.pop("HPJAX_CACHE_DIR", None)
os.environ["XDG_CACHE_HOME"] = str(tmp / "xdg")
assert compilation_cache_dir() == tmp / "xdg" / "hpjax"
for off in ("off", "0", ""):
    os.environ["HPJAX_CACHE_DIR"] = off
    assert compilation_cache_dir() is None
assert hpjax.enable_compilation_cache() is None  # disabled: nothing set
assert jax.config.jax_compilation_cache_dir is None
os.environ["HPJAX_CACHE_DIR"] = str(tmp / "c")
assert hpjax.enable_compilation_cache() == tmp / "c"
assert (tmp / "c").is_dir()
assert jax.config.jax_compilation_cache_dir == str(tmp / "c")
assert jax.config.jax_persistent_cache_min_compile_time_secs == 0.0
os.environ["HPJAX_CACHE_DIR"] = str(tmp / "other")
assert hpjax.enable_compilation_cache() == tmp / "c"  # already set: kept
assert hpjax.enable_compilation_cache(tmp / "given") == tmp / "given"
print("checked")
"""


def test_compilation_cache_folder(tmp_path):
    """HPJAX_CACHE_DIR moves or disables the cache; XDG_CACHE_HOME/hpjax by default; a folder
    the user set for JAX is kept. In a fresh process: JAX sets its cache up once per process."""
    env = {k: v for k, v in os.environ.items() if k != "JAX_COMPILATION_CACHE_DIR"}
    done = subprocess.run([sys.executable, "-c", _CACHE_CHECKS, str(tmp_path)], env=env,
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 0 and done.stdout.strip() == "checked", done.stderr


def test_compile_notice():
    """One stderr line for a compilation that lasts longer than the delay, none for a quick
    one."""
    import io
    import time

    from hpjax.cli._notice import CompileNotice

    stream = io.StringIO()
    notice = CompileNotice(delay=0.05, stream=stream)
    event = "/jax/core/compile/backend_compile_duration"
    notice._start(event, 0.0, fun_name="jit(quick)")
    notice._stop(event, 0.01, fun_name="jit(quick)")
    notice._start(event, 0.0, fun_name="jit(slow)")
    time.sleep(0.3)
    notice._stop(event, 0.3, fun_name="jit(slow)")
    notice._start("/jax/other", 0.0, fun_name="jit(other)")
    time.sleep(0.2)
    lines = stream.getvalue().splitlines()
    assert len(lines) == 1 and notice.shown == 1
    assert lines[0].startswith("hpjax: compiling jit(slow) (first call for this size")
    notice.install().remove()  # registers with and leaves jax.monitoring
