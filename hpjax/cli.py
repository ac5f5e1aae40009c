"""The ``hpjax`` command (also ``python -m hpjax``): demo, detect, track, render, export, study.

Every subcommand has its own ``--help`` with an example. Exit status: 0 on success, 2 for a
user error (bad option, missing or unreadable file, unknown study, …) with one line on stderr
that starts with ``hpjax: error:``; a genuine bug still raises with its traceback.

The command runs JAX in float64 (``jax_enable_x64``, set when a subcommand starts; importing
:mod:`hpjax` never changes JAX's configuration), which the 1e-4 px accuracy is stated for.
Heavy imports (matplotlib, the studies) happen only in the subcommands that need them.
"""

from __future__ import annotations

import argparse
import ast
import csv
import importlib
import importlib.util
import inspect
import json
import math
import pkgutil
import re
import sys
import time
from pathlib import Path
from types import SimpleNamespace

__all__ = ["main"]

PROG = "hpjax"

# the embedded demo scene: a plausible optical-microscope view of two codes on two parts
DEMO_SHAPE = (512, 640)  # rows, cols (px)
DEMO_N, DEMO_PERIOD = 33, 8.0  # modules, µm
DEMO_POSES = ((185.37, 262.81, 0.1234), (455.62, 249.19, 1.6180))  # x, y (px), θ (rad)
DEMO_IDS = (1, 2)
DEMO_CAMERA = dict(pixel_size=1.0, psf_sigma=1.0, background=600.0, contrast=2000.0, bits=12,
                   gain=2.0, read_noise=8.0)
# hidden `--size small` (tests): a 256×320 scene of N = 33 codes with a 6 µm period
DEMO_SMALL = dict(shape=(256, 320), period=6.0, poses=((90.37, 130.81, 0.1234),
                                                       (228.62, 124.19, 1.6180)))

FORMATS = ("table", "csv", "json")
EXPORT_FORMATS = (".svg", ".gds", ".png")
LEADING_COLUMNS = ("file", "id", "x", "y", "theta", "pixel_size", "x_phys", "y_phys",
                   "n_modules", "polarity", "status")


class UserError(Exception):
    """A problem with the user's input: reported as one ``hpjax: error:`` line, exit status 2."""


# ------------------------------------------------------------------------------------------
# argument parsing
# ------------------------------------------------------------------------------------------
class _Parser(argparse.ArgumentParser):
    """argparse with one-line errors (``hpjax: error: …``) instead of the usage block."""

    def error(self, message):  # noqa: D102 (argparse API)
        hint = f" (see '{self.prog} --help')"
        self.exit(2, f"{PROG}: error: {_one_line(message)}{hint}\n")


class _Formatter(argparse.RawDescriptionHelpFormatter):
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


def _number(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"'{text}' is not a number") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"'{text}' is not a finite number")
    return value


def _positive(text: str) -> float:
    value = _number(text)
    if value <= 0:
        raise argparse.ArgumentTypeError(f"must be positive, got {text}")
    return value


