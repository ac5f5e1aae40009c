"""Image reading/writing and result files (hpjax.io)."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import numpy as np
import pytest

from hpjax.io import (
    Frame,
    ImageReadError,
    count_frames,
    full_scale,
    iter_frames,
    read_image,
    read_stack,
    write_csv,
    write_image,
    write_json,
    write_stack,
)


def _img12(shape=(48, 64), seed=0):
    return np.random.default_rng(seed).integers(0, 4096, shape, dtype=np.uint16)


def _assert_one_line(err, name):
    msg = str(err.value)
    assert "\n" not in msg and name in msg, msg


# -- TIFF -----------------------------------------------------------------------------------


@pytest.mark.parametrize("compression", [None, "deflate", "lzw"])
def test_tiff_12bit_round_trip(tmp_path, compression):
    import tifffile

    a = _img12()
    a[0, 0] = 4095
    path = write_image(tmp_path / "a.tif", a, bits=12, compression=compression)
    with tifffile.TiffFile(path) as tif:
        codes = {None: 1, "deflate": 8, "lzw": 5}
        assert int(tif.pages[0].compression) == codes[compression]
    b = read_image(path, bits=12)
    assert b.dtype == np.uint16
    np.testing.assert_array_equal(b, a)
    assert full_scale(b, bits=12) == 4095.0


def test_tiff_lzw_stack_and_float(tmp_path):
    stack = [_img12(seed=k) for k in range(3)]
    path = write_stack(tmp_path / "lzw.tif", stack, compression="lzw")
    np.testing.assert_array_equal(read_stack(path), np.stack(stack))
    assert count_frames(path) == 3
    assert [fr.file for fr in iter_frames(path)] == [f"{path}#{k}" for k in range(3)]
    f = np.random.default_rng(1).random((20, 30)).astype(np.float32)
    for comp in (None, "deflate", "lzw"):
        back = read_image(write_image(tmp_path / f"f_{comp}.tiff", f, compression=comp))
        assert back.dtype == np.float32
        np.testing.assert_array_equal(back, f)
    f64 = f.astype(np.float64)
    back = read_image(write_image(tmp_path / "f64.tif", f64, compression="deflate"))
    assert back.dtype == np.float64
    np.testing.assert_array_equal(back, f64)


def test_tiff_8bit_and_rounding(tmp_path):
    a = np.array([[-3.0, 0.4, 0.6], [254.6, 300.0, 12.5]])
    back = read_image(write_image(tmp_path / "r.tif", a, bits=8))
    assert back.dtype == np.uint8
    np.testing.assert_array_equal(back, [[0, 0, 1], [255, 255, 12]])
    back = read_image(write_image(tmp_path / "r12.tif", a * 100, bits=12))
    assert back.dtype == np.uint16 and back.max() == 4095


def test_stack_iter_frames(tmp_path):
    pages = [np.full((16, 20), 100 * k, np.uint16) for k in range(5)]
    path = write_stack(tmp_path / "stack.tif", pages, compression="deflate")
    assert count_frames(path) == 5
    frames = list(iter_frames(path))
    assert len(frames) == 5
    assert all(isinstance(fr, Frame) for fr in frames)
    assert [fr.index for fr in frames] == list(range(5))
    assert [fr.file for fr in frames] == [f"{path}#{k}" for k in range(5)]
    for k, fr in enumerate(frames):
        assert fr.image.dtype == np.uint16
        np.testing.assert_array_equal(fr.image, pages[k])
    np.testing.assert_array_equal(read_image(path), pages[0])  # first page
    assert read_stack(path).shape == (5, 16, 20)


# -- PNG ------------------------------------------------------------------------------------


def test_png_8_and_16_bit(tmp_path):
    a = np.random.default_rng(2).integers(0, 256, (30, 40), dtype=np.uint8)
    b = read_image(write_image(tmp_path / "a.png", a))
    assert b.dtype == np.uint8 and full_scale(b) == 255.0
    np.testing.assert_array_equal(b, a)
    import jax.numpy as jnp

    c = _img12()
    d = read_image(write_image(tmp_path / "c.png", jnp.asarray(c), bits=12), bits=12)
    assert d.dtype == np.uint16
    np.testing.assert_array_equal(d, c)


def test_rgb_png_to_gray(tmp_path):
    rng = np.random.default_rng(3)
    rgb = rng.integers(0, 256, (10, 12, 3), dtype=np.uint8)
    path = write_image(tmp_path / "rgb.png", rgb)
    gray = read_image(path)
    assert gray.dtype == np.float64 and gray.shape == (10, 12)
    expected = rgb.astype(float) @ np.array([0.2126, 0.7152, 0.0722])
    np.testing.assert_allclose(gray, expected)
    assert read_image(path, gray=False).shape == (10, 12, 3)
    rgba = np.concatenate([rgb, np.full((10, 12, 1), 7, np.uint8)], axis=-1)
    gray_a = read_image(write_image(tmp_path / "rgba.png", rgba))
    np.testing.assert_allclose(gray_a, expected)  # alpha dropped


def test_jpeg_read(tmp_path):
    from PIL import Image

    a = np.tile(np.linspace(0, 255, 32).astype(np.uint8), (24, 1))
    Image.fromarray(a).save(tmp_path / "a.JPG", quality=95)
    b = read_image(tmp_path / "a.JPG")
    assert b.dtype == np.uint8 and b.shape == a.shape
    assert np.abs(b.astype(int) - a).max() < 8


# -- folders, patterns ----------------------------------------------------------------------


def test_folder_natural_sort(tmp_path):
    for k in (10, 2, 1):
        write_image(tmp_path / f"frame{k}.png", np.full((8, 8), k, np.uint8))
    write_image(tmp_path / "frame3.TIFF", np.full((8, 8), 3, np.uint8))  # upper-case extension
    (tmp_path / "notes.txt").write_text("not an image")
    (tmp_path / "sub.png").mkdir()  # a folder, ignored
    frames = list(iter_frames(tmp_path))
    assert [int(fr.image[0, 0]) for fr in frames] == [1, 2, 3, 10]
    assert [Path(fr.file).name for fr in frames] == [
        "frame1.png",
        "frame2.png",
        "frame3.TIFF",
        "frame10.png",
    ]
    assert count_frames(tmp_path) == 4
    pattern = str(tmp_path / "frame*.png")
    assert [int(fr.image[0, 0]) for fr in iter_frames(pattern)] == [1, 2, 10]
    assert read_stack(pattern).shape == (3, 8, 8)


# -- errors ---------------------------------------------------------------------------------


def test_bits_violation(tmp_path):
    a = _img12()
    a[5, 7] = 4100
    path = write_image(tmp_path / "hot.tif", a)
    with pytest.raises(ValueError, match="4100") as err:
        read_image(path, bits=12)
    assert isinstance(err.value, ImageReadError)
    _assert_one_line(err, "hot.tif")
    with pytest.raises(ImageReadError, match="4100"):
        list(iter_frames(path, bits=12))
    assert read_image(path).max() == 4100  # fine without the declaration
    with pytest.raises(ImageReadError, match="uint8"):
        read_image(write_image(tmp_path / "a8.png", np.zeros((4, 4), np.uint8)), bits=12)


def test_read_errors(tmp_path):
    bad = tmp_path / "noise.png"
    bad.write_bytes(np.random.default_rng(4).bytes(500))
    with pytest.raises(ImageReadError, match="not a PNG/JPEG/TIFF") as err:
        read_image(bad)
    _assert_one_line(err, "noise.png")

    corrupt = tmp_path / "broken.png"  # a PNG header, then garbage
    corrupt.write_bytes(b"\x89PNG\r\n\x1a\n" + np.random.default_rng(5).bytes(300))
    with pytest.raises(ImageReadError) as err:
        read_image(corrupt)
    _assert_one_line(err, "broken.png")

    good = write_image(
        tmp_path / "good.png", np.random.default_rng(6).integers(0, 256, (200, 200), dtype=np.uint8)
    )
    truncated = tmp_path / "truncated.png"
    truncated.write_bytes(good.read_bytes()[: good.stat().st_size // 2])
    with pytest.raises(ImageReadError) as err:
        read_image(truncated)
    _assert_one_line(err, "truncated.png")

    tiff = tmp_path / "broken.tif"
    tiff.write_bytes(b"II*\x00" + np.random.default_rng(7).bytes(300))
    with pytest.raises(ImageReadError) as err:
        read_image(tiff)
    _assert_one_line(err, "broken.tif")

    with pytest.raises(ImageReadError, match="no such file") as err:
        read_image(tmp_path / "missing.png")
    _assert_one_line(err, "missing.png")
    with pytest.raises(ImageReadError, match="no such file"):
        iter_frames(tmp_path / "missing.tif")  # raised at the call, not on iteration

    empty_file = tmp_path / "empty.tif"
    empty_file.write_bytes(b"")
    with pytest.raises(ImageReadError, match="empty"):
        read_image(empty_file)

    folder = tmp_path / "empty_folder"
    folder.mkdir()
    (folder / "readme.md").write_text("no frames here")
    with pytest.raises(ImageReadError) as err:
        iter_frames(folder)
    _assert_one_line(err, "empty_folder")
    with pytest.raises(ImageReadError):
        count_frames(folder)
    with pytest.raises(ImageReadError, match="no image file matches"):
        iter_frames(str(folder / "*.png"))
    with pytest.raises(ImageReadError, match="folder"):
        read_image(folder)


def test_write_errors(tmp_path):
    with pytest.raises(ValueError, match="bits="):
        write_image(tmp_path / "f.png", np.zeros((4, 4)))
    with pytest.raises(ValueError, match="bits="):
        write_image(tmp_path / "i.tif", np.zeros((4, 4), np.int64))
    with pytest.raises(ValueError, match=".png, .tif"):
        write_image(tmp_path / "a.gif", np.zeros((4, 4), np.uint8))
    with pytest.raises(ValueError, match="compression"):
        write_image(tmp_path / "a.tif", np.zeros((4, 4), np.uint8), compression="jpeg2000")
    with pytest.raises(ValueError, match="NaN"):
        write_image(tmp_path / "n.tif", np.full((4, 4), np.nan), bits=8)


def test_full_scale():
    assert full_scale(np.uint8) == 255.0
    assert full_scale(np.zeros(3, np.uint16)) == 65535.0
    assert full_scale("uint16", bits=12) == 4095.0
    assert full_scale(np.float32) == 1.0
    assert full_scale(np.zeros(2), bits=12) == 4095.0
    with pytest.raises(ValueError):
        full_scale(np.uint8, bits=12)


# -- results --------------------------------------------------------------------------------


def test_write_csv(tmp_path):
    rows = [
        {"id": np.int64(3), "x": np.float32(1.5), "y": float("nan"), "ok": np.bool_(True)},
        {"id": 4, "x": np.float64(0.1), "z": np.array([1.0, np.nan])},
    ]
    path = write_csv(tmp_path / "r.csv", rows)
    with open(path, newline="") as f:
        got = list(csv.reader(f))
    assert got[0] == ["id", "x", "y", "ok", "z"]
    assert got[1] == ["3", "1.5", "", "True", ""]
    assert got[2] == ["4", "0.1", "", "", "[1.0, null]"]
    write_csv(path, [{"x": 2.0, "id": 5}], append=True)
    with open(path, newline="") as f:
        got = list(csv.DictReader(f))
    assert [r["id"] for r in got] == ["3", "4", "5"] and got[2]["x"] == "2.0"
    with pytest.raises(ValueError, match="not columns"):
        write_csv(path, [{"w": 1}], append=True)
    with pytest.raises(ValueError, match="columns"):
        write_csv(path, [{"id": 1}], fieldnames=["id"], append=True)
    fresh = write_csv(tmp_path / "new.csv", [{"a": 1}], append=True)  # no file yet: header
    assert fresh.read_text().splitlines() == ["a", "1"]


def test_write_json(tmp_path):
    import jax.numpy as jnp

    obj = {
        "scalar": np.float32(0.25),
        "int": np.int16(-2),
        "nan": np.nan,
        "inf": float("inf"),
        "array": np.array([[1, 2], [3, 4]]),
        "jax": jnp.array([0.5, jnp.nan]),
        "jax_scalar": jnp.float32(2.0),
        "nested": [(1, np.float64(2.5)), {np.int32(7): None}],
        "path": tmp_path,
    }
    path = write_json(tmp_path / "r.json", obj)
    text = path.read_text()
    assert "NaN" not in text and "Infinity" not in text
    got = json.loads(text)
    assert got == {
        "scalar": 0.25,
        "int": -2,
        "nan": None,
        "inf": None,
        "array": [[1, 2], [3, 4]],
        "jax": [0.5, None],
        "jax_scalar": 2.0,
        "nested": [[1, 2.5], {"7": None}],
        "path": str(tmp_path),
    }
    assert math.isclose(got["scalar"], 0.25)
    with pytest.raises(TypeError):
        write_json(tmp_path / "bad.json", {"f": object()})


@pytest.mark.parametrize("fmt", ["csv", "jsonl"])
def test_table_round_trip(tmp_path, fmt):
    """One writer and reader: typed columns, integers as integers, NaN/None empty, a partly
    written last line ignored, byte offsets for resumable writers."""
    from hpjax.io import encode_rows, parse_table, read_table, table_header, write_table

    rows = [{"frame": 0, "file": "a.png", "x": np.float64(1.25), "n": np.int32(3),
             "snapshot": 256.0, "note": None},
            {"frame": 1, "file": "7", "x": float("nan"), "n": 4, "snapshot": 128.0,
             "note": "bad, \"quoted\""}]
    types = {"frame": int, "file": str, "x": float, "n": int, "snapshot": int, "note": str}
    path = write_table(tmp_path / f"t.{fmt}", rows, types=types)
    text = path.read_text()
    assert "256.0" not in text and "256" in text
    back = read_table(path, types=types)
    assert back == [{"frame": 0, "file": "a.png", "x": 1.25, "n": 3, "snapshot": 256,
                     "note": None},
                    {"frame": 1, "file": "7", "x": None, "n": 4, "snapshot": 128,
                     "note": "bad, \"quoted\""}]
    assert all(type(r["snapshot"]) is int and type(r["frame"]) is int for r in back)
    columns = list(rows[0])
    data = table_header(columns, fmt) + encode_rows(rows, columns, fmt, types)
    partial = data + encode_rows(rows[:1], columns, fmt, types)[:-5]
    names, parsed = parse_table(partial, fmt, columns, types)
    assert [r for _, r in parsed] == back and parsed[-1][0] == len(data)
    with pytest.raises(ValueError, match="not columns"):
        encode_rows([{"zzz": 1}], columns, fmt)
    if fmt == "csv":
        with pytest.raises(ValueError, match="header"):
            parse_table(b"a,b\n1,2\n", "csv", columns)
        # untyped cells: int, float or string, whichever reads
        assert read_table(path)[0]["frame"] == 0 and read_table(path)[0]["x"] == 1.25
