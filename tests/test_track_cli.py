"""``hpjax track``: image sequences read back from disk and tracked against the known truth.

Default tests: 384×512 frames holding two ``HPCode(33, 6.0)`` codes (3 px modules, pixel size 1,
σ_PSF = 1 px), 8 frames with sub-pixel motion and rotation, rendered once per module (each code
in a 160×160 crop, pasted into a flat background: the full-frame image up to PSF tails of the
crop border), quantised to 12 bits (background 300 DN, contrast 2000 DN, no noise).

The slow test is the acceptance run: 200 frames of 2054×2456 px, killed halfway and
resumed.
"""

import csv
import math
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path
from types import SimpleNamespace

import jax.numpy as jnp
import numpy as np
import pytest

import hpjax
from hpjax import Camera, HPCode, Pose, cli, render_image
from hpjax import track as track_module
from hpjax.cli import _track_run as track_run
from hpjax.io import write_image, write_stack

SHAPE = (384, 512)  # rows, cols
CROP = 160
PERIOD = 6.0
T = 8
IDS = (1, 2)
BACKGROUND, CONTRAST = 300.0, 2000.0


def _run(capsys, *argv):
    code = cli.main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


def _angle_diff(a, b):
    return np.angle(np.exp(1j * (np.asarray(a, float) - np.asarray(b, float))))


def _rows(path):
    return track_run.read_rows(path)


@pytest.fixture(scope="module")
def scene():
    """(T, rows, cols) 12-bit uint16 frames and the truth, a (T, 2, 3) array of (x, y, θ)."""
    k = np.arange(T)
    truth = np.stack([
        np.stack([140.3 + 0.37 * k, 180.1 - 0.21 * k, 0.15 + 0.002 * k], axis=1),
        np.stack([370.2 + 0.13 * k, 200.0 + 0.29 * k, -0.12 - 0.001 * k], axis=1),
    ], axis=1)
    cam = Camera((CROP, CROP), pixel_size=1.0, psf_sigma=1.0, quadrature=3)
    cover = np.zeros((T, *SHAPE))
    for c, marker_id in enumerate(IDS):
        ox, oy = np.round(truth[0, c, :2]).astype(int) - CROP // 2
        pose = Pose(jnp.asarray(truth[:, c, 0] - ox), jnp.asarray(truth[:, c, 1] - oy),
                    jnp.asarray(truth[:, c, 2]))
        cover[:, oy : oy + CROP, ox : ox + CROP] += np.asarray(
            render_image(HPCode(33, PERIOD, marker_id), pose, cam))
    frames = np.clip(np.round(BACKGROUND + CONTRAST * cover), 0, 4095).astype(np.uint16)
    return frames, truth


@pytest.fixture(scope="module")
def sources(scene, tmp_path_factory):
    """The scene as a folder of 16-bit TIFFs, a folder of 8-bit PNGs and a 5-page TIFF."""
    frames, _ = scene
    d = tmp_path_factory.mktemp("track")
    (d / "tif16").mkdir()
    (d / "png8").mkdir()
    for t, f in enumerate(frames):
        write_image(d / "tif16" / f"frame{t}.tif", f)  # frame2 before frame10: natural order
        write_image(d / "png8" / f"frame{t}.png", np.round(f / 16.0), bits=8)
    write_stack(d / "stack.tif", frames[:5], compression="deflate")
    return d