def _non_negative(text: str) -> float:
    value = _number(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be ≥ 0, got {text}")
    return value


def _integer(lo: int | None = None, hi: int | None = None):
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


def _n_modules(text: str) -> int:
    value = _integer()(text)
    if value < 17 or value % 2 == 0:
        raise argparse.ArgumentTypeError(
            f"must be odd and at least 17 (33, 37, 39, …), got {text}")
    return value


def _build_parser() -> _Parser:
    parser = _Parser(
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
            "(µm by convention). Exit status 0 on success, 2 on bad input."
        ),
    )
    from . import __version__

    parser.add_argument("--version", action="version", version=f"hpjax {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", title="commands")

    # -- demo ------------------------------------------------------------------------------
    p = sub.add_parser(
        "demo", help="render a two-code microscope scene, detect it, compare with the truth",
        formatter_class=_Formatter,
        description=(
            "Render a realistic 640×512 px microscope image of two HP codes (N = 33, period\n"
            "8 µm, IDs 1 and 2) at known sub-pixel poses — 1 µm/px, Gaussian PSF σ = 1 px,\n"
            "background 600 DN, contrast 2000 DN, shot noise (gain 2 e⁻/DN), read noise\n"
            "8 DN, 12-bit — save it as hpjax_demo.png (16-bit PNG holding 12-bit data), read\n"
            "it back, detect the codes and print true vs measured poses, the errors, the\n"
            "pixel size and the pose of code 2 in the axes of code 1. Needs no data files."
        ),
        epilog="example:\n  hpjax demo --out results --seed 3",
    )
    p.add_argument("--out", type=Path, default=Path("."), metavar="DIR",
                   help="folder for hpjax_demo.png (created if missing)")
    p.add_argument("--seed", type=_integer(0), default=0, help="seed of the image noise")
    p.add_argument("--size", choices=("full", "small"), default="full", help=argparse.SUPPRESS)
    p.set_defaults(func=_cmd_demo)

    # -- detect ----------------------------------------------------------------------------
    p = sub.add_parser(
        "detect", help="find and measure the HP codes in images",
        formatter_class=_Formatter,
        description=(
            "Find every HP code in each image (PNG, JPEG, TIFF, BMP; 8/12/16-bit or float;\n"
            "a folder, a glob pattern or a multi-page TIFF gives several frames) and print\n"
            "one row per marker: file, id, x, y (px), theta (rad), pixel_size (period units\n"
            "per px), x_phys, y_phys, n_modules, polarity, status ('ok' when measured) and\n"
            "quality figures. --period is the codes' dot period (two modules) in physical\n"
            "units: the pixel size is period / measured pixel period."
        ),
        epilog=(
            "examples:\n"
            "  hpjax detect image.png --period 20 --overlay out.png\n"
            "  hpjax detect frames/ --period 15.5 --n-modules 33 --format csv --out poses.csv\n"
            "  hpjax detect cam12bit.tif --period 8 --bits 12 --format json\n"
            "  hpjax detect image.png --period 20 --refine"
        ),
    )
    p.add_argument("images", nargs="+", metavar="IMAGE", help="image file(s), folder or glob")
    p.add_argument("--period", type=_positive, required=True, metavar="P",
                   help="dot period of the codes in physical units (µm)")
    p.add_argument("--n-modules", type=_n_modules, default=None, metavar="N",
                   help="accept only codes of N modules (default: any)")
    p.add_argument("--polarity", choices=("bright", "dark"), default=None,
                   help="search only bright (or dark) dots (default: both)")
    p.add_argument("--format", choices=FORMATS, default=None,
                   help="output format (default: from --out's extension, else table)")
    p.add_argument("--out", type=Path, default=None, metavar="FILE",
                   help="write the results to FILE instead of stdout")
    p.add_argument("--overlay", type=Path, default=None, metavar="PNG",
                   help="draw the markers over the image (one PNG per frame; several frames "
                        "get the frame name appended)")
    p.add_argument("--bits", type=_integer(1, 16), default=None, metavar="B",
                   help="data bits of integer images (12 for 12-bit data in 16-bit files)")
    p.add_argument("--refine", action="store_true",
                   help="refine each marker by maximum likelihood against the renderer "
                        "(fits pose, pixel size, background, contrast and PSF sigma; slower)")
    p.add_argument("--psf", type=_positive, default=1.0, metavar="SIGMA",
                   help="starting PSF sigma (px) for --refine")
    p.set_defaults(func=_cmd_detect)

    # -- track -----------------------------------------------------------------------------
    p = sub.add_parser(
        "track", help="track HP codes through an image sequence into a CSV table",
        formatter_class=_Formatter,
        description=(
            "Track the HP codes of an image sequence: a folder of frames (natural order:\n"
            "frame2 before frame10), a multi-page TIFF, a glob or several image files. The\n"
            "first frame with a code is measured by the full detector; every later frame by\n"
            "the jit-compiled tracker, seeded by the previous poses (a lost code is\n"
            "re-detected on that frame). One row per frame and code, written and flushed as\n"
            "each frame finishes: frame, file, id, x, y (px), theta (rad), pixel_size, x_phys,\n"
            "y_phys (period units), status ('ok' when measured), peak_power, residual_rms,\n"
            "jump (px), detected, and rel_u, rel_v, rel_theta: the pose of the code in the\n"
            "axes of the --reference code. A frame that cannot be read or measured gets a\n"
            "row with its status (unreadable, bad-frame, no-code, jump, signal-lost, …) and\n"
            "the run goes on. At the end: a summary (per-code std over the run, frames with\n"
            "problems) and, with --plot, a PNG of x, y, θ and the relative pose per frame.\n"
            "\n"
            "An interrupted run (Ctrl-C, killed) keeps every finished frame; --resume goes on\n"
            "after the last complete one, restoring the tracker from OUT.resume.json, so the\n"
            "final table equals that of an uninterrupted run."
        ),
        epilog=(
            "examples:\n"
            "  hpjax track frames/ --period 8 --out poses.csv --plot poses.png\n"
            "  hpjax track stack.tif --period 15.5 --bits 12 --reference 3\n"
            "  hpjax track frames/ --period 8 --out poses.csv --resume   # after an interruption"
        ),
    )
    p.add_argument("sources", nargs="+", metavar="SOURCE",
                   help="folder, multi-page TIFF, glob or image file(s), tracked in order")
    p.add_argument("--period", type=_positive, required=True, metavar="P",
                   help="dot period of the codes in physical units (µm)")
    p.add_argument("--out", type=Path, default=Path("poses.csv"), metavar="FILE",
                   help="results table")
    p.add_argument("--format", choices=("csv", "jsonl"), default=None,
                   help="csv, or jsonl (one JSON object per row) (default: jsonl for a .jsonl "
                        "--out, else csv)")
    p.add_argument("--reference", type=_integer(0), default=None, metavar="ID",
                   help="code whose axes the relative poses are given in (default: the "
                        "smallest ID tracked)")
    p.add_argument("--plot", type=Path, default=None, metavar="PNG",
                   help="plot x, y, θ and the relative pose versus frame")
    p.add_argument("--resume", action="store_true",
                   help="continue an interrupted run of the same --out (no duplicated rows)")
    p.add_argument("--overwrite", action="store_true",
                   help="replace an existing --out instead of refusing")
    p.add_argument("--bits", type=_integer(1, 16), default=None, metavar="B",
                   help="data bits of integer images (12 for 12-bit data in 16-bit files)")
    p.add_argument("--n-modules", type=_n_modules, default=None, metavar="N",
                   help="track only codes of N modules (default: the codes found)")
    p.add_argument("--polarity", choices=("bright", "dark"), default=None,
                   help="search only bright (or dark) dots (default: both)")
    p.add_argument("--snapshot", type=_integer(16), default=None, help=argparse.SUPPRESS)
    p.set_defaults(func=_cmd_track)

    # -- render ----------------------------------------------------------------------------
    p = sub.add_parser(
        "render", help="render a synthetic image of HP codes at given poses",
        formatter_class=_Formatter,
        description=(
            "Render one or several HP codes with the differentiable image model (Gaussian\n"
            "PSF, pixel integration, shot/read noise, quantisation) and write a PNG or TIFF\n"
            "(by extension). Give --pose X Y THETA once per code (px, px, rad; default: one\n"
            "code at the image centre) and --id once per code, or once for all. Noise is\n"
            "drawn only with --read-noise > 0 or --gain; --bits 0 writes an unquantised\n"
            "float32 TIFF."
        ),
        epilog=(
            "example:\n"
            "  hpjax render --out scene.png --shape 512 640 --pose 180.3 250.8 0.12 --id 1 \\\n"
            "      --pose 460.6 262.2 -0.43 --id 2 --read-noise 8 --gain 2 --seed 1\n"
            "  hpjax render --out code.tif --bits 0 --format json > truth.json"
        ),
    )
    p.add_argument("--out", type=Path, required=True, metavar="FILE", help=".png, .tif or .tiff")
    p.add_argument("--n-modules", type=_n_modules, default=33, metavar="N",
                   help="modules per side (odd ≥ 17)")
    p.add_argument("--period", type=_positive, default=8.0, metavar="P",
                   help="dot period (physical units, µm)")
    p.add_argument("--id", type=_integer(0), action="append", default=None, dest="ids",
                   metavar="ID", help="marker ID (repeat to pair with each --pose) [0]")
    p.add_argument("--shape", type=_integer(16), nargs=2, default=[512, 512],
                   metavar=("ROWS", "COLS"), help="image size (px)")
    p.add_argument("--pose", type=_number, nargs=3, action="append", default=None,
                   dest="poses", metavar=("X", "Y", "THETA"),
                   help="code centre (px) and angle (rad); repeat for several codes")
    p.add_argument("--pixel-size", type=_positive, default=1.0, metavar="S",
                   help="physical units (µm) per px")
    p.add_argument("--psf", type=_positive, default=1.0, metavar="SIGMA",
                   help="Gaussian PSF σ (px)")
    p.add_argument("--polarity", choices=("bright", "dark"), default="bright",
                   help="bright dots on a dark substrate, or dark dots")
    p.add_argument("--background", type=_number, default=600.0, metavar="DN",
                   help="substrate level")
    p.add_argument("--contrast", type=_positive, default=2000.0, metavar="DN",
                   help="|dot level − substrate level|")
    p.add_argument("--bits", type=_integer(0, 16), default=12, metavar="B",
                   help="quantisation bits (0: float32 TIFF, unquantised)")
    p.add_argument("--read-noise", type=_non_negative, default=0.0, metavar="DN",
                   help="read-noise std (DN)")
    p.add_argument("--gain", type=_positive, default=None, metavar="E_PER_DN",
                   help="electrons per DN: adds shot noise")
    p.add_argument("--seed", type=_integer(0), default=0, help="seed of the noise")
    p.add_argument("--format", choices=("text", "json"), default="text",
                   help="what to print: text, or a JSON object (file, image, camera, noise and "
                        "the true pose of every code) for scripts")
    p.set_defaults(func=_cmd_render)

    # -- export ----------------------------------------------------------------------------
    p = sub.add_parser(
        "export", help="write an HP code as a mask (SVG, GDSII) or a PNG",
        formatter_class=_Formatter,
        description=(
            "Write the layout of one HP code for fabrication or printing: SVG in µm (one\n"
            "square per dot-coloured module), GDSII in µm (needs gdstk: pip install\n"
            "'hpjax[mask]'), or a PNG at --pixels-per-module with a 2-module quiet zone\n"
            "(dark dots on white). The format comes from the extension of --out."
        ),
        epilog=(
            "examples:\n"
            "  hpjax export --n-modules 33 --id 5 --period 8 --out code5.svg\n"
            "  hpjax export --n-modules 37 --id 12 --period 20 --out code12.gds --format json"
        ),
    )
    p.add_argument("--n-modules", type=_n_modules, default=33, metavar="N",
                   help="modules per side (odd ≥ 17)")
    p.add_argument("--id", type=_integer(0), default=0, metavar="ID", dest="marker_id",
                   help="marker ID, 0 … 2**((N−15)/2) − 1")
    p.add_argument("--period", type=_positive, required=True, metavar="P",
                   help="dot period (µm; one module is P/2)")
    p.add_argument("--out", type=Path, required=True, metavar="FILE", help=".svg, .gds or .png")
    p.add_argument("--pixels-per-module", type=_integer(1, 1000), default=10, metavar="K",
                   help="PNG only")
    p.add_argument("--format", choices=("text", "json"), default="text",
                   help="what to print: text, or a JSON object (file, N, ID, ID bits, period, "
                        "side, format) for scripts")
    p.set_defaults(func=_cmd_export)

    # -- study -----------------------------------------------------------------------------
    p = sub.add_parser(
        "study", help="run one of the studies (reproductions of published results)",
        formatter_class=_Formatter,
        description=(
            "Run a study from the studies package: it writes a CSV and a PNG figure into\n"
            "--out and prints a summary. --quick runs a reduced version (seconds to a\n"
            "minute). Without NAME, or with --list, lists the available studies."
        ),
        epilog="examples:\n  hpjax study --list\n  hpjax study calibration --quick --out results",
    )
    p.add_argument("name", nargs="?", metavar="NAME", help="study to run")
    p.add_argument("--list", action="store_true", help="list the studies and exit")
    p.add_argument("--quick", action="store_true", help="reduced run")
    p.add_argument("--out", type=Path, default=Path("."), metavar="DIR",
                   help="folder for the study's files (created if missing)")
    p.add_argument("--devices", type=_integer(1), default=None, metavar="N",
                   help="shard the study over N devices (studies that support it: sizing; "
                        "same numbers as one device); on a CPU, N CPU devices are set up "
                        "(jax_num_cpu_devices)")
    p.set_defaults(func=_cmd_study)
    return parser


