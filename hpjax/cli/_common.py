"""What every ``hpjax`` subcommand shares: the parser class, number types, option groups,
the output policy (never an input, never an existing file without ``--overwrite``), exit codes.
"""

from __future__ import annotations

import argparse
import math
import os
import re
import sys
from collections.abc import Iterable
from pathlib import Path

PROG = "hpjax"

EXIT_OK, EXIT_FAILED, EXIT_USAGE, EXIT_INTERRUPTED = 0, 1, 2, 130
EXIT_CODES = ("exit status: 0 when every input was measured, 1 when some inputs failed (each has\n"
              "its status row; the others are measured), 2 on a usage error (one line on stderr:\n"
              "'hpjax: error: …'), 130 when interrupted.")

MAX_LENGTH = 1e9  # largest period / pixel size accepted (physical units)
MAX_LEVEL = 1e12  # largest |level| in DN


class UserError(Exception):
    """A problem with the user's input: reported as one ``hpjax: error:`` line, exit status 2."""


def one_line(err) -> str:
    """The message of an exception on one line of at most 300 characters."""
    if isinstance(err, OSError) and err.strerror and err.filename:
        text = f"{err.strerror}: '{err.filename}'"
    else:
        text = str(err)
    text = " ".join(text.split()) or type(err).__name__
    return text if len(text) <= 300 else text[:297] + "..."


# -- parsing -----------------------------------------------------------------------------------

# "-1e6", "-1e-3", "-.5", "-3": option values, not options (argparse knows only "-1" and "-1.5")
_NEGATIVE_NUMBER = re.compile(r"^-(\d+\.?\d*|\.\d+)([eE][-+]?\d+)?$")


class Parser(argparse.ArgumentParser):
    """argparse with one-line errors (``hpjax: error: …``) and negative numbers in any notation
    as option values (``--background -1e6``, ``--pose 31.5 31.5 -1e-3``)."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self._negative_number_matcher = _NEGATIVE_NUMBER

    def error(self, message):  # noqa: D102 (argparse API)
        hint = f" (see '{self.prog} --help')"
        self.exit(EXIT_USAGE, f"{PROG}: error: {one_line(message)}{hint}\n")


class Formatter(argparse.RawDescriptionHelpFormatter):
    """Keeps the hand-wrapped description/epilog; shows the defaults that are set."""

    def _get_help_string(self, action):
        text = action.help or ""
        default = action.default
        if ("default" in text or "[" in text or default is None or default is False
                or default is argparse.SUPPRESS or not action.option_strings):
            return text
        if isinstance(default, (list, tuple)):
            default = " ".join(str(d) for d in default)
        return f"{text} (default: {default})" if text else f"default: {default}"


def number(text: str, *, limit: float = MAX_LEVEL) -> float:
    """A finite float of magnitude ≤ ``limit``."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"'{text}' is not a number") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"'{text}' is not a finite number")
    if abs(value) > limit:
        raise argparse.ArgumentTypeError(f"{text} is out of range (|value| ≤ {limit:g})")
    return value


def positive(limit: float = MAX_LENGTH):
    """Parser of a number in (0, limit]."""
    def parse(text: str) -> float:
        value = number(text, limit=math.inf)
        if value <= 0:
            raise argparse.ArgumentTypeError(f"must be positive, got {text}")
        if value > limit:
            raise argparse.ArgumentTypeError(f"must be at most {limit:g}, got {text}")
        return value

    parse.__name__ = "number"
    return parse


def non_negative(text: str) -> float:
    value = number(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be ≥ 0, got {text}")
    return value


def integer(lo: int | None = None, hi: int | None = None):
    """Parser of an integer in [lo, hi]."""
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"'{text}' is not an integer") from None
        if (lo is not None and value < lo) or (hi is not None and value > hi):
            bounds = f"from {lo} to {hi}" if hi is not None else f"≥ {lo}"
            raise argparse.ArgumentTypeError(f"must be an integer {bounds}, got {text}")
        return value

    parse.__name__ = "integer"
    return parse


def n_modules(text: str) -> int:
    value = integer(hi=10_001)(text)
    if value < 17 or value % 2 == 0:
        raise argparse.ArgumentTypeError(
            f"must be odd and at least 17 (33, 37, 39, …), got {text}")
    return value


# -- option groups -----------------------------------------------------------------------------