def _errors(rows, truth):
    """Max |error| of x, y (px), θ (rad), pixel size, and of rel u, v (µm), rel θ."""
    err = {k: 0.0 for k in ("x", "y", "theta", "pixel_size", "rel_u", "rel_v", "rel_theta")}
    for r in rows:
        t = truth[r["frame"], IDS.index(r["id"])]
        err["x"] = max(err["x"], abs(r["x"] - t[0]))
        err["y"] = max(err["y"], abs(r["y"] - t[1]))
        err["theta"] = max(err["theta"], abs(float(_angle_diff(r["theta"], t[2]))))
        err["pixel_size"] = max(err["pixel_size"], abs(r["pixel_size"] - 1.0))
        if r["ref_id"] is not None:
            ref = truth[r["frame"], IDS.index(r["ref_id"])]
            rel = hpjax.relative_pose(SimpleNamespace(pose=Pose(*ref), pixel_size=1.0),
                                      SimpleNamespace(pose=Pose(*t), pixel_size=1.0))
            err["rel_u"] = max(err["rel_u"], abs(r["rel_u"] - float(rel.x)))
            err["rel_v"] = max(err["rel_v"], abs(r["rel_v"] - float(rel.y)))
            err["rel_theta"] = max(err["rel_theta"],
                                   abs(float(_angle_diff(r["rel_theta"], float(rel.theta)))))
    return err


@pytest.fixture(scope="module")
def tiff_run(sources, tmp_path_factory):
    """An uninterrupted run over the 16-bit TIFF folder: (stdout, results bytes, step traces)."""
    out = tmp_path_factory.mktemp("run") / "poses.csv"
    before = track_module._TRACES[0]
    code = cli.main(["track", str(sources / "tif16"), "--period", str(PERIOD), "--bits", "12",
                     "--out", str(out), "--plot", str(out.with_suffix(".png"))])
    assert code == 0
    return out, out.read_bytes(), track_module._TRACES[0] - before


def test_tiff16_round_trip(scene, tiff_run, capsys):
    """12-bit data in 16-bit TIFFs, noise-free: measured ≤ 3.0e-5 px (target 1e-3 px),
    7.1e-7 rad, pixel size 7.6e-6; relative pose ≤ 1.7e-3 µm (the pixel-size error ×
    the 230 px separation) and 7.2e-7 rad."""
    frames, truth = scene
    out, data, traces = tiff_run
    assert traces <= 1  # one compilation of the tracking step (none when already cached)
    rows = _rows(out)
    assert len(rows) == 2 * T
    assert [(r["frame"], r["id"]) for r in rows] == [(t, i) for t in range(T) for i in IDS]
    assert all(r["status"] == "ok" for r in rows)
    assert [r["detected"] for r in rows[:4]] == [1, 1, 0, 0]  # frame 0 by detect, then tracked
    assert rows[2]["file"].endswith("frame1.tif")
    assert all(r["ref_id"] == 1 for r in rows if r["id"] == 2)
    assert all(r["ref_id"] is None and r["rel_u"] is None for r in rows if r["id"] == 1)
    for r in rows:
        assert r["x_phys"] == pytest.approx(r["x"] * r["pixel_size"], rel=1e-15)
    err = _errors(rows, truth)
    assert err["x"] < 1e-4 and err["y"] < 1e-4 and err["theta"] < 3e-6
    assert err["pixel_size"] < 2e-5
    assert err["rel_u"] < 5e-3 and err["rel_v"] < 5e-3 and err["rel_theta"] < 3e-6
    # the plot exists and is a PNG of a reasonable size
    png = out.with_suffix(".png").read_bytes()
    assert png.startswith(b"\x89PNG") and len(png) > 20_000


def test_summary_and_header(sources, tmp_path, capsys):
    out = tmp_path / "p.csv"
    code, text, err = _run(capsys, "track", sources / "stack.tif", "--period", PERIOD, "--out",
                           out, "--reference", 2)
    assert code == 0, err
    assert out.read_text().splitlines()[0] == ",".join(track_run.COLUMNS)
    assert "5 frames, 10 rows; relative poses in the axes of code 2" in text
    assert "frames with problems: none" in text
    table = [line.split() for line in text.splitlines() if line.strip()[:2] in ("1 ", "2 ")]
    assert [t[0] for t in table] == ["1", "2"] and all(t[1] == "5/5" for t in table)
    assert "track: 100%" in err and "5/5" in err  # the progress bar (tqdm)