# ------------------------------------------------------------------------------------------
# entry point
# ------------------------------------------------------------------------------------------
def _one_line(err) -> str:
    if isinstance(err, OSError) and err.strerror and err.filename:
        text = f"{err.strerror}: '{err.filename}'"
    else:
        text = str(err)
    text = " ".join(text.split()) or type(err).__name__
    return text if len(text) <= 300 else text[:297] + "..."


def main(argv: list[str] | None = None) -> int:
    """Run the ``hpjax`` command with ``argv`` (default ``sys.argv[1:]``); returns the exit
    status (0 success, 2 user error)."""
    parser = _build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as stop:  # --help, --version, usage errors
        return stop.code if isinstance(stop.code, int) else (0 if stop.code is None else 2)
    if args.command is None:
        parser.print_help()
        return 0
    import jax

    jax.config.update("jax_enable_x64", True)  # float64 accuracy (stated in --help)
    try:
        return int(args.func(args) or 0)
    except (UserError, ValueError, OSError) as err:  # ImageReadError is a ValueError
        print(f"{PROG}: error: {_one_line(err)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"{PROG}: interrupted", file=sys.stderr)
        return 130


def _check_output(path: Path | None, what: str) -> None:
    """UserError now (before any long computation) when ``path`` cannot be written."""
    if path is None:
        return
    if path.is_dir():
        raise UserError(f"{what} '{path}' is a folder; give a file name")
    parent = path.parent if str(path.parent) else Path(".")
    if not parent.is_dir():
        raise UserError(f"cannot write {what} '{path}': folder '{parent}' does not exist")


# ------------------------------------------------------------------------------------------
# demo
# ------------------------------------------------------------------------------------------
def _angle_diff(a: float, b: float) -> float:
    return math.remainder(a - b, 2 * math.pi)


def _cmd_demo(args) -> int:
    import jax
    import numpy as np

    import hpjax
    from hpjax.io import read_image, write_image

    small = args.size == "small"
    shape = DEMO_SMALL["shape"] if small else DEMO_SHAPE
    period = DEMO_SMALL["period"] if small else DEMO_PERIOD
    truth_poses = DEMO_SMALL["poses"] if small else DEMO_POSES
    cam = DEMO_CAMERA
    codes = [hpjax.HPCode(DEMO_N, period, i) for i in DEMO_IDS]
    poses = [hpjax.Pose(*p) for p in truth_poses]
    camera = hpjax.Camera(shape, **cam)
    args.out.mkdir(parents=True, exist_ok=True)
    path = args.out / "hpjax_demo.png"

    print(f"hpjax {hpjax.__version__} demo: two HP codes (N = {DEMO_N}, period {period:g} µm, "
          f"IDs {DEMO_IDS[0]} and {DEMO_IDS[1]}) on a {shape[1]}×{shape[0]} px image")
    print(f"  camera: {cam['pixel_size']:g} µm/px, PSF σ {cam['psf_sigma']:g} px, background "
          f"{cam['background']:g} DN, contrast {cam['contrast']:g} DN, {cam['bits']}-bit")
    print(f"  noise: shot (gain {cam['gain']:g} e⁻/DN) + read {cam['read_noise']:g} DN, "
          f"seed {args.seed}; JAX float64 on {jax.devices()[0].platform}")
    t = time.perf_counter()
    image = np.asarray(hpjax.render_image(codes, poses, camera, key=jax.random.key(args.seed)))
    t_render = time.perf_counter() - t
    write_image(path, image, bits=cam["bits"])
    print(f"  rendered in {t_render:.1f} s (first call, includes JIT compilation); wrote "
          f"{path} (16-bit PNG holding {cam['bits']}-bit data)")

    image = read_image(path, bits=cam["bits"])
    t = time.perf_counter()
    markers = hpjax.detect(image, period=period, n_modules=DEMO_N)
    t_first = time.perf_counter() - t
    t = time.perf_counter()
    hpjax.detect(image, period=period, n_modules=DEMO_N)
    t_again = time.perf_counter() - t
    print(f"  read it back and ran detect(period={period:g}): {len(markers)} markers in "
          f"{t_first:.1f} s (first call, compiling), {t_again:.2f} s the second time")
    print()

    found = {}
    for m in markers:
        if m.ok and m.id in DEMO_IDS and m.id not in found:
            found[m.id] = m
    if len(found) < len(DEMO_IDS):
        missing = [i for i in DEMO_IDS if i not in found]
        print(f"{PROG} demo: code(s) {missing} not measured; found {markers}", file=sys.stderr)
        return 1
    t = time.perf_counter()
    bounds = {}
    for code, truth in zip(codes, truth_poses, strict=True):
        # Cramér–Rao bound of each code alone on a crop around it (the other code is far away)
        half = int(math.ceil(code.size / cam["pixel_size"] * 0.75)) + 4
        crop = hpjax.Camera((2 * half, 2 * half), **cam)
        local = hpjax.Pose(truth[0] - round(truth[0]) + half, truth[1] - round(truth[1]) + half,
                           truth[2])
        bound = hpjax.crlb(code, local, crop)
        bounds[code.marker_id] = [float(bound.x), float(bound.y), float(bound.theta),
                                  float(bound.pixel_size)]
    print(f"  Cramér–Rao bounds (hpjax.crlb) computed in {time.perf_counter() - t:.1f} s")
    print()
    print(f"  {'id':>2}  {'':12} {'true':>13} {'measured':>15} {'error':>16} {'CRLB σ':>10}"
          f" {'error/σ':>8}")
    s = cam["pixel_size"]
    for marker_id, truth in zip(DEMO_IDS, truth_poses, strict=True):
        m = found[marker_id]
        sx, sy, sth, ss = bounds[marker_id]
        x, y, th = float(m.pose.x), float(m.pose.y), float(m.pose.theta)
        for label, a, b, err, sigma, unit, efmt, sfmt in (
            ("x (px)", f"{truth[0]:13.5f}", f"{x:15.7f}", x - truth[0], sx, "px", "+13.2e",
             "10.2e"),
            ("y (px)", f"{truth[1]:13.5f}", f"{y:15.7f}", y - truth[1], sy, "px", "+13.2e",
             "10.2e"),
            ("θ (rad)", f"{truth[2]:13.7f}", f"{th:15.9f}", _angle_diff(th, truth[2]) * 1e6,
             sth * 1e6, "µrad", "+13.3f", "10.3f"),
            ("pixel size", f"{s:13.6f}", f"{m.pixel_size:15.9f}", m.pixel_size - s, ss,
             "µm/px", "+13.2e", "10.2e"),
        ):
            first = f"{marker_id:>2}" if label == "x (px)" else ""
            print(f"  {first:>2}  {label:12} {a} {b} {err:{efmt}} {unit:5} {sigma:{sfmt}} "
                  f"{abs(err) / sigma:8.2f}")

    true_markers = [SimpleNamespace(pose=p, pixel_size=cam["pixel_size"]) for p in poses]
    rel_true = hpjax.relative_pose(*true_markers)
    rel = hpjax.relative_pose(found[DEMO_IDS[0]], found[DEMO_IDS[1]])
    print()
    print(f"  pose of code {DEMO_IDS[1]} in the axes of code {DEMO_IDS[0]} "
          "(physical units, from the measured pixel size):")
    rows = (("u (µm)", float(rel_true.x), float(rel.x), float(rel.x - rel_true.x), "µm"),
            ("v (µm)", float(rel_true.y), float(rel.y), float(rel.y - rel_true.y), "µm"))
    for label, a, b, err, unit in rows:
        print(f"      {label:12} {a:13.6f} {b:15.8f} {err:+13.4f} {unit}")
    a, b = float(rel_true.theta), float(rel.theta)
    print(f"      {'θ (mrad)':12} {a * 1e3:13.6f} {b * 1e3:15.8f} "
          f"{_angle_diff(b, a) * 1e6:+13.4f} µrad")
    print()
    print(f"  next: hpjax detect {path} --period {period:g} --overlay overlay.png")
    return 0


# ------------------------------------------------------------------------------------------
# detect
# ------------------------------------------------------------------------------------------
def _clean(value):
    """JSON/CSV-safe Python value: NaN and ±inf become None, numpy scalars Python numbers."""
    if isinstance(value, bool) or value is None or isinstance(value, str):
        return value
    if isinstance(value, int):
        return int(value)
    if isinstance(value, float):
        return float(value) if math.isfinite(value) else None
    if hasattr(value, "item") and getattr(value, "ndim", 1) == 0:
        return _clean(value.item())
    if hasattr(value, "tolist"):
        return _clean(value.tolist())
    if isinstance(value, (list, tuple)):
        return [_clean(v) for v in value]
    if isinstance(value, dict):
        return {str(k): _clean(v) for k, v in value.items()}
    return str(value)


def _columns(rows: list[dict]) -> list[str]:
    names = list(LEADING_COLUMNS)
    for r in rows:
        names.extend(k for k in r if k not in names)
    return names


def _csv_text(rows: list[dict]) -> str:
    import io

    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    names = _columns(rows)
    writer.writerow(names)
    for r in rows:
        cells = []
        for k in names:
            v = r.get(k)
            cells.append("" if v is None else repr(v) if isinstance(v, float)
                         else json.dumps(v) if isinstance(v, (list, dict)) else str(v))
        writer.writerow(cells)
    return buffer.getvalue()


def _table_text(rows: list[dict]) -> str:
    width = max([len("file")] + [len(str(r["file"])) for r in rows])
    head = (f"{'file':<{width}}  {'id':>4}  {'status':<12} {'x (px)':>13} {'y (px)':>13} "
            f"{'θ (rad)':>12} {'pixel size':>12} {'N':>3}  polarity")
    lines = [head]
    def num(r, key, fmt):
        v = r.get(key)
        return format(v, fmt) if isinstance(v, (int, float)) else "-"

    for r in rows:
        lines.append(
            f"{str(r['file']):<{width}}  {r['id']:>4}  {r['status']:<12} {num(r, 'x', '13.5f')} "
            f"{num(r, 'y', '13.5f')} {num(r, 'theta', '12.7f')} {num(r, 'pixel_size', '12.7f')} "
            f"{r['n_modules']:>3}  {r['polarity']}")
    return "\n".join(lines) + "\n"


def _overlay_paths(base: Path, names: list[str]) -> list[Path]:
    if len(names) == 1:
        return [base]
    out = []
    for k, name in enumerate(names):
        stem = re.sub(r"[^A-Za-z0-9._-]+", "_", Path(name.replace("#", "_p")).name)
        out.append(base.with_name(f"{base.stem}_{k:03d}_{Path(stem).stem}{base.suffix or '.png'}"))
    return out


def _draw_overlay(path: Path, image, markers, title: str) -> None:
    """PNG of the image with each marker's centre, u (red) and v (green) axes, outline, ID."""
    import numpy as np
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    rows, cols = image.shape[:2]
    width_px = min(max(cols, 800), 1600)
    scale = width_px / cols
    dpi = 100
    fig = Figure(figsize=(cols * scale / dpi, rows * scale / dpi), dpi=dpi)
    FigureCanvasAgg(fig)
    ax = fig.add_axes((0, 0, 1, 1))
    finite = image[np.isfinite(image)]
    lo, hi = np.percentile(finite, (0.5, 99.5)) if finite.size else (0.0, 1.0)
    ax.imshow(image, cmap="gray", vmin=lo, vmax=hi if hi > lo else lo + 1,
              interpolation="nearest")
    for m in markers:
        x, y, th = float(m.pose.x), float(m.pose.y), float(m.pose.theta)
        module = m.period / m.pixel_size / 2  # px per module
        c, s = math.cos(th), math.sin(th)
        arm = 8 * module
        half = m.n_modules / 2 * module
        ok = m.status == "ok"
        corners = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1], [-1, -1]], float) * half
        cx = x + c * corners[:, 0] - s * corners[:, 1]
        cy = y + s * corners[:, 0] + c * corners[:, 1]
        ax.plot(cx, cy, "-", color="cyan" if ok else "orange", lw=1.0)
        ax.annotate("", xy=(x + c * arm, y + s * arm), xytext=(x, y),
                    arrowprops=dict(arrowstyle="-|>", color="red", lw=2))
        ax.annotate("", xy=(x - s * arm, y + c * arm), xytext=(x, y),
                    arrowprops=dict(arrowstyle="-|>", color="lime", lw=2))
        ax.plot([x], [y], "+", color="yellow", ms=12, mew=2)
        label = f"ID {m.id}  {m.status}" + (f"\n({x:.3f}, {y:.3f})" if ok else "")
        ax.text(x, float(cy.min()) - 0.5 * module, label, color="yellow", fontsize=9,
                ha="center", va="bottom",
                bbox=dict(facecolor="black", alpha=0.6, edgecolor="none", pad=2))
    ax.text(4, 4, title, color="white", fontsize=9, ha="left", va="top",
            bbox=dict(facecolor="black", alpha=0.6, edgecolor="none", pad=2))
    ax.set_xlim(-0.5, cols - 0.5)
    ax.set_ylim(rows - 0.5, -0.5)
    ax.set_axis_off()
    fig.savefig(path, dpi=dpi)


