"""Every benchmark and the full sizing study in one run, then a summary: ``python bench/run.py``.

Runs render, estimate, detect, then the other ``bench/*.py`` scripts (sweep_memory, track, …) in
name order, then ``hpjax study sizing`` (full config), each in its own Python process (a fresh
JAX: no compilation cache or memory carried over), echoing their output. The final summary
gathers, from this one run: the estimator's time per snapshot at S = 256 and 512 as a ratio to
one S×S complex FFT (bench/estimate.py), ``detect`` on a 2456×2054 two-code frame as a ratio to
one 512×512 FFT (bench/detect.py), the sizing study's wall time (aim: < 3 min on 2
cores) and the peak memory of a 10 000-image render → estimate sweep (bench/sweep_memory.py;
aim: < 2 GB). No thresholds are enforced. ``--skip NAME`` (repeatable: a script name or
``sizing``) leaves a part out; run a script alone for its options (``python bench/NAME.py -h``).
"""

from __future__ import annotations

import argparse
import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

FIRST = ("render", "estimate", "detect")
NUM = r"([-+0-9.eE]+|nan|inf)"


def benches(here: Path) -> list[str]:
    """The bench scripts: FIRST, then the other ``*.py`` files (not run.py, __init__.py,
    private ``_*.py``)."""
    others = sorted(p.stem for p in here.glob("*.py")
                    if p.stem not in FIRST and p.stem not in ("run", "__init__")
                    and not p.stem.startswith("_"))
    return [n for n in FIRST if (here / f"{n}.py").is_file()] + others


def run_echo(cmd: list[str], cwd: Path) -> tuple[int, str, float]:
    """Run ``cmd``, echoing its output as it comes; (exit status, output, wall s)."""
    t = time.perf_counter()
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    proc = subprocess.Popen(cmd, cwd=cwd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True, env=env)
    lines = []
    for line in proc.stdout:
        sys.stdout.write(line)
        sys.stdout.flush()
        lines.append(line)
    rc = proc.wait()
    return rc, "".join(lines), time.perf_counter() - t


def parse_estimate(text: str) -> dict:
    """(S, dtype) → per-snapshot time / one FFT (in cache, and inside a batch of the same
    size), from bench/estimate.py's table."""
    out = {}
    for m in re.finditer(rf"^\s*(\d+)\s+(float32|float64)\s+{NUM}\s+{NUM}\s+{NUM}\s+{NUM}"
                         rf"\s+{NUM}\b", text, re.M):
        out[(int(m.group(1)), m.group(2))] = (float(m.group(6)), float(m.group(7)))
    return out


def parse_detect(text: str) -> dict:
    """'first'/'steady' → detect / one 512² FFT, from bench/detect.py's table."""
    return {m.group(1): float(m.group(4))
            for m in re.finditer(rf"^(first|steady)\s+{NUM}\s+{NUM}\s+{NUM}", text, re.M)}


def parse_sweep(text: str) -> dict:
    m = re.search(r"peak memory of the (\d+)-image sweep: ([0-9.]+) MB", text)
    t = re.findall(rf"^\s*\d+\s+{NUM}\s+{NUM}\s+{NUM}", text, re.M)
    out = {"n": int(m.group(1)), "peak_mb": float(m.group(2))} if m else {}
    if t:
        out["ms_per_image"] = float(t[-1][1])
    return out


def summary(results: dict, failed: list[str], total: float) -> list[str]:
    lines = ["", "=== summary (all measured in this run; "
             f"{os.cpu_count()} CPU core(s) visible, load average "
             f"{', '.join(f'{v:.1f}' for v in os.getloadavg())} at the end)"]
    est = results.get("estimate", {})
    if est:
        for size in sorted({s for s, _ in est}):
            row = ", ".join(f"{d} {est[(s, d)][0]:.1f} ({est[(s, d)][1]:.2f} inside a batch)"
                            for s, d in sorted(est) if s == size)
            lines.append(f"estimator, per snapshot / one {size}×{size} complex FFT: {row}")
    else:
        lines.append("estimator: no figures (bench/estimate.py skipped or failed)")
    det = results.get("detect", {})
    lines.append("detect, 2456×2054 two-code frame / one 512×512 FFT: "
                 + (", ".join(f"{k} {v:.0f}" for k, v in det.items()) if det
                    else "no figures (bench/detect.py skipped or failed)"))
    sz = results.get("sizing")
    lines.append("sizing study (full, hpjax study sizing): "
                 + (f"{sz:.0f} s wall ({sz / 60:.1f} min; aim: < 3 min on 2 cores)"
                    if sz is not None else "not run or failed"))
    sw = results.get("sweep_memory", {})
    lines.append(f"render → estimate sweep of {sw.get('n', '?')} images: "
                 + (f"peak memory {sw['peak_mb']:.0f} MB RSS ({sw['peak_mb'] / 1024:.2f} GB; "
                    f"aim: < 2 GB), {sw.get('ms_per_image', float('nan')):.0f} ms/image"
                    if "peak_mb" in sw else "no figures (bench/sweep_memory.py skipped or failed)"))
    lines.append(f"all: {total:.0f} s" + (f"; failed: {', '.join(failed)}" if failed else ""))
    return lines


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--skip", action="append", default=[], metavar="NAME",
                        help="leave out a bench script (e.g. track) or 'sizing'")
    args = parser.parse_args(argv)
    here = Path(__file__).resolve().parent
    failed, results = [], {}
    start = time.perf_counter()
    parsers = dict(estimate=parse_estimate, detect=parse_detect, sweep_memory=parse_sweep)
    for name in benches(here):
        if name in args.skip:
            continue
        print(f"=== bench/{name}.py", flush=True)
        rc, text, wall = run_echo([sys.executable, str(here / f"{name}.py")], here.parent)
        print(f"=== bench/{name}.py: {wall:.0f} s" + (f", exit status {rc}" if rc else ""),
              flush=True)
        if rc:
            failed.append(name)
        elif name in parsers:
            results[name] = parsers[name](text)
    if "sizing" not in args.skip:
        print("=== hpjax study sizing (full)", flush=True)
        with tempfile.TemporaryDirectory(prefix="hpjax_sizing_") as out:
            rc, _, wall = run_echo([sys.executable, "-m", "hpjax", "study", "sizing", "--out",
                                    out], here.parent)
        print(f"=== hpjax study sizing: {wall:.0f} s" + (f", exit status {rc}" if rc else ""),
              flush=True)
        if rc:
            failed.append("sizing")
        else:
            results["sizing"] = wall
    for line in summary(results, failed, time.perf_counter() - start):
        print(line)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
