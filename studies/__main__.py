"""``python -m hpjax_studies NAME [--quick] [--out DIR] [--devices N]``: run one study (no NAME:
list them)."""

from __future__ import annotations

import argparse
from pathlib import Path

from . import available, run


def main(argv: list[str] | None = None) -> int:
    studies = available()
    ap = argparse.ArgumentParser(prog="python -m hpjax_studies", description=__doc__)
    ap.add_argument("name", nargs="?", choices=sorted(studies), help="the study")
    ap.add_argument("--quick", action="store_true", help="the reduced form")
    ap.add_argument("--out", type=Path, default=Path("."), help="folder for the CSV and PNG")
    ap.add_argument("--devices", type=int, default=None, help="shard over N devices")
    args = ap.parse_args(argv)
    if args.name is None:
        for s in studies.values():
            print(f"{s.name:12} {s.summary} (--quick ≈ {s.quick_seconds:.0f} s)")
        return 0
    for path in run(args.name, quick=args.quick, out=args.out, devices=args.devices):
        print(f"wrote {path}")
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