def _refine_markers(image, markers, psf_sigma):
    """``hpjax.refine`` with a camera whose read noise is estimated from the image itself."""
    import numpy as np

    import hpjax
    from hpjax.estimate._detect import as_gray_image
    from hpjax.estimate._finders import noise_to_range

    img = as_gray_image(image)
    lo, hi = np.percentile(img, [1, 99])
    noise = noise_to_range(img) * (hi - lo)
    ok = [m for m in markers if m.ok]
    if not ok:
        return markers
    cam = hpjax.Camera(img.shape, pixel_size=ok[0].pixel_size, psf_sigma=psf_sigma,
                       polarity=ok[0].polarity, read_noise=noise if noise > 0 else 1.0)
    return hpjax.refine(img, markers, cam)


def _cmd_detect(args) -> int:
    import hpjax
    from hpjax.io import iter_frames, write_csv, write_json

    fmt = args.format
    if fmt is None:
        ext = args.out.suffix.lower() if args.out is not None else ""
        fmt = {".csv": "csv", ".json": "json"}.get(ext, "table")
    if args.overlay is not None and args.overlay.suffix.lower() != ".png":
        raise UserError(f"--overlay writes a PNG, not '{args.overlay.name}'")
    _check_output(args.out, "--out")
    _check_output(args.overlay, "--overlay")
    data_on_stdout = args.out is None and fmt != "table"
    info = sys.stderr if data_on_stdout else sys.stdout

    frames = []
    for source in args.images:
        frames.extend(iter_frames(source, bits=args.bits))
    results = []
    t0 = time.perf_counter()
    for frame in frames:
        markers = hpjax.detect(frame.image, period=args.period, n_modules=args.n_modules,
                               polarity=args.polarity)
        if args.refine and markers:
            markers = _refine_markers(frame.image, markers, args.psf)
        results.append((frame, markers))
    elapsed = time.perf_counter() - t0
    rows = [{"file": frame.file, **m.as_dict()} for frame, markers in results for m in markers]
    rows = [_clean(r) for r in rows]
    for frame, markers in results:
        if not markers and args.overlay is None:  # with --overlay, the error says it
            print(f"{PROG}: no HP code found in '{frame.file}' (period {args.period:g}"
                  + (f", N = {args.n_modules}" if args.n_modules else "") + ")",
                  file=sys.stderr)

    if fmt == "json":
        text = json.dumps(rows, indent=2, allow_nan=False, ensure_ascii=False) + "\n"
    elif fmt == "csv":
        text = _csv_text(rows)
    else:
        text = _table_text(rows)
    if args.out is None:
        sys.stdout.write(text)
    else:
        if fmt == "csv":
            write_csv(args.out, rows, fieldnames=_columns(rows))
        elif fmt == "json":
            write_json(args.out, rows)
        else:
            args.out.write_text(text, encoding="utf-8")
        print(f"wrote {len(rows)} markers from {len(frames)} image(s) to {args.out} "
              f"({fmt}; detect took {elapsed:.1f} s)", file=info)

    if args.overlay is not None:
        empty = [frame.file for frame, markers in results if not markers]
        paths = _overlay_paths(args.overlay, [frame.file for frame, _ in results])
        for (frame, markers), path in zip(results, paths, strict=True):
            if markers:
                title = f"{Path(frame.file).name}: {len(markers)} marker(s), period {args.period:g}"
                _draw_overlay(path, frame.image, markers, title)
                print(f"wrote overlay {path}", file=info)
        if empty:
            more = f" and {len(empty) - 1} other image(s)" if len(empty) > 1 else ""
            raise UserError(
                f"no HP code found in '{empty[0]}'{more} with --period {args.period:g}: no "
                "overlay written for it (check --period, --polarity, --n-modules)")
    return 0