def test_png8_round_trip(scene, sources, tmp_path, capsys):
    """8-bit PNG (the 12-bit scene / 16, rounded): the quantisation step is 16× coarser.
    Measured ≤ 5.2e-4 px, 1.7e-5 rad, pixel size 1.9e-5, rel pose 4.0e-3 µm and
    2.1e-5 rad; the bounds leave a factor 3 (a centring or sign regression is ≥ 1e-2 px)."""
    frames, truth = scene
    out = tmp_path / "png8.csv"
    code, _, err = _run(capsys, "track", sources / "png8", "--period", PERIOD, "--out", out)
    assert code == 0, err
    rows = _rows(out)
    assert len(rows) == 2 * T and all(r["status"] == "ok" for r in rows)
    e = _errors(rows, truth)
    assert e["x"] < 1.5e-3 and e["y"] < 1.5e-3 and e["theta"] < 5e-5
    assert e["pixel_size"] < 6e-5 and e["rel_u"] < 1.2e-2 and e["rel_v"] < 1.2e-2
    assert e["rel_theta"] < 6e-5


def test_stack_round_trip_csv_and_jsonl(scene, sources, tmp_path, capsys):
    """5-page deflate TIFF: the same accuracy as the TIFF folder (measured ≤ 3.0e-5 px,
    6.7e-7 rad); JSON lines hold the same rows as the CSV."""
    frames, truth = scene
    out = tmp_path / "stack.csv"
    assert _run(capsys, "track", sources / "stack.tif", "--period", PERIOD, "--bits", 12,
                "--out", out)[0] == 0
    rows = _rows(out)
    assert [r["file"] for r in rows[::2]] == [f"{sources / 'stack.tif'}#{k}" for k in range(5)]
    assert len(rows) == 10 and all(r["status"] == "ok" for r in rows)
    e = _errors(rows, truth)
    assert e["x"] < 1e-4 and e["y"] < 1e-4 and e["theta"] < 3e-6
    jl = tmp_path / "stack.jsonl"
    assert _run(capsys, "track", sources / "stack.tif", "--period", PERIOD, "--bits", 12,
                "--out", jl)[0] == 0
    assert track_run.read_rows(jl) == rows


# -- interruption and resume ---------------------------------------------------------------


class _Stop(KeyboardInterrupt):
    pass


def _interrupted(sources, out, stop_after, keep_checkpoint_of=None):
    """Run over the TIFF folder and stop after frame ``stop_after``; with
    ``keep_checkpoint_of=k`` the checkpoint is then put back to its state after frame k (a
    kill between writing rows and replacing the checkpoint)."""
    saved = {}

    def hook(frame):
        if frame == keep_checkpoint_of:
            saved["ck"] = track_run.checkpoint_path(out).read_bytes()
        if frame == stop_after:
            raise _Stop

    job = track_run.TrackingRun([str(sources / "tif16")], PERIOD, out, bits=12)
    with pytest.raises(_Stop):
        job.run(progress=False, on_frame=hook)
    assert job.last_frame == stop_after
    if "ck" in saved:
        track_run.checkpoint_path(out).write_bytes(saved["ck"])


def test_resume_equals_uninterrupted(sources, tiff_run, tmp_path, capsys):
    ref_out, reference, _ = tiff_run
    out = tmp_path / "poses.csv"
    _interrupted(sources, out, stop_after=3)
    partial = out.read_bytes()
    assert reference.startswith(partial) and partial.count(b"\n") == 1 + 2 * 4
    with open(out, "ab") as f:  # a kill in the middle of writing frame 4's rows
        f.write(reference[len(partial) : len(partial) + 70])
    traces = track_module._TRACES[0]
    code, text, err = _run(capsys, "track", sources / "tif16", "--period", PERIOD,
                           "--out", out, "--resume")
    assert code == 0, err
    assert track_module._TRACES[0] == traces  # the restored tracker reuses the compiled step
    assert "resuming" in text and "at frame 4" in text and "partly written frame 4" in text
    assert out.read_bytes() == reference
    # nothing left: resuming again adds no row
    code, text, err = _run(capsys, "track", sources / "tif16", "--period", PERIOD, "--bits",
                           12, "--out", out, "--resume")
    assert code == 0, err
    assert out.read_bytes() == reference


