"""``hpjax study``: run one of the studies (reproductions of published results)."""

from __future__ import annotations

import ast
import importlib
import importlib.util
import inspect
import pkgutil
import time
from pathlib import Path

from ._common import PROG, Formatter, UserError, integer


def add_parser(sub) -> None:
    p = sub.add_parser(
        "study", help="run one of the studies (reproductions of published results)",
        formatter_class=Formatter,
        description=(
            "Run a study from the studies package: it writes a CSV and a PNG figure into\n"
            "--out and prints a summary. --quick runs a reduced version. Without NAME, or\n"
            "with --list, lists the available studies."
        ),
        epilog="examples:\n  hpjax study --list\n  hpjax study calibration --quick --out results",
    )
    p.add_argument("name", nargs="?", metavar="NAME", help="study to run")
    p.add_argument("--list", action="store_true", help="list the studies and exit")
    p.add_argument("--quick", action="store_true", help="reduced run")
    p.add_argument("--out", type=Path, default=Path("."), metavar="DIR",
                   help="folder for the study's files (created if missing)")
    p.add_argument("--devices", type=integer(1), default=None, metavar="N",
                   help="shard the study over N devices (studies that support it: sizing; "
                        "same numbers as one device); on a CPU, N CPU devices are set up "
                        "(jax_num_cpu_devices)")
    p.set_defaults(func=run)


def _studies() -> dict[str, str]:
    """Available studies: name → first line of the module docstring (modules of the
    ``studies`` package with a top-level ``main``), read without importing them."""
    spec = importlib.util.find_spec("studies")
    if spec is None or not spec.submodule_search_locations:
        raise UserError("the 'studies' package is not installed (pip install the hpjax "
                        "project, not only the hpjax package)")
    found = {}
    for info in pkgutil.iter_modules(spec.submodule_search_locations):
        if info.name.startswith("_") or info.ispkg:
            continue
        sub = importlib.util.find_spec(f"studies.{info.name}")
        if sub is None or not sub.origin or not sub.origin.endswith(".py"):
            continue
        try:
            tree = ast.parse(Path(sub.origin).read_text(encoding="utf-8"))
        except (OSError, SyntaxError, UnicodeDecodeError):
            continue
        if any(isinstance(n, ast.FunctionDef) and n.name == "main" for n in tree.body):
            doc = ast.get_docstring(tree) or ""
            found[info.name] = doc.strip().splitlines()[0] if doc.strip() else ""
    return dict(sorted(found.items()))


def run(args) -> int:
    studies = _studies()
    if args.list or args.name is None:
        print("available studies (hpjax study NAME [--quick] [--out DIR]):")
        for name, doc in studies.items():
            print(f"  {name:14} {doc}")
        if not studies:
            print("  (none)")
        return 0
    if args.name not in studies:
        names = ", ".join(studies) or "none"
        raise UserError(f"unknown study '{args.name}' (available: {names}; see "
                        f"'{PROG} study --list')")
    module = importlib.import_module(f"studies.{args.name}")
    study_main = module.main
    kwargs = {"quick": args.quick, "out": args.out}
    if args.devices is not None:
        params = inspect.signature(study_main).parameters
        if "devices" in params or any(p.kind is p.VAR_KEYWORD for p in params.values()):
            kwargs["devices"] = args.devices
        else:
            print(f"note: study '{args.name}' runs on one device; --devices {args.devices} is "
                  "ignored")
    args.out.mkdir(parents=True, exist_ok=True)
    print(f"running study '{args.name}'{' (quick)' if args.quick else ''}, writing to "
          f"{args.out}")
    t = time.perf_counter()
    paths = study_main(**kwargs)
    elapsed = time.perf_counter() - t
    print(f"study '{args.name}' finished in {elapsed:.1f} s; wrote:")
    for p in paths or []:
        print(f"  {p}")
    return 0
