"""``hpjax study``: run one of the studies (reproductions of published results), from the
registry of the ``hpjax_studies`` package."""

from __future__ import annotations

import time
from pathlib import Path

from ._common import PROG, Formatter, UserError, add_overwrite_option, check_outputs, integer


def _registry():
    try:
        import hpjax_studies
    except ImportError:
        return None
    return hpjax_studies


def _listing(studies) -> str:
    if studies is None:
        return "  (the hpjax_studies package is not installed: pip install the hpjax project)"
    width = max([len(n) for n in studies] + [8])
    lines = [f"  {name:{width}}  {info.quick_seconds:>4.0f} s  {info.summary}"
             + ("  [--devices]" if info.shards else "")
             for name, info in studies.items()]
    return "\n".join(lines)


def add_parser(sub) -> None:
    registry = _registry()
    studies = registry.available() if registry is not None else None
    p = sub.add_parser(
        "study", help="run one of the studies (reproductions of published results)",
        formatter_class=Formatter,
        description=(
            "Run a study: it writes NAME.csv and NAME.png into --out and prints a summary.\n"
            "--quick runs its reduced form, in about the time listed (measured on 2 CPU cores,\n"
            "compilation included). Without NAME, or with --list, lists the studies.\n"
            "\n"
            "studies (quick run time):\n" + _listing(studies)
        ),
        epilog="examples:\n  hpjax study --list\n  hpjax study calibration --quick --out results",
    )
    p.add_argument("name", nargs="?", metavar="NAME", help="study to run")
    p.add_argument("--list", action="store_true", help="list the studies and exit")
    p.add_argument("--quick", action="store_true", help="reduced run")
    p.add_argument("--out", type=Path, default=Path("."), metavar="DIR",
                   help="folder for the study's files (created if missing)")
    p.add_argument("--devices", type=integer(1), default=None, metavar="N",
                   help="shard the study over N devices (the studies marked [--devices]; "
                        "same numbers as one device); on a CPU, N CPU devices are set up "
                        "(jax_num_cpu_devices)")
    add_overwrite_option(p)
    p.set_defaults(func=run)


def run(args) -> int:
    registry = _registry()
    if registry is None:
        raise UserError("the 'hpjax_studies' package is not installed (pip install the hpjax "
                        "project, not only the hpjax package)")
    studies = registry.available()
    if args.list or args.name is None:
        print("available studies (hpjax study NAME [--quick] [--out DIR]; quick run time):")
        print(_listing(studies) if studies else "  (none)")
        return 0
    if args.name not in studies:
        names = ", ".join(studies) or "none"
        raise UserError(f"unknown study '{args.name}' (available: {names}; see "
                        f"'{PROG} study --list')")
    if args.out.exists() and not args.out.is_dir():
        raise UserError(f"--out '{args.out}' is a file; give a folder")
    args.out.mkdir(parents=True, exist_ok=True)
    check_outputs([("the study's table", args.out / f"{args.name}.csv"),
                   ("the study's figure", args.out / f"{args.name}.png")], [],
                  overwrite=args.overwrite)
    print(f"running study '{args.name}'{' (quick)' if args.quick else ''}, writing to "
          f"{args.out}")
    t = time.perf_counter()
    paths = registry.run(args.name, quick=args.quick, out=args.out, devices=args.devices)
    elapsed = time.perf_counter() - t
    print(f"study '{args.name}' finished in {elapsed:.1f} s; wrote:")
    for p in paths or []:
        print(f"  {p}")
    return 0
