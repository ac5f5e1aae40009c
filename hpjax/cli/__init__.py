"""The ``hpjax`` command (also ``python -m hpjax``): demo, render, detect, track, study, export.

Every subcommand has its own ``--help`` with an example; one module per subcommand. Exit
status: 0 when every input was measured, 1 when some inputs failed (each has its status row,
the others are measured), 2 for a usage error (bad option, unreadable input, an output that
would replace an input or an existing file without ``--overwrite``, …) with one line on stderr
that starts with ``hpjax: error:``, 130 when interrupted; a genuine bug still raises with its
traceback.

The command runs JAX in float64 (``jax_enable_x64``, set when a subcommand starts; importing
:mod:`hpjax` never changes JAX's configuration), which the 1e-4 px accuracy is stated for, and
with JAX's persistent compilation cache in a user folder (:func:`hpjax.enable_compilation_cache`;
``--no-cache`` or ``HPJAX_CACHE_DIR=off`` turn it off), so a command compiles a function for a
given size once, not in every run. Heavy imports happen only in the subcommands that need them.
"""

from __future__ import annotations

import argparse

from . import demo, detect, export, render, study, track
from ._common import EXIT_CODES, EXIT_INTERRUPTED, EXIT_USAGE, PROG, Parser, UserError, one_line

__all__ = ["main"]

COMMANDS = (demo, render, detect, track, study, export)


def build_parser() -> Parser:
    """The ``hpjax`` argument parser with every subcommand."""
    parser = Parser(
        prog=PROG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
        description=(
            "hpjax: render, detect and measure HP codes — QR-like fiducial markers whose\n"
            "data area is a periodic grid of dots, measured to ~1e-4 px by a Fourier phase\n"
            "method. Runs JAX in float64 (jax_enable_x64)."
        ),
        epilog=(
            "start here:\n"
            "  hpjax demo                                  render + measure a sample scene\n"
            "  hpjax detect image.png --period 20 --overlay out.png\n"
            "  hpjax track frames/ --period 20 --plot poses.png   poses of every frame\n"
            "  hpjax COMMAND --help                        options and an example\n"
            "\n"
            "Positions are in px with pixel centres at integers (x = column, y = row), angles\n"
            "in rad, positive clockwise on screen; physical lengths in the unit of --period\n"
            "(µm by convention). Compiled code is cached in $HPJAX_CACHE_DIR, else\n"
            "$XDG_CACHE_HOME/hpjax or ~/.cache/hpjax (--no-cache or HPJAX_CACHE_DIR=off: none).\n"
            + EXIT_CODES
        ),
    )
    from hpjax import __version__

    parser.add_argument("--version", action="version", version=f"hpjax {__version__}")
    parser.add_argument("--no-cache", action="store_true",
                        help="do not use the persistent compilation cache")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", title="commands")
    for command in COMMANDS:
        command.add_parser(sub)
    return parser


def _start_jax(args) -> None:
    import jax

    from hpjax import enable_compilation_cache

    jax.config.update("jax_enable_x64", True)  # float64 accuracy (stated in --help)
    if not args.no_cache:
        enable_compilation_cache()


def main(argv: list[str] | None = None) -> int:
    """Run the ``hpjax`` command with ``argv`` (default ``sys.argv[1:]``); returns the exit
    status (0 all measured, 1 some inputs failed, 2 usage error, 130 interrupted)."""
    import sys

    from ._notice import CompileNotice

    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as stop:  # --help, --version, usage errors
        return stop.code if isinstance(stop.code, int) else (0 if stop.code is None else 2)
    if args.command is None:
        parser.print_help()
        return 0
    _start_jax(args)
    notice = CompileNotice().install()
    try:
        return int(args.func(args) or 0)
    except (UserError, ValueError, OSError) as err:  # ImageReadError is a ValueError
        print(f"{PROG}: error: {one_line(err)}", file=sys.stderr)
        return EXIT_USAGE
    except MemoryError:
        print(f"{PROG}: error: out of memory (a smaller image or --shape?)", file=sys.stderr)
        return EXIT_USAGE
    except RuntimeError as err:  # XLA's allocation failure; anything else is a bug
        if "RESOURCE_EXHAUSTED" not in str(err):
            raise
        print(f"{PROG}: error: out of device memory: {one_line(err)[:200]}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print(f"{PROG}: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    finally:
        notice.remove()