# ------------------------------------------------------------------------------------------
# track
# ------------------------------------------------------------------------------------------
def _cmd_track(args) -> int:
    from hpjax._track_run import TrackingRun, checkpoint_path, plot_rows, read_rows, summarize

    fmt = args.format or ("jsonl" if args.out.suffix.lower() == ".jsonl" else "csv")
    _check_output(args.out, "--out")
    _check_output(args.plot, "--plot")
    if args.plot is not None and args.plot.suffix.lower() != ".png":
        raise UserError(f"--plot writes a PNG, not '{args.plot.name}'")
    if args.resume and args.overwrite:
        raise UserError("--resume and --overwrite exclude each other")
    if args.out.exists() and not (args.resume or args.overwrite):
        raise UserError(f"'{args.out}' exists: add --resume to continue that run or "
                        "--overwrite to replace it")
    job = TrackingRun(args.sources, args.period, args.out, fmt=fmt, reference=args.reference,
                      n_modules=args.n_modules, polarity=args.polarity, bits=args.bits,
                      snapshot=args.snapshot, resume=args.resume)
    if job.resumed:
        print(f"resuming {args.out} at frame {job.start} of {job.n_frames} "
              f"({job.rows_written} rows kept)")
    for note in job.notes:
        print(f"  note: {note}")
    try:
        report = job.run(progress=True)
    except KeyboardInterrupt:
        where = (f"after frame {job.last_frame}" if job.last_frame >= 0
                 else "before the first frame")
        print(f"{PROG}: interrupted {where}: {job.rows_written} rows kept in {args.out}; "
              "continue with the same command and --resume", file=sys.stderr)
        return 130
    rows = read_rows(args.out, fmt)
    summary = summarize(rows)
    names = " ".join(args.sources)
    if report.frames_done == 0:
        print(f"nothing to track: all {job.n_frames} frames of {names} are in {args.out}")
    else:
        print(f"tracked frames {report.first_frame}…{report.last_frame} of {names} in "
              f"{report.elapsed:.1f} s ({report.fps:.2f} frames/s, the first frame compiles); "
              f"wrote {args.out} ({fmt}; checkpoint {checkpoint_path(args.out).name})")
    print(summary.text())
    if not any(m.n_ok for m in summary.markers):
        raise UserError(f"no HP code found in any of the {job.n_frames} frame(s) of {names} "
                        f"with --period {args.period:g} (check --period, --polarity, "
                        "--n-modules)")
    if args.plot is not None:
        plot_rows(rows, args.plot, title=f"hpjax track {names} (period {args.period:g})")
        print(f"wrote plot {args.plot}")
    return 0


