"""Run every benchmark in sequence: ``python bench/run.py`` (render, estimate, detect, then any
other ``bench/*.py`` script, e.g. track, in name order).

Each script runs in its own Python process (a fresh JAX, so compilation caches and memory do
not carry over) and prints its own table of ratios; this prints the wall time of each. Extra
arguments are not forwarded; run a script alone for its options (``python bench/NAME.py -h``).
"""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

FIRST = ("render", "estimate", "detect")


def benches(here: Path) -> list[str]:
    """The bench scripts: FIRST, then the other ``*.py`` files (not run.py, __init__.py)."""
    others = sorted(p.stem for p in here.glob("*.py")
                    if p.stem not in FIRST and p.stem not in ("run", "__init__"))
    return [n for n in FIRST if (here / f"{n}.py").is_file()] + others


def main() -> int:
    here = Path(__file__).resolve().parent
    failed = []
    start = time.perf_counter()
    for name in benches(here):
        print(f"=== bench/{name}.py", flush=True)
        t = time.perf_counter()
        rc = subprocess.call([sys.executable, str(here / f"{name}.py")], cwd=here.parent)
        print(f"=== bench/{name}.py: {time.perf_counter() - t:.0f} s"
              + (f", exit status {rc}" if rc else ""), flush=True)
        if rc:
            failed.append(name)
    print(f"=== all benchmarks: {time.perf_counter() - start:.0f} s"
          + (f"; failed: {', '.join(failed)}" if failed else ""))
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
