"""``hpjax export``: one HP code as a mask (SVG, GDSII) or a printable PNG."""

from __future__ import annotations

from pathlib import Path

from ._common import (
    Formatter,
    UserError,
    add_code_options,
    add_overwrite_option,
    add_print_format_option,
    check_outputs,
    integer,
    one_line,
)

FORMATS = (".svg", ".gds", ".png")


def add_parser(sub) -> None:
    p = sub.add_parser(
        "export", help="write an HP code as a mask (SVG, GDSII) or a PNG",
        formatter_class=Formatter,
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
    add_code_options(p, period_default=None)
    p.add_argument("--id", type=integer(0), default=0, metavar="ID", dest="marker_id",
                   help="marker ID, 0 … 2**((N−15)/2) − 1")
    p.add_argument("--out", type=Path, required=True, metavar="FILE", help=".svg, .gds or .png")
    p.add_argument("--pixels-per-module", type=integer(1, 1000), default=10, metavar="K",
                   help="PNG only")
    add_overwrite_option(p)
    add_print_format_option(p, "file, N, ID, ID bits, period, side, format")
    p.set_defaults(func=run)


def run(args) -> int:
    import hpjax
    from hpjax.io import json_text

    ext = args.out.suffix.lower()
    if ext not in FORMATS:
        raise UserError(f"--out must end in {', '.join(FORMATS)}, not '{args.out.name}'")
    check_outputs([("--out", args.out)], [], overwrite=args.overwrite)
    code = hpjax.HPCode(args.n_modules, args.period, args.marker_id)
    if ext == ".png":
        side = (code.n_modules + 4) * args.pixels_per_module
        from ._common import check_memory

        check_memory(side * side * 8.0, f"a {side}×{side} px PNG")
    if ext == ".svg":
        hpjax.mask.code_to_svg(code, args.out)
        what = "SVG in µm"
    elif ext == ".gds":
        try:
            hpjax.mask.code_to_gds(code, args.out)
        except ImportError as err:
            raise UserError(one_line(err)) from None
        what = "GDSII, 1 µm units"
    else:
        code.to_png(args.out, pixels_per_module=args.pixels_per_module)
        what = f"PNG {side}×{side} px, {args.pixels_per_module} px/module, 2-module quiet zone"
    if args.format == "json":
        print(json_text({"file": str(args.out), "format": ext[1:], "n_modules": code.n_modules,
                         "id": code.marker_id, "id_bits": code.id_bits, "period": code.period,
                         "module": code.period / 2, "side": code.size, "unit": "µm",
                         "description": what}), end="")
        return 0
    print(f"wrote {args.out}: HP code N = {code.n_modules}, ID {code.marker_id} "
          f"({code.id_bits} ID bits), period {code.period:g} µm, side {code.size:g} µm ({what})")
    return 0
