"""``hpjax detect``: find and measure the HP codes in images, one row per marker."""

from __future__ import annotations

import re
import sys
import time
from pathlib import Path

from ._common import (
    EXIT_FAILED,
    PROG,
    Formatter,
    UserError,
    add_overwrite_option,
    add_search_options,
    check_outputs,
    info_stream,
    input_files,
    positive,
)

FORMATS = ("table", "csv", "json", "jsonl")
LEADING_COLUMNS = ("file", "id", "x", "y", "theta", "pixel_size", "x_phys", "y_phys",
                   "n_modules", "polarity", "status", "note")
INT_COLUMNS = ("id", "n_modules", "snapshot")
PREVIEW_SIDE = 1600  # px: longer side of a --preview overlay


def add_parser(sub) -> None:
    p = sub.add_parser(
        "detect", help="find and measure the HP codes in images",
        formatter_class=Formatter,
        description=(
            "Find every HP code in each image (PNG, JPEG, TIFF, BMP; 8/12/16-bit or float;\n"
            "a folder, a glob pattern or a multi-page TIFF gives several frames) and print\n"
            "one row per marker: file, id, x, y (px), theta (rad), pixel_size (µm/px: the\n"
            "unit of --period per px), x_phys, y_phys (µm), n_modules, polarity, status ('ok'\n"
            "when measured), note and quality figures (peak_power: fraction of the spectral\n"
            "energy in the lattice peaks; residual_rms: rad; pixel_period, period_u, period_v:\n"
            "px; theta_u, theta_v, non_orthogonality: rad; snapshot: px). An image without a\n"
            "measured code gets one row with status 'no-code', an unreadable one 'unreadable'\n"
            "(the reason in note); the other images are still measured. --period is the codes'\n"
            "dot period (two modules) in physical units: pixel size = period / pixel period.\n"
            "Exit status 0 when every image has a measured code, 1 when some have not."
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
    add_search_options(p)
    p.add_argument("--format", choices=FORMATS, default=None,
                   help="output format (default: from --out's extension, else table)")
    p.add_argument("--out", type=Path, default=None, metavar="FILE",
                   help="write the results to FILE instead of stdout")
    p.add_argument("--overlay", type=Path, default=None, metavar="PNG",
                   help="draw the markers over each image at full resolution (one PNG per "
                        "frame; several frames get the frame name appended)")
    p.add_argument("--preview", action="store_true",
                   help=f"with --overlay, also write NAME_preview.png, at most {PREVIEW_SIDE} "
                        "px wide")
    add_overwrite_option(p)
    p.add_argument("--refine", action="store_true",
                   help="refine each marker by maximum likelihood against the renderer "
                        "(fits pose, pixel size, background, contrast and PSF sigma; slower)")
    p.add_argument("--psf", type=positive(1e4), default=1.0, metavar="SIGMA",
                   help="starting PSF sigma (px) for --refine")
    p.set_defaults(func=run)


# -- inputs and outputs ------------------------------------------------------------------------


def _frame_names(sources) -> list[str]:
    """The name of every frame the sources give (as iter_frames names them), without decoding."""
    from hpjax.io import count_frames, image_files

    names = []
    for source in sources:
        try:
            files = image_files(source)
        except ValueError:
            names.append(str(source))
            continue
        for f in files:
            try:
                n = count_frames(f, errors="keep")
            except ValueError:  # unreadable: one (bad) frame
                n = 1
            names.extend([str(f)] if n == 1 else [f"{f}#{k}" for k in range(n)])
    return names


def overlay_paths(base: Path, names: list[str]) -> list[Path]:
    """One overlay file per frame: ``base`` for one frame, else ``base_000_name.png``, …"""
    if len(names) == 1:
        return [base]
    out = []
    for k, name in enumerate(names):
        stem = re.sub(r"[^A-Za-z0-9._-]+", "_", Path(name.replace("#", "_p")).name)
        out.append(base.with_name(f"{base.stem}_{k:03d}_{Path(stem).stem}{base.suffix}"))
    return out


def _preview_path(path: Path) -> Path:
    return path.with_name(f"{path.stem}_preview{path.suffix}")


def _frames(sources, bits):
    """Every frame of the sources, decoded one at a time; a source that cannot be resolved is
    one unreadable frame."""
    from hpjax.io import Frame, iter_frames

    index = 0
    for source in sources:
        try:
            frames = iter_frames(source, bits=bits, errors="keep")
        except ValueError as err:
            yield Frame(index, str(source), None, str(err))
            index += 1
            continue
        for fr in frames:
            out = Frame(index, fr.file, fr.image, fr.error)
            del fr  # nothing here holds a frame while the next one is decoded
            yield out
            del out
            index += 1


# -- measuring ---------------------------------------------------------------------------------


def _refine(image, markers, psf_sigma):
    """``hpjax.refine`` of the ok markers with a camera whose noise (read noise, gain where
    measurable) is estimated from the image itself (:func:`hpjax.estimate_noise`), plus the
    quantisation noise (1/√12 DN) of an integer image."""
    from hpjax.estimate._last_step import refine_measured

    return refine_measured(image, markers, True, psf_sigma=psf_sigma)


def _row(file: str, marker) -> dict:
    row = {"file": file, **marker.as_dict()}
    for k in INT_COLUMNS:
        v = row.get(k)
        if isinstance(v, float) and v.is_integer():
            row[k] = int(v)
    return row


def _measure(frame, args) -> tuple[list, list[dict]]:
    """The markers and rows of one frame; a status row when nothing was measured."""
    import hpjax

    if frame.image is None:
        return [], [{"file": frame.file, "status": "unreadable", "note": frame.error}]
    markers = hpjax.detect(frame.image, period=args.period, n_modules=args.n_modules,
                           polarity=args.polarity)
    if args.refine and markers:
        markers = _refine(frame.image, markers, args.psf)
    rows = [_row(frame.file, m) for m in markers]
    if not any(m.ok for m in markers):
        what = f"period {args.period:g}" + (f", N = {args.n_modules}" if args.n_modules else "")
        note = f"no HP code measured with {what}" + (
            f" ({len(markers)} found but not measured)" if markers else "")
        rows.append({"file": frame.file, "status": "no-code", "note": note})
    return markers, rows


def _draw(path: Path, image, markers, title: str, preview: bool) -> list[Path]:
    from hpjax.plot import overlay

    overlay(image, markers, title=title).savefig(path)
    written = [path]
    if preview:
        overlay(image, markers, title=title, max_side=PREVIEW_SIDE).savefig(_preview_path(path))
        written.append(_preview_path(path))
    return written


# -- output ------------------------------------------------------------------------------------


def _table_text(rows: list[dict]) -> str:
    width = max([len("file")] + [len(str(r["file"])) for r in rows])
    head = (f"{'file':<{width}}  {'id':>4}  {'status':<12} {'x (px)':>13} {'y (px)':>13} "
            f"{'θ (rad)':>12} {'pixel (µm/px)':>14} {'N':>3}  polarity")
    lines = [head]

    def cell(r, key, fmt, width=0):
        v = r.get(key)
        return format(v, fmt) if isinstance(v, (int, float)) else "-".rjust(width)

    for r in rows:
        lines.append(
            f"{str(r['file']):<{width}}  {cell(r, 'id', '>4', 4)}  {r['status']:<12} "
            f"{cell(r, 'x', '13.5f', 13)} {cell(r, 'y', '13.5f', 13)} "
            f"{cell(r, 'theta', '12.7f', 12)} {cell(r, 'pixel_size', '14.7f', 14)} "
            f"{cell(r, 'n_modules', '>3', 3)}  {r.get('polarity') or '-'}"
            + (f"  ({r['note']})" if r.get("note") and r["status"] != "ok" else ""))
    return "\n".join(lines) + "\n"


def _text(rows: list[dict], fmt: str) -> str:
    from hpjax.io import encode_rows, json_text, table_columns, table_header

    if fmt == "table":
        return _table_text(rows)
    columns = table_columns(rows, LEADING_COLUMNS)
    if fmt == "json":  # every row with every column, as in CSV and JSON lines
        return json_text([{k: r.get(k) for k in columns} for r in rows])
    types = dict.fromkeys(INT_COLUMNS, int)
    return (table_header(columns, fmt) + encode_rows(rows, columns, fmt, types)).decode("utf-8")


def _format(args) -> str:
    if args.format is not None:
        return args.format
    ext = args.out.suffix.lower() if args.out is not None else ""
    return {".csv": "csv", ".json": "json", ".jsonl": "jsonl"}.get(ext, "table")


def run(args) -> int:
    fmt = _format(args)
    if args.overlay is not None and args.overlay.suffix.lower() != ".png":
        raise UserError(f"--overlay writes a PNG, not '{args.overlay.name}'")
    names = _frame_names(args.images)
    inputs = input_files(args.images)
    overlays = overlay_paths(args.overlay, names) if args.overlay is not None else []
    outputs = [("--out", args.out)] + [("--overlay", p) for p in overlays]
    if args.preview:
        outputs += [("--preview", _preview_path(p)) for p in overlays]
    check_outputs(outputs, inputs, overwrite=args.overwrite)
    info = info_stream(args.out is None and fmt != "table")

    from tqdm import tqdm

    rows: list[dict] = []
    failed: list[str] = []
    drawn: list[Path] = []
    waiting: list[str] = []
    readable = 0
    t0 = time.perf_counter()
    bar = tqdm(total=len(names), desc="detect", unit="image", disable=len(names) <= 1,
               file=sys.stderr)
    for k, frame in enumerate(_frames(args.images, args.bits)):
        markers, frame_rows = _measure(frame, args)
        rows.extend(frame_rows)
        if frame.image is not None:
            readable += 1
        if frame_rows[-1]["status"] in ("no-code", "unreadable"):
            failed.append(frame.file)
            waiting.append(f"{PROG}: {frame_rows[-1]['status']}: '{frame.file}': "
                           f"{frame_rows[-1]['note']}")
        if readable:  # (when nothing is readable, one usage error says it all)
            for line in waiting:
                bar.write(line, file=sys.stderr)
            waiting.clear()
        if frame.image is not None and overlays:
            n_ok = sum(m.ok for m in markers)
            title = (f"{Path(frame.file).name}: {n_ok} of {len(markers)} marker(s) measured, "
                     f"period {args.period:g}")
            drawn.extend(_draw(overlays[min(k, len(overlays) - 1)], frame.image, markers,
                               title, args.preview))
        bar.update(1)
        del frame  # one decoded frame at a time
    bar.close()
    elapsed = time.perf_counter() - t0
    if readable == 0:
        raise UserError(rows[0]["note"] if len(rows) == 1 else
                        f"none of the {len(rows)} inputs could be read: {rows[0]['note']}")
    text = _text(rows, fmt)
    n_markers = sum(1 for r in rows if r.get("id") is not None)
    if args.out is None:
        sys.stdout.write(text)
    else:
        args.out.write_text(text, encoding="utf-8")
        print(f"wrote {n_markers} markers and {len(rows) - n_markers} status rows from "
              f"{len(names)} image(s) to {args.out} ({fmt}; detect took {elapsed:.1f} s)",
              file=info)
    for path in drawn:
        print(f"wrote overlay {path}", file=info)
    if failed:
        print(f"{PROG}: {len(failed)} of {len(names)} image(s) without a measured code "
              f"(check --period, --polarity, --n-modules)", file=sys.stderr)
        return EXIT_FAILED
    return 0