def test_resume_with_stale_checkpoint(sources, tiff_run, tmp_path, capsys):
    """Killed after frame 5's rows were flushed but before its checkpoint: frame 5 is redone."""
    _, reference, _ = tiff_run
    out = tmp_path / "poses.csv"
    _interrupted(sources, out, stop_after=5, keep_checkpoint_of=4)
    assert out.read_bytes().count(b"\n") == 1 + 2 * 6
    assert _run(capsys, "track", sources / "tif16", "--period", PERIOD, "--bits", 12,
                "--out", out, "--resume")[0] == 0
    assert out.read_bytes() == reference


def test_resume_without_checkpoint_redetects(scene, sources, tiff_run, tmp_path, capsys):
    """No checkpoint: the last frame in the file is dropped and re-measured by detection;
    no row is duplicated and the poses stay on the truth."""
    _, truth = scene
    out = tmp_path / "poses.csv"
    _interrupted(sources, out, stop_after=4)
    track_run.checkpoint_path(out).unlink()
    code, text, err = _run(capsys, "track", sources / "tif16", "--period", PERIOD, "--bits",
                           12, "--out", out, "--resume")
    assert code == 0, err
    assert "re-detecting the codes at frame 4" in text
    rows = _rows(out)
    assert [(r["frame"], r["id"]) for r in rows] == [(t, i) for t in range(T) for i in IDS]
    assert [r["detected"] for r in rows if r["frame"] == 4] == [1, 1]
    e = _errors(rows, truth)
    assert e["x"] < 1e-4 and e["y"] < 1e-4


def test_cli_interrupt_exit_130(sources, tmp_path, capsys, monkeypatch):
    real_run = track_run.TrackingRun.run

    def stopping_run(self, progress=True, on_frame=None):
        def hook(frame):
            if frame == 2:
                raise KeyboardInterrupt
        return real_run(self, progress=False, on_frame=hook)

    monkeypatch.setattr(track_run.TrackingRun, "run", stopping_run)
    out = tmp_path / "p.csv"
    code, _, err = _run(capsys, "track", sources / "stack.tif", "--period", PERIOD, "--out", out)
    assert code == 130
    assert err.splitlines() == [f"hpjax: interrupted after frame 2: 6 rows kept in {out}; "
                                "continue with the same command and --resume"]
    assert [r["frame"] for r in _rows(out)] == [0, 0, 1, 1, 2, 2]
    monkeypatch.undo()
    # --resume of a run that does not exist starts one, and says so
    code, text, err = _run(capsys, "track", sources / "stack.tif", "--period", PERIOD, "--out",
                           tmp_path / "new.csv", "--resume")
    assert code == 0, err
    assert "nothing to resume" in text and len(_rows(tmp_path / "new.csv")) == 10


def test_interrupted_first_frame_does_not_block_a_rerun(sources, tiff_run, tmp_path, capsys,
                                                        monkeypatch):
    """Stopped while measuring (compiling) its first frame: the file holds only the header;
    the same command, without --resume or --overwrite, starts again and writes the reference."""
    _, reference, _ = tiff_run
    out = tmp_path / "poses.csv"
    job = track_run.TrackingRun([str(sources / "tif16")], PERIOD, out, bits=12)

    def stop(frame):
        raise KeyboardInterrupt

    monkeypatch.setattr(job, "_measure", stop)
    with pytest.raises(KeyboardInterrupt):
        job.run(progress=False)
    assert out.read_bytes() == (",".join(track_run.COLUMNS) + "\n").encode()
    code, text, err = _run(capsys, "track", sources / "tif16", "--period", PERIOD, "--bits",
                           12, "--out", out)
    assert code == 0, err
    assert "starting again" in text
    assert out.read_bytes() == reference