# ------------------------------------------------------------------------------------------
# render
# ------------------------------------------------------------------------------------------
def _cmd_render(args) -> int:
    import jax
    import numpy as np

    import hpjax
    from hpjax.io import write_image

    ext = args.out.suffix.lower()
    if ext not in (".png", ".tif", ".tiff"):
        raise UserError(f"--out must be a .png, .tif or .tiff file, not '{args.out.name}'")
    if args.bits == 0 and ext == ".png":
        raise UserError("--bits 0 (unquantised float) needs a .tif/.tiff output; a PNG needs "
                        "--bits 1…16")
    _check_output(args.out, "--out")
    rows, cols = args.shape
    poses = args.poses or [[(cols - 1) / 2, (rows - 1) / 2, 0.0]]
    ids = args.ids or [0]
    if len(ids) == 1:
        ids = ids * len(poses)
    if len(ids) != len(poses):
        raise UserError(f"got {len(ids)} --id for {len(poses)} --pose: give one --id per "
                        "--pose, or a single --id for all")
    codes = [hpjax.HPCode(args.n_modules, args.period, i) for i in ids]  # validates the IDs
    noisy = args.read_noise > 0 or args.gain is not None
    bits = args.bits or None
    camera = hpjax.Camera(
        (rows, cols), pixel_size=args.pixel_size, psf_sigma=args.psf, polarity=args.polarity,
        background=args.background, contrast=args.contrast, gain=args.gain,
        read_noise=args.read_noise, bits=bits)
    if bits is not None:
        top = args.background + (args.contrast if args.polarity == "bright" else 0.0)
        low = args.background - (args.contrast if args.polarity == "dark" else 0.0)
        if top > 2**bits - 1 or low < 0:
            print(f"{PROG}: warning: levels {low:g}…{top:g} DN leave the {bits}-bit range "
                  f"0…{2**bits - 1}: the image clips", file=sys.stderr)
    key = jax.random.key(args.seed) if noisy else None
    t = time.perf_counter()
    image = np.asarray(hpjax.render_image(codes, [hpjax.Pose(*p) for p in poses], camera, key=key))
    elapsed = time.perf_counter() - t
    if bits is None:
        write_image(args.out, image.astype(np.float32))
    else:
        write_image(args.out, image, bits=bits)
    if args.format == "json":
        print(json.dumps(_render_json(args, codes, poses, bits, noisy, elapsed), indent=2,
                         ensure_ascii=False))
        return 0
    noise = "noise-free"
    if noisy:
        parts = ([f"shot (gain {args.gain:g} e⁻/DN)"] if args.gain is not None else []) + (
            [f"read {args.read_noise:g} DN"] if args.read_noise > 0 else [])
        noise = " + ".join(parts) + f" noise, seed {args.seed}"
    depth = f"{bits}-bit" if bits is not None else "float32"
    print(f"wrote {args.out}: {cols}×{rows} px, {depth}, {noise}, rendered in {elapsed:.1f} s")
    print(f"  camera: {args.pixel_size:g} µm/px, PSF σ {args.psf:g} px, {args.polarity} dots, "
          f"background {args.background:g} DN, contrast {args.contrast:g} DN")
    half = codes[0].size / 2 / args.pixel_size * math.sqrt(2)
    for code, (x, y, th) in zip(codes, poses, strict=True):
        inside = half <= x <= cols - 1 - half and half <= y <= rows - 1 - half
        note = "" if inside else "  (may extend past the border)"
        print(f"  code N = {code.n_modules}, period {code.period:g} µm, ID {code.marker_id}: "
              f"x {x:.6f} px, y {y:.6f} px, θ {th:.8f} rad{note}")
    return 0


