"""Acceptance of the efficiency map (slow: ``pytest -m slow``): on every design N ≥ 17 with a
pixel period of 5–32 px, detect within 1.3× the CRLB in x, y and 1.5× in θ, refine within
1.05× in x, y, θ (200 frames a cell, every one refined: a std from 200 frames is known to
± 5 %). Hours on 2 CPU cores."""

import pytest

from hpjax_studies import efficiency

CELLS = tuple((n, p) for n in (17, 21, 25, 33, 41) for p in (5.0, 8.0, 12.0, 16.0, 24.0, 32.0))


@pytest.mark.slow
@pytest.mark.xfail(strict=False, reason=(
    "measured on 18 of these 30 designs (40 frames, 8 refined; studies/README.md): at 5 px "
    "(N = 17, 21, 25) detect finds the code in at most 1 of 40 frames; elsewhere it is over "
    "the θ bar on all (1.53–2.44) and over the x, y bar on all but N = 33 at 12, 16 px and "
    "N = 41 at 12 px (N = 17: 2.5–7.0); refine from 8 frames (0.4–1.6) cannot tell 1.05"))
def test_efficiency_map_acceptance():
    cfg = efficiency.Config(cells=CELLS, n_frames=200, n_refine=200)
    rows = efficiency.table(efficiency.run(cfg))
    assert len(rows) == len(CELLS)
    missed = []
    for r in rows:
        cell = (r["n_modules"], r["pixel_period_px"])
        assert r["note"] == "", (cell, r["note"])  # every design measured
        assert r["n_detected"] >= 0.95 * r["n_frames"], (cell, r["n_detected"])
        assert r["n_refined"] >= 0.95 * r["n_refine"], (cell, r["n_refined"])
        for ax in ("x", "y", "theta"):
            for stage, bar in (("detect", 1.5 if ax == "theta" else 1.3), ("refine", 1.05)):
                v = r[f"{stage}_ratio_{ax}"]
                if not v <= bar:
                    missed.append((*cell, stage, ax, round(v, 2)))
    assert not missed, f"(N, pixel period, stage, axis, ratio) over the bar: {missed}"