def add_search_options(p: argparse.ArgumentParser, *, what: str = "accept") -> None:
    """--period (required), --n-modules, --polarity, --bits: what detect and track look for."""
    p.add_argument("--period", type=positive(), required=True, metavar="P",
                   help="dot period of the codes (two modules) in physical units (µm)")
    p.add_argument("--n-modules", type=n_modules, default=None, metavar="N",
                   help=f"{what} only codes of N modules (default: any)")
    p.add_argument("--polarity", choices=("bright", "dark"), default=None,
                   help="search only bright (or dark) dots (default: both)")
    add_bits_option(p)


def add_bits_option(p: argparse.ArgumentParser) -> None:
    p.add_argument("--bits", type=integer(1, 16), default=None, metavar="B",
                   help="data bits of integer images (12 for 12-bit data in 16-bit files)")


def add_overwrite_option(p: argparse.ArgumentParser) -> None:
    p.add_argument("--overwrite", action="store_true",
                   help="replace existing output files instead of refusing")


def add_code_options(p: argparse.ArgumentParser, *, period_default: float | None) -> None:
    """--n-modules and --period of a code to draw (render, export)."""
    p.add_argument("--n-modules", type=n_modules, default=33, metavar="N",
                   help="modules per side (odd ≥ 17)")
    if period_default is None:
        p.add_argument("--period", type=positive(), required=True, metavar="P",
                       help="dot period (µm; one module is P/2)")
    else:
        p.add_argument("--period", type=positive(), default=period_default, metavar="P",
                       help="dot period (physical units, µm; one module is P/2)")


def add_print_format_option(p: argparse.ArgumentParser, what: str) -> None:
    p.add_argument("--format", choices=("text", "json"), default="text",
                   help=f"what to print: text, or a JSON object ({what}) for scripts")


# -- outputs -----------------------------------------------------------------------------------


def _same(a: Path, b: Path) -> bool:
    try:
        if a.exists() and b.exists():
            return os.path.samefile(a, b)
    except OSError:
        pass
    return a.resolve() == b.resolve()


def input_files(sources: Iterable[str | os.PathLike]) -> list[Path]:
    """The files the sources name (files, folders' images, glob matches); unreadable sources
    contribute what they name."""
    from hpjax.io import image_files

    files: list[Path] = []
    for s in sources:
        try:
            files.extend(image_files(s))
        except (ValueError, OSError):
            files.append(Path(s))
    return files


def check_outputs(outputs: Iterable[tuple[str, Path | None]], inputs: Iterable[Path], *,
                  overwrite: bool, hint: str = "add --overwrite to replace it") -> None:
    """UserError now, before any long computation, for an output that cannot or must not be
    written: a folder, a missing parent folder, one of the inputs (whatever ``overwrite``
    says), the same file as another output, or an existing file without ``overwrite``."""
    inputs = list(inputs)
    seen: list[tuple[str, Path]] = []
    for what, path in outputs:
        if path is None:
            continue
        if path.is_dir():
            raise UserError(f"{what} '{path}' is a folder; give a file name")
        parent = path.parent if str(path.parent) else Path(".")
        if not parent.is_dir():
            raise UserError(f"cannot write {what} '{path}': folder '{parent}' does not exist")
        for source in inputs:
            if _same(path, source):
                raise UserError(f"{what} '{path}' is an input image: choose another name "
                                "(inputs are never overwritten)")
        for other, earlier in seen:
            if _same(path, earlier):
                raise UserError(f"{what} '{path}' is also {other}: give two different files")
        if path.exists() and not overwrite:
            raise UserError(f"{what} '{path}' exists: {hint}")
        seen.append((what, path))


def memory_available() -> float:
    """Bytes of memory available to this process (MemAvailable; inf when unknown)."""
    try:
        with open("/proc/meminfo", encoding="ascii") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return float(line.split()[1]) * 1024
    except OSError:
        pass
    try:
        return float(os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE"))
    except (ValueError, OSError, AttributeError):
        return math.inf


def check_memory(needed: float, what: str) -> None:
    """UserError when ``needed`` bytes exceed half the memory available."""
    available = memory_available()
    if needed > 0.5 * available:
        raise UserError(f"{what} needs about {needed / 2**30:.3g} GiB of memory; "
                        f"{available / 2**30:.3g} GiB are available")


def info_stream(data_on_stdout: bool):
    """Where messages go: stderr when stdout carries the data (CSV/JSON), else stdout."""
    return sys.stderr if data_on_stdout else sys.stdout


def warn(message: str) -> None:
    """One ``hpjax: …`` line on stderr."""
    print(f"{PROG}: {message}", file=sys.stderr)
