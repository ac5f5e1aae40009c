"""``hpjax track``: track HP codes through an image sequence into a CSV / JSON-lines table."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from ._common import (
    EXIT_FAILED,
    EXIT_INTERRUPTED,
    PROG,
    Formatter,
    UserError,
    add_search_options,
    check_outputs,
    input_files,
    integer,
)


def add_parser(sub) -> None:
    p = sub.add_parser(
        "track", help="track HP codes through an image sequence into a CSV table",
        formatter_class=Formatter,
        description=(
            "Track the HP codes of an image sequence: a folder of frames (natural order:\n"
            "frame2 before frame10), a multi-page TIFF, a glob or several image files. The\n"
            "first frame with a code is measured by the full detector; every later frame by\n"
            "the jit-compiled tracker, seeded by the previous poses (a lost code is\n"
            "re-detected on that frame). One row per frame and code, written and flushed as\n"
            "each frame finishes: frame, file, id, x, y (px), theta (rad), pixel_size (µm/px:\n"
            "the unit of --period per px), x_phys, y_phys (µm), status ('ok' when measured),\n"
            "peak_power, residual_rms (rad), jump (px), detected, and rel_u, rel_v (µm),\n"
            "rel_theta (rad): the pose of the code in the axes of the --reference code. A frame\n"
            "that cannot be read or measured gets a row with its status (unreadable, bad-frame,\n"
            "no-code, jump, signal-lost, …) and the run goes on. At the end: a summary\n"
            "(per-code std over the run, frames with problems) and, with --plot, a PNG of x,\n"
            "y, θ and the relative pose per frame. Exit status 0 when every frame was measured,\n"
            "1 when some frames have a problem status.\n"
            "\n"
            "An interrupted run (Ctrl-C, killed) keeps every finished frame; --resume goes on\n"
            "after the last complete one, restoring the tracker from OUT.resume.json, so the\n"
            "final table equals that of an uninterrupted run. A run stopped before its first\n"
            "frame finished left nothing to keep: the same command simply starts again."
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
    add_search_options(p, what="track")
    p.add_argument("--out", type=Path, default=Path("poses.csv"), metavar="FILE",
                   help="results table")
    p.add_argument("--format", choices=("csv", "jsonl"), default=None,
                   help="csv, or jsonl (one JSON object per row) (default: jsonl for a .jsonl "
                        "--out, else csv)")
    p.add_argument("--reference", type=integer(0), default=None, metavar="ID",
                   help="code whose axes the relative poses are given in (default: the "
                        "smallest ID tracked)")
    p.add_argument("--plot", type=Path, default=None, metavar="PNG",
                   help="plot x, y, θ and the relative pose versus frame")
    p.add_argument("--resume", action="store_true",
                   help="continue an interrupted run of the same --out (no duplicated rows)")
    p.add_argument("--overwrite", action="store_true",
                   help="replace an existing --out (and --plot) instead of refusing")
    p.add_argument("--snapshot", type=integer(16, 4096), default=None, help=argparse.SUPPRESS)
    p.set_defaults(func=run)


def _check(args, fmt: str) -> bool:
    """Checks the options and outputs; True when ``--out`` is left from a run stopped before
    its first frame (it is then started again)."""
    from ._track_run import checkpoint_path, holds_no_frame

    if args.plot is not None and args.plot.suffix.lower() != ".png":
        raise UserError(f"--plot writes a PNG, not '{args.plot.name}'")
    if args.resume and args.overwrite:
        raise UserError("--resume and --overwrite exclude each other")
    inputs = input_files(args.sources)
    restart = (args.out.exists() and not (args.resume or args.overwrite)
               and holds_no_frame(args.out, fmt))
    keep = args.resume or args.overwrite or restart
    check_outputs([("--out", args.out)], inputs, overwrite=keep,
                  hint="add --resume to continue that run or --overwrite to replace it")
    check_outputs([("--plot", args.plot)], inputs, overwrite=args.overwrite or args.resume)
    check_outputs([("the checkpoint", checkpoint_path(args.out))], inputs, overwrite=True)
    if args.plot is not None and args.plot.resolve() == args.out.resolve():
        raise UserError(f"--plot '{args.plot}' is also --out: give two different files")
    return restart


def run(args) -> int:
    from ._track_run import TrackingRun, checkpoint_path
    from ._track_summary import summarize

    fmt = args.format or ("jsonl" if args.out.suffix.lower() == ".jsonl" else "csv")
    restart = _check(args, fmt)
    job = TrackingRun(args.sources, args.period, args.out, fmt=fmt, reference=args.reference,
                      n_modules=args.n_modules, polarity=args.polarity, bits=args.bits,
                      snapshot=args.snapshot, resume=args.resume)
    if restart:
        print(f"starting again: {args.out} holds no finished frame (a run stopped during its "
              "first frame)")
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
        return EXIT_INTERRUPTED
    summary = summarize(job.rows)
    names = " ".join(args.sources)
    if report.frames_done == 0:
        print(f"nothing to track: all {job.n_frames} frames of {names} are in {args.out}")
    else:
        print(f"tracked frames {report.first_frame}…{report.last_frame} of {names} in "
              f"{report.elapsed:.1f} s ({report.fps:.2f} frames/s, the first frame compiles "
              f"unless cached); wrote {args.out} ({fmt}; checkpoint "
              f"{checkpoint_path(args.out).name})")
    print(summary.text())
    if args.plot is not None:
        from hpjax.plot import track_rows

        track_rows(job.rows, title=f"hpjax track {names} (period {args.period:g})").savefig(
            args.plot)
        print(f"wrote plot {args.plot}")
    if job.rows and all(r["status"] == "unreadable" for r in job.rows):
        raise UserError(f"none of the {job.n_frames} frame(s) could be read: "
                        f"{job.rows[0]['note']}")
    if not any(m.n_ok for m in summary.markers):
        print(f"{PROG}: no HP code found in any of the {job.n_frames} frame(s) of {names} with "
              f"--period {args.period:g} (check --period, --polarity, --n-modules)",
              file=sys.stderr)
        return EXIT_FAILED
    if summary.problems:
        print(f"{PROG}: {len(summary.problems)} of {summary.n_frames} frame(s) with a problem "
              "status (see the summary)", file=sys.stderr)
        return EXIT_FAILED
    return 0