def test_full_disk_then_resume(sources, tiff_run, tmp_path, capsys, monkeypatch):
    """No space left while writing frame 4: exit 2 with one line, frames 0…3 kept; --resume
    then writes the uninterrupted file byte for byte."""
    import errno

    _, reference, _ = tiff_run
    out = tmp_path / "poses.csv"
    real = track_run._encode

    def full_disk(rows, fmt):
        if rows and rows[0]["frame"] == 4:
            raise OSError(errno.ENOSPC, "No space left on device", str(out))
        return real(rows, fmt)

    monkeypatch.setattr(track_run, "_encode", full_disk)
    code, _, err = _run(capsys, "track", sources / "tif16", "--period", PERIOD, "--bits", 12,
                        "--out", out)
    assert code == 2
    assert [line for line in err.splitlines() if line.startswith("hpjax")] == [
        f"hpjax: error: No space left on device: '{out}'"]
    assert reference.startswith(out.read_bytes()) and out.read_bytes().count(b"\n") == 1 + 8
    monkeypatch.undo()
    code, _, err = _run(capsys, "track", sources / "tif16", "--period", PERIOD, "--bits", 12,
                        "--out", out, "--resume")
    assert code == 0, err
    assert out.read_bytes() == reference


def test_overwrite_onto_an_unwritable_output_keeps_the_checkpoint(sources, tmp_path, capsys,
                                                                   monkeypatch):
    """--overwrite where the results file cannot be opened: exit 2; the old results and the
    old checkpoint are untouched, so --resume still has nothing to redo."""
    out = tmp_path / "s.csv"
    argv = ["track", sources / "stack.tif", "--period", PERIOD, "--out", out]
    assert _run(capsys, *argv)[0] == 0
    ck = track_run.checkpoint_path(out)
    before = out.read_bytes(), ck.read_bytes()
    real_open = open

    def no_write(path, mode="r", *args, **kwargs):
        if Path(path) == out and any(c in mode for c in "wa+"):
            raise PermissionError(13, "Permission denied", str(path))
        return real_open(path, mode, *args, **kwargs)

    monkeypatch.setattr(track_run, "open", no_write, raising=False)
    code, _, err = _run(capsys, *argv, "--overwrite")
    assert code == 2 and f"Permission denied: '{out}'" in err
    assert (out.read_bytes(), ck.read_bytes()) == before
    monkeypatch.undo()
    code, text, err = _run(capsys, *argv, "--resume")
    assert code == 0 and "nothing to track: all 5 frames" in text


SAFETY = [  # outputs onto inputs: refused whatever --overwrite says; the frame is unchanged
    ("{s}/tif16", "--out", "{s}/tif16/frame3.tif", "--overwrite"),
    ("{s}/tif16", "--out", "{s}/tif16/frame3.tif", "--resume"),
    ("{s}/tif16", "--plot", "{s}/tif16/frame2.tif", "--overwrite", "--out", "{t}/p.csv"),
    ("{s}/tif16/frame*.tif", "--out", "{s}/tif16/frame0.tif", "--overwrite"),
    ("{s}/stack.tif", "--out", "{s}/stack.tif", "--overwrite"),
    ("{s}/stack.tif", "--out", "{t}/p.csv", "--plot", "{t}/p.csv"),
    ("{s}/stack.tif", "--out", "{t}/big.csv", "--period", "1e308"),
    ("{s}/stack.tif", "--out", "{t}/neg.csv", "--snapshot", "-64"),
]


@pytest.mark.parametrize("argv", SAFETY, ids=lambda a: " ".join(a)[:60])
def test_outputs_never_replace_inputs(capsys, sources, tmp_path, argv):
    files = sorted(p for p in sources.rglob("*") if p.is_file())
    before = [p.read_bytes() for p in files]
    args = [a.format(s=sources, t=tmp_path) for a in argv]
    if "--period" not in args:
        args += ["--period", str(PERIOD)]
    code, out, err = _run(capsys, "track", *args)
    assert code == 2, (out, err)
    lines = [line for line in err.splitlines() if line.strip() and not line.startswith("track:")]
    assert len(lines) == 1 and lines[0].startswith("hpjax: error: "), err
    assert [p.read_bytes() for p in files] == before
    assert not list(tmp_path.iterdir())


# -- bad frames and user errors ------------------------------------------------------------


