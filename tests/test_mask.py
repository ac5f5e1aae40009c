"""SVG / GDSII / PNG exports of an HPCode and their re-reads (hpjax.mask, HPCode.to_*)."""

from __future__ import annotations

import re
import xml.etree.ElementTree as ET

import numpy as np
import pytest

from hpjax.layout import HPCode
from hpjax.mask import code_to_gds, code_to_svg, gds_to_code, svg_to_code

SVG_NS = "{http://www.w3.org/2000/svg}"


def _cases():
    out = []
    for n in (17, 33, 37):
        top = 2 ** HPCode(n).id_bits - 1
        for marker_id in sorted({0, 1, top // 3, top}):
            out.append((n, marker_id))
    return out


CASES = _cases()
PERIODS = (1.0, 0.3, 4.0)


@pytest.mark.parametrize(("n", "marker_id"), CASES)
def test_svg_round_trip(n, marker_id):
    for period in PERIODS:
        code = HPCode(n, period, marker_id)
        back = svg_to_code(code_to_svg(code))
        np.testing.assert_array_equal(back.modules, code.modules)
        assert (back.n_modules, back.marker_id) == (n, marker_id)
        assert back.period == pytest.approx(period, rel=1e-12)


def test_svg_file_and_dimensions(tmp_path):
    code = HPCode(33, 1.0, 5)
    path = tmp_path / "code.svg"
    text = code_to_svg(code, path)
    assert path.read_text(encoding="utf-8") == text
    root = ET.parse(path).getroot()
    assert root.get("width") == root.get("height") == "16.5um"
    assert [float(t) for t in root.get("viewBox").split()] == [-8.25, -8.25, 16.5, 16.5]
    assert root.get("data-n-modules") == "33" and root.get("data-marker-id") == "5"
    assert float(root.get("data-period")) == 1.0
    rects = list(root.iter(SVG_NS + "rect"))
    assert len(rects) == int(code.modules.sum())
    assert {r.get("width") for r in rects} == {"0.5"}
    assert svg_to_code(path) == code  # from a path
    # no background: nothing but black dot rects
    assert root.find(f"{SVG_NS}g").get("fill") == "#000000"
    for n, period in [(17, 2.0), (37, 0.8)]:
        svg = code_to_svg(HPCode(n, period), unit="um")
        width = re.search(r'width="([^"]+)um"', svg).group(1)
        assert float(width) == pytest.approx(n * period / 2)


def test_svg_corrupted_finder_raises():
    code = HPCode(33, 1.0, 3)
    root = ET.fromstring(code_to_svg(code))
    group = root.find(f"{SVG_NS}g")
    first = group.find(f"{SVG_NS}rect")  # module (0, 0): the corner finder's ring
    group.remove(first)
    with pytest.raises(ValueError, match="not an HP code"):
        svg_to_code(ET.tostring(root, encoding="unicode"))


def test_svg_errors():
    with pytest.raises(ValueError, match="not an SVG"):
        svg_to_code("<svg><rect")
    with pytest.raises(ValueError, match="not an SVG"):
        svg_to_code("<html></html>")
    with pytest.raises(ValueError, match="no <rect>"):
        svg_to_code('<svg xmlns="http://www.w3.org/2000/svg"></svg>')
    # an ID bit removed while the metadata still says ID 0
    text = code_to_svg(HPCode(33, 1.0, 0))
    bit0 = HPCode(33, 1.0, 1)
    u = 24 * 0.5 - 8.25  # column N−9 = 24 of row 0
    line = f'<rect x="{u:g}" y="-8.25" width="0.5" height="0.5"/>\n'
    assert line in text
    with pytest.raises(ValueError, match="data-marker-id"):
        svg_to_code(text.replace(line, ""))
    # without metadata, the same file is a valid ID-1 code
    bare = re.sub(r' data-[a-z-]+="[^"]*"', "", text.replace(line, ""))
    assert svg_to_code(bare) == bit0
    with pytest.raises(FileNotFoundError):
        svg_to_code("missing.svg")
    with pytest.raises(ValueError, match="unit"):
        code_to_svg(HPCode(33), unit="1 um")


@pytest.mark.parametrize(("n", "marker_id"), CASES)
def test_gds_round_trip(tmp_path, n, marker_id):
    pytest.importorskip("gdstk")
    for period in PERIODS:
        code = HPCode(n, period, marker_id)
        path = code_to_gds(code, tmp_path / f"c{n}_{marker_id}_{period}.gds")
        back = gds_to_code(path)
        np.testing.assert_array_equal(back.modules, code.modules)
        assert (back.n_modules, back.marker_id) == (n, marker_id)
        assert back.period == pytest.approx(period, rel=1e-9)
        assert gds_to_code(path, period=period) == back


def test_gds_geometry(tmp_path):
    gdstk = pytest.importorskip("gdstk")
    code = HPCode(33, 2.0, 7)
    path = code_to_gds(code, tmp_path / "c.gds", layer=3)
    lib = gdstk.read_gds(str(path))
    assert lib.unit == pytest.approx(1e-6)
    (cell,) = lib.top_level()
    assert cell.name == "HPCODE_N33_ID7"
    polys = cell.get_polygons()
    assert len(polys) == int(code.modules.sum())
    assert {p.layer for p in polys} == {3}
    boxes = np.array([np.ravel(p.bounding_box()) for p in polys])
    half = code.size / 2  # centred at the origin
    np.testing.assert_allclose([boxes[:, 0].min(), boxes[:, 1].min()], [-half, -half])
    np.testing.assert_allclose([boxes[:, 2].max(), boxes[:, 3].max()], [half, half])
    # module (0, 0), top-left in the image, is at −x, +y in GDS
    assert any(np.allclose(b, [-half, half - 1, -half + 1, half]) for b in boxes)
    # the bottom-right corner (plain dots; module (N−2, N−2) is background) has no shape there
    centre = np.array([half - 1.5, -half + 1.5])
    assert not any((b[0] < centre[0] < b[2]) and (b[1] < centre[1] < b[3]) for b in boxes)
    assert gds_to_code(path, layer=3) == code
    with pytest.raises(ValueError, match="no polygons"):
        gds_to_code(path, layer=1)
    renamed = code_to_gds(code, tmp_path / "named.gds", cell="MARK")
    assert gds_to_code(renamed) == code
    wrong = code_to_gds(code, tmp_path / "wrong.gds", cell="HPCODE_N33_ID8")
    with pytest.raises(ValueError, match="cell is named"):
        gds_to_code(wrong)


def test_gds_import_error_message(monkeypatch):
    import builtins

    real_import = builtins.__import__

    def fake_import(name, *args, **kwargs):
        if name == "gdstk":
            raise ImportError("no gdstk")
        return real_import(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", fake_import)
    with pytest.raises(ImportError, match=r"pip install 'hpjax\[mask\]'"):
        code_to_gds(HPCode(33), "x.gds")


def test_hpcode_exports(tmp_path):
    from skimage.io import imread

    code = HPCode(33, 1.0, 300)
    svg = code_to_svg(code, tmp_path / "c.svg")
    assert svg_to_code(svg) == code
    assert (tmp_path / "c.svg").is_file()

    png = code.to_png(tmp_path / "c.png", pixels_per_module=4, quiet_zone=2)
    img = imread(str(png))
    assert img.shape == (4 * 37, 4 * 37)
    modules = img[8:-8, 8:-8][2::4, 2::4] < 128  # dark dots, centre pixel of each module
    np.testing.assert_array_equal(modules, code.modules)

    pytest.importorskip("gdstk")
    gds = code_to_gds(code, tmp_path / "c.gds")
    assert gds_to_code(gds) == code