def _render_json(args, codes, poses, bits, noisy, elapsed) -> dict:
    """What ``hpjax render`` wrote, with the true pose of every code (px, rad, µm)."""
    rows, cols = args.shape
    return {
        "file": str(args.out),
        "shape": [rows, cols],
        "dtype": "float32" if bits is None else ("uint8" if bits <= 8 else "uint16"),
        "bits": bits,
        "camera": {"pixel_size": args.pixel_size, "psf_sigma": args.psf,
                   "polarity": args.polarity, "background": args.background,
                   "contrast": args.contrast},
        "noise": {"seed": args.seed if noisy else None, "gain": args.gain,
                  "read_noise": args.read_noise},
        "codes": [{"id": c.marker_id, "n_modules": c.n_modules, "period": c.period,
                   "x": float(x), "y": float(y), "theta": float(th),
                   "pixel_size": args.pixel_size, "x_phys": float(x) * args.pixel_size,
                   "y_phys": float(y) * args.pixel_size}
                  for c, (x, y, th) in zip(codes, poses, strict=True)],
        "seconds": round(elapsed, 3),
    }


# ------------------------------------------------------------------------------------------
# export
# ------------------------------------------------------------------------------------------
def _cmd_export(args) -> int:
    import hpjax

    ext = args.out.suffix.lower()
    if ext not in EXPORT_FORMATS:
        raise UserError(f"--out must end in {', '.join(EXPORT_FORMATS)}, not '{args.out.name}'")
    _check_output(args.out, "--out")
    code = hpjax.HPCode(args.n_modules, args.period, args.marker_id)
    if ext == ".svg":
        hpjax.mask.code_to_svg(code, args.out)
        what = "SVG in µm"
    elif ext == ".gds":
        try:
            hpjax.mask.code_to_gds(code, args.out)
        except ImportError as err:
            raise UserError(_one_line(err)) from None
        what = "GDSII, 1 µm units"
    else:
        code.to_png(args.out, pixels_per_module=args.pixels_per_module)
        side = (code.n_modules + 4) * args.pixels_per_module
        what = f"PNG {side}×{side} px, {args.pixels_per_module} px/module, 2-module quiet zone"
    if args.format == "json":
        print(json.dumps({"file": str(args.out), "format": ext[1:], "n_modules": code.n_modules,
                          "id": code.marker_id, "id_bits": code.id_bits, "period": code.period,
                          "module": code.period / 2, "side": code.size, "unit": "µm",
                          "description": what}, indent=2, ensure_ascii=False))
        return 0
    print(f"wrote {args.out}: HP code N = {code.n_modules}, ID {code.marker_id} "
          f"({code.id_bits} ID bits), period {code.period:g} µm, side {code.size:g} µm ({what})")
    return 0


# ------------------------------------------------------------------------------------------
# study
# ------------------------------------------------------------------------------------------
def _studies() -> dict[str, str]:
    """Available studies: name → first line of the module docstring (modules of the
    ``studies`` package with a top-level ``main``), read without importing them."""
    spec = importlib.util.find_spec("hpjax_studies")
    if spec is None or not spec.submodule_search_locations:
        raise UserError("the 'hpjax_studies' package is not installed (pip install the hpjax "
                        "project, not only the hpjax package)")
    found = {}
    for info in pkgutil.iter_modules(spec.submodule_search_locations):
        if info.name.startswith("_") or info.ispkg:
            continue
        sub = importlib.util.find_spec(f"hpjax_studies.{info.name}")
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


def _cmd_study(args) -> int:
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
    module = importlib.import_module(f"hpjax_studies.{args.name}")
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