def test_bad_frames_get_a_status_row(scene, sources, tmp_path, capsys):
    """A corrupt file and a frame of the wrong size in the middle: one status row each; the
    frames after them are tracked (motion over the gap 1.1 px < the 2.1 px jump limit)."""
    frames, truth = scene
    d = tmp_path / "frames"
    d.mkdir()
    for t in (0, 1, 2, 5):
        shutil.copy(sources / "tif16" / f"frame{t}.tif", d / f"frame{t}.tif")
    (d / "frame3.tif").write_bytes(b"II*\x00" + b"\x00" * 40)
    write_image(d / "frame4.tif", frames[4][:200])
    out = tmp_path / "bad.csv"
    code, text, err = _run(capsys, "track", d, "--period", PERIOD, "--bits", 12, "--out", out)
    assert code == 1, err  # some frames failed; the others are measured
    assert "2 of 6 frame(s) with a problem status" in err
    rows = _rows(out)
    assert [r["frame"] for r in rows] == [0, 0, 1, 1, 2, 2, 3, 4, 5, 5]
    bad = {r["frame"]: r for r in rows if r["status"] != "ok"}
    assert bad[3]["status"] == "unreadable" and "frame3.tif" in bad[3]["note"]
    assert bad[4]["status"] == "bad-frame" and "(200, 512)" in bad[4]["note"]
    assert bad[3]["x"] is None and bad[3]["id"] is None
    good = [r for r in rows if r["status"] == "ok"]
    e = _errors(good, truth)
    assert e["x"] < 1e-4 and e["y"] < 1e-4
    assert "frames with problems: 2: 3 (unreadable), 4 (bad-frame)" in text


def test_first_frames_without_code(scene, sources, tmp_path, capsys):
    """Frames before the first code get 'no-code' rows; the tracker starts at the first code."""
    frames, truth = scene
    d = tmp_path / "late"
    d.mkdir()
    write_image(d / "a0.tif", np.full(SHAPE, 300, np.uint16))
    shutil.copy(sources / "tif16" / "frame1.tif", d / "a1.tif")
    shutil.copy(sources / "tif16" / "frame2.tif", d / "a2.tif")
    out = tmp_path / "late.csv"
    assert _run(capsys, "track", d, "--period", PERIOD, "--out", out)[0] == 1
    rows = _rows(out)
    assert [(r["frame"], r["status"]) for r in rows] == [
        (0, "no-code"), (1, "ok"), (1, "ok"), (2, "ok"), (2, "ok")]
    assert _errors(rows[1:], truth)["x"] < 1e-4


@pytest.fixture(scope="module")
def bad_inputs(sources, tmp_path_factory):
    d = tmp_path_factory.mktemp("bad")
    (d / "empty").mkdir()
    (d / "flat").mkdir()
    for k in range(2):
        write_image(d / "flat" / f"f{k}.png", np.full((64, 64), 1000, np.uint16))
    (d / "notes.txt").write_text("hello")
    (d / "exists.csv").write_text("frame\n")
    (d / "junk.csv").write_text("not a tracking file\n")
    return d


TRACK_ERRORS = [
    ("{d}/missing", "--period", "6"),
    ("{d}/empty", "--period", "6"),
    ("{d}/notes.txt", "--period", "6"),
    ("{s}/stack.tif", "--period", "-6"),
    ("{s}/stack.tif", "--period", "nan"),
    ("{s}/stack.tif",),
    ("{s}/stack.tif", "--period", "6", "--out", "{d}/exists.csv"),
    ("{s}/stack.tif", "--period", "6", "--out", "{d}/exists.csv", "--resume", "--overwrite"),
    ("{s}/stack.tif", "--period", "6", "--out", "{d}/junk.csv", "--resume"),
    ("{s}/stack.tif", "--period", "6", "--out", "{d}/no/such/p.csv"),
    ("{s}/stack.tif", "--period", "6", "--out", "{d}/p1.csv", "--plot", "{d}/p.jpg"),
    ("{s}/stack.tif", "--period", "6", "--out", "{d}/p2.csv", "--bits", "8"),
    ("{s}/stack.tif", "--period", "6", "--out", "{d}/p3.csv", "--reference", "7"),
]


@pytest.mark.parametrize("argv", TRACK_ERRORS, ids=lambda a: " ".join(a)[:60])
def test_user_errors_exit_2_with_one_line(capsys, sources, bad_inputs, argv):
    code, out, err = _run(capsys, "track",
                          *(a.format(d=bad_inputs, s=sources) for a in argv))
    assert code == 2, (out, err)
    lines = err.splitlines()
    lines = [line for line in lines if line.strip() and not line.startswith("track:")]
    assert len(lines) == 1, err
    assert lines[0].startswith("hpjax: error: ")
    assert "Traceback" not in err and "Traceback" not in out


def test_user_error_messages(capsys, sources, bad_inputs, tmp_path):
    d = bad_inputs
    _, _, err = _run(capsys, "track", sources / "stack.tif", "--period", 6, "--out",
                     d / "exists.csv")
    assert "exists: add --resume" in err
    code, _, err = _run(capsys, "track", d / "flat", "--period", 6, "--out", tmp_path / "f.csv")
    assert code == 1 and "no HP code found in any of the 2 frame(s)" in err
    assert [r["status"] for r in _rows(tmp_path / "f.csv")] == ["no-code", "no-code"]
    _, _, err = _run(capsys, "track", sources / "stack.tif", "--period", 6, "--out",
                     tmp_path / "r.csv", "--reference", 7)
    assert "reference ID 7 is not among the codes found in frame 0" in err and "IDs 1, 2" in err
    # resuming with another period is refused; the rows are left alone
    out = tmp_path / "s.csv"
    assert _run(capsys, "track", sources / "stack.tif", "--period", 6, "--out", out)[0] == 0
    before = out.read_bytes()
    code, _, err = _run(capsys, "track", sources / "stack.tif", "--period", 7, "--out", out,
                        "--resume")
    assert code == 2 and "started with period 6.0, not 7.0" in err
    code, _, err = _run(capsys, "track", sources / "tif16", "--period", 6, "--out", out,
                        "--resume")
    assert code == 2 and "started with sources" in err
    assert out.read_bytes() == before


def test_help(capsys):
    code, out, err = _run(capsys, "track", "--help")
    assert code == 0 and err == ""
    for word in ("hpjax track frames/", "--resume", "--reference", "--plot", "rel_u", "status"):
        assert word in out


# -- the acceptance run (slow) ---------------------------------------------------------------

BIG = (2054, 2456)  # rows, cols
BIG_PERIOD = 10.0  # px at pixel size 1: 5 px modules, 256 px snapshots
BIG_CROP = 256
BIG_T = 200
BIG_PHASES = 4  # sub-pixel renders per code


def _big_sequence(folder):
    """200 deflate TIFFs (12-bit in uint16) of two moving codes; returns the truth (T, 2, 3).

    Each code is rendered at 4 sub-pixel offsets and angles (one batched render), visited
    0, 1, 2, 3, 2, 1, … (0.25 px steps), and pasted at a whole-pixel random walk (±2 px per
    step): at most 3.2 px per frame, below the 3.5 px jump limit (no re-detection needed).
    """
    rng = np.random.default_rng(7)
    cam = Camera((BIG_CROP, BIG_CROP), pixel_size=1.0, psf_sigma=1.0)
    starts = [(700.0, 800.0, 0.1), (1650.0, 1200.0, -0.25)]
    frac = np.array([[0.1, 0.2], [0.35, 0.45], [0.6, 0.7], [0.85, 0.95]])
    crops = []
    for c, marker_id in enumerate((17, 300)):
        th = starts[c][2] + 1e-3 * np.arange(BIG_PHASES)
        pose = Pose(jnp.asarray(BIG_CROP / 2 + frac[:, 0]), jnp.asarray(BIG_CROP / 2 + frac[:, 1]),
                    jnp.asarray(th))
        crops.append(np.asarray(render_image(HPCode(33, BIG_PERIOD, marker_id), pose, cam)))
    steps = rng.integers(-2, 3, size=(BIG_T, 2, 2))
    steps[0] = 0
    shifts = np.cumsum(steps, axis=0)
    truth = np.empty((BIG_T, 2, 3))
    for t in range(BIG_T):
        cover = np.zeros(BIG)
        p = (0, 1, 2, 3, 2, 1)[t % 6]
        for c in range(2):
            ox = int(starts[c][0]) - BIG_CROP // 2 + shifts[t, c, 0]
            oy = int(starts[c][1]) - BIG_CROP // 2 + shifts[t, c, 1]
            cover[oy : oy + BIG_CROP, ox : ox + BIG_CROP] += crops[c][p]
            truth[t, c] = (ox + BIG_CROP / 2 + frac[p, 0], oy + BIG_CROP / 2 + frac[p, 1],
                           starts[c][2] + 1e-3 * p)
        frame = np.clip(np.round(BACKGROUND + CONTRAST * cover), 0, 4095).astype(np.uint16)
        write_stack(folder / f"frame{t:03d}.tif", [frame], compression="deflate")
    return truth


@pytest.mark.slow
def test_acceptance_200_frames_kill_and_resume(tmp_path, capsys):
    """200 frames of 2054×2456 px, two moving codes → 400 rows, plot, summary; a
    run killed (SIGKILL) halfway and resumed writes the same final CSV byte for byte."""
    folder = tmp_path / "frames"
    folder.mkdir()
    t0 = time.perf_counter()
    truth = _big_sequence(folder)
    t_build = time.perf_counter() - t0

    full = tmp_path / "full.csv"
    t0 = time.perf_counter()
    code, text, err = _run(capsys, "track", folder, "--period", BIG_PERIOD, "--bits", 12,
                           "--out", full, "--plot", tmp_path / "full.png")
    t_full = time.perf_counter() - t0
    assert code == 0, err
    rows = _rows(full)
    assert len(rows) == 2 * BIG_T and all(r["status"] == "ok" for r in rows)
    assert sum(r["detected"] for r in rows) == 2  # frame 0 only: nothing was lost
    ids = (17, 300)
    dx = max(abs(r["x"] - truth[r["frame"], ids.index(r["id"]), 0]) for r in rows)
    dy = max(abs(r["y"] - truth[r["frame"], ids.index(r["id"]), 1]) for r in rows)
    assert dx < 1e-3 and dy < 1e-3
    assert "200 frames, 400 rows" in text and "frames with problems: none" in text
    assert (tmp_path / "full.png").stat().st_size > 20_000

    # a subprocess run killed once half the frames are written, then --resume in-process
    out = tmp_path / "killed.csv"
    argv = [sys.executable, "-m", "hpjax", "track", str(folder), "--period", str(BIG_PERIOD),
            "--bits", "12", "--out", str(out)]
    proc = subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.time() + 900
        while time.time() < deadline and proc.poll() is None:
            if out.exists() and out.read_bytes().count(b"\n") >= 1 + BIG_T:
                break
            time.sleep(0.05)
        assert proc.poll() is None, "the run finished before it could be killed"
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    n_killed = out.read_bytes().count(b"\n") - 1
    assert BIG_T <= n_killed < 2 * BIG_T
    t0 = time.perf_counter()
    code, text, err = _run(capsys, "track", folder, "--period", BIG_PERIOD, "--bits", 12,
                           "--out", out, "--resume")
    t_resume = time.perf_counter() - t0
    assert code == 0, err
    assert out.read_bytes() == full.read_bytes()
    with open(out, newline="") as f:
        assert sum(1 for _ in csv.reader(f)) == 1 + 2 * BIG_T
    print(f"\nacceptance: built 200 frames in {t_build:.1f} s; uninterrupted run {t_full:.1f} s "
          f"({BIG_T / t_full:.2f} frames/s incl. compilation); killed after {n_killed} rows; "
          f"resume {t_resume:.1f} s; max error {max(dx, dy):.2e} px")
    assert math.isfinite(t_full)
