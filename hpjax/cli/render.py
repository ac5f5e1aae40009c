"""``hpjax render``: synthetic images of HP codes at given poses, one or a sequence of frames."""

from __future__ import annotations

import math
import time
from pathlib import Path

from ._common import (
    MAX_LENGTH,
    PROG,
    Formatter,
    UserError,
    add_code_options,
    add_overwrite_option,
    add_print_format_option,
    check_memory,
    check_outputs,
    integer,
    non_negative,
    number,
    positive,
)

BYTES_PER_PIXEL = 64  # float64 image, coverage, noise and their temporaries, with headroom
MAX_FRAMES = 100_000


def add_parser(sub) -> None:
    p = sub.add_parser(
        "render", help="render synthetic images of HP codes at given poses",
        formatter_class=Formatter,
        description=(
            "Render one or several HP codes with the differentiable image model (Gaussian\n"
            "PSF, pixel integration, shot/read noise, quantisation) and write a PNG or TIFF\n"
            "(by extension). Give --pose X Y THETA once per code (px, px, rad; default: one\n"
            "code at the image centre) and --id once per code, or once for all. Noise is\n"
            "drawn only with --read-noise > 0 or --gain; --bits 0 writes an unquantised\n"
            "float32 TIFF.\n"
            "\n"
            "A sequence in one process: --frames N writes N images; frame k has each code at\n"
            "its --pose plus k × its --step DX DY DTHETA (px, px, rad; one --step for all codes\n"
            "or one per code) and noise seed --seed + k. --out names them: a '{frame}' in it is\n"
            "replaced by k, else k is appended to the file name (frames/f.png → f0.png, …)."
        ),
        epilog=(
            "examples:\n"
            "  hpjax render --out scene.png --shape 512 640 --pose 180.3 250.8 0.12 --id 1 \\\n"
            "      --pose 460.6 262.2 -0.43 --id 2 --read-noise 8 --gain 2 --seed 1\n"
            "  hpjax render --out code.tif --bits 0 --format json > truth.json\n"
            "  hpjax render --out frames/frame.png --frames 5 --pose 180 250 0.1 --step 0.3 0 0"
        ),
    )
    p.add_argument("--out", type=Path, required=True, metavar="FILE", help=".png, .tif or .tiff")
    add_code_options(p, period_default=8.0)
    p.add_argument("--id", type=integer(0), action="append", default=None, dest="ids",
                   metavar="ID", help="marker ID (repeat to pair with each --pose) [0]")
    p.add_argument("--shape", type=integer(16, 1_000_000), nargs=2, default=[512, 512],
                   metavar=("ROWS", "COLS"), help="image size (px)")
    p.add_argument("--pose", type=number, nargs=3, action="append", default=None,
                   dest="poses", metavar=("X", "Y", "THETA"),
                   help="code centre (px) and angle (rad); repeat for several codes")
    p.add_argument("--frames", type=integer(1, MAX_FRAMES), default=1, metavar="N",
                   help="number of frames to write")
    p.add_argument("--step", type=number, nargs=3, action="append", default=None,
                   dest="steps", metavar=("DX", "DY", "DTHETA"),
                   help="motion per frame (px, px, rad); once for all codes or once per code "
                        "[0 0 0]")
    p.add_argument("--pixel-size", type=positive(MAX_LENGTH), default=1.0, metavar="S",
                   help="physical units (µm) per px")
    p.add_argument("--psf", type=positive(1e4), default=1.0, metavar="SIGMA",
                   help="Gaussian PSF σ (px)")
    p.add_argument("--polarity", choices=("bright", "dark"), default="bright",
                   help="bright dots on a dark substrate, or dark dots")
    p.add_argument("--background", type=number, default=600.0, metavar="DN",
                   help="substrate level")
    p.add_argument("--contrast", type=positive(1e12), default=2000.0, metavar="DN",
                   help="|dot level − substrate level|")
    p.add_argument("--bits", type=integer(0, 16), default=12, metavar="B",
                   help="quantisation bits (0: float32 TIFF, unquantised)")
    p.add_argument("--read-noise", type=non_negative, default=0.0, metavar="DN",
                   help="read-noise std (DN)")
    p.add_argument("--gain", type=positive(1e12), default=None, metavar="E_PER_DN",
                   help="electrons per DN: adds shot noise")
    p.add_argument("--seed", type=integer(0), default=0, help="seed of the noise")
    add_overwrite_option(p)
    add_print_format_option(p, "file, image, camera, noise and the true pose of every code; "
                               "a list of them for several frames")
    p.set_defaults(func=run)


def frame_paths(out: Path, n: int) -> list[Path]:
    """The files of ``n`` frames: ``out`` itself for one frame."""
    if "{frame}" in out.name:
        return [out.with_name(out.name.replace("{frame}", str(k))) for k in range(n)]
    if n == 1:
        return [out]
    return [out.with_name(f"{out.stem}{k}{out.suffix}") for k in range(n)]


def _per_code(values, n: int, what: str, default):
    values = values or [default]
    if len(values) == 1:
        values = values * n
    if len(values) != n:
        raise UserError(f"got {len(values)} {what} for {n} --pose: give one {what} per "
                        f"--pose, or a single {what} for all")
    return values


def _check(args, paths) -> None:
    ext = args.out.suffix.lower()
    if ext not in (".png", ".tif", ".tiff"):
        raise UserError(f"--out must be a .png, .tif or .tiff file, not '{args.out.name}'")
    if args.bits == 0 and ext == ".png":
        raise UserError("--bits 0 (unquantised float) needs a .tif/.tiff output; a PNG needs "
                        "--bits 1…16")
    if len(set(paths)) != len(paths):
        raise UserError(f"--out '{args.out}' names the {len(paths)} frames alike: put "
                        "'{frame}' in it")
    rows, cols = args.shape
    check_memory(rows * cols * BYTES_PER_PIXEL, f"an image of --shape {rows} {cols}")
    check_outputs([(f"--out (frame {k})" if len(paths) > 1 else "--out", p)
                   for k, p in enumerate(paths)], [], overwrite=args.overwrite)


def run(args) -> int:
    import jax
    import numpy as np

    import hpjax
    from hpjax.io import json_text, write_image

    paths = frame_paths(args.out, args.frames)
    _check(args, paths)
    rows, cols = args.shape
    poses = args.poses or [[(cols - 1) / 2, (rows - 1) / 2, 0.0]]
    ids = _per_code(args.ids, len(poses), "--id", 0)
    steps = _per_code(args.steps, len(poses), "--step", [0.0, 0.0, 0.0])
    codes = [hpjax.HPCode(args.n_modules, args.period, i) for i in ids]  # validates the IDs
    noisy = args.read_noise > 0 or args.gain is not None
    bits = args.bits or None
    camera = hpjax.Camera(
        (rows, cols), pixel_size=args.pixel_size, psf_sigma=args.psf, polarity=args.polarity,
        background=args.background, contrast=args.contrast, gain=args.gain,
        read_noise=args.read_noise, bits=bits)
    _warn_clipping(args, bits)
    from tqdm import tqdm

    reports = []
    t0 = time.perf_counter()
    for k, path in enumerate(tqdm(paths, desc="render", unit="frame", disable=len(paths) == 1)):
        at = [[p[i] + k * s[i] for i in range(3)] for p, s in zip(poses, steps, strict=True)]
        key = jax.random.key(args.seed + k) if noisy else None
        t = time.perf_counter()
        image = np.asarray(hpjax.render_image(codes, [hpjax.Pose(*p) for p in at], camera,
                                              key=key))
        elapsed = time.perf_counter() - t
        write_image(path, image.astype(np.float32) if bits is None else image, bits=bits)
        reports.append(_report(args, path, codes, at, bits, noisy, args.seed + k, elapsed))
    elapsed = time.perf_counter() - t0
    if args.format == "json":
        print(json_text(reports[0] if len(reports) == 1 else reports), end="")
        return 0
    _print_text(args, paths, codes, reports, bits, noisy, elapsed)
    return 0


def _warn_clipping(args, bits) -> None:
    if bits is None:
        return
    top = args.background + (args.contrast if args.polarity == "bright" else 0.0)
    low = args.background - (args.contrast if args.polarity == "dark" else 0.0)
    if top > 2**bits - 1 or low < 0:
        import sys

        print(f"{PROG}: warning: levels {low:g}…{top:g} DN leave the {bits}-bit range "
              f"0…{2**bits - 1}: the image clips", file=sys.stderr)


def _report(args, path, codes, poses, bits, noisy, seed, elapsed) -> dict:
    """What ``hpjax render`` wrote, with the true pose of every code (px, rad, µm)."""
    rows, cols = args.shape
    s = args.pixel_size
    return {
        "file": str(path),
        "shape": [rows, cols],
        "dtype": "float32" if bits is None else ("uint8" if bits <= 8 else "uint16"),
        "bits": bits,
        "camera": {"pixel_size": s, "psf_sigma": args.psf, "polarity": args.polarity,
                   "background": args.background, "contrast": args.contrast},
        "noise": {"seed": seed if noisy else None, "gain": args.gain,
                  "read_noise": args.read_noise},
        "codes": [{"id": c.marker_id, "n_modules": c.n_modules, "period": c.period,
                   "x": float(x), "y": float(y), "theta": float(th), "pixel_size": s,
                   "x_phys": float(x) * s, "y_phys": float(y) * s}
                  for c, (x, y, th) in zip(codes, poses, strict=True)],
        "seconds": round(elapsed, 3),
    }


def _print_text(args, paths, codes, reports, bits, noisy, elapsed) -> None:
    rows, cols = args.shape
    noise = "noise-free"
    if noisy:
        parts = ([f"shot (gain {args.gain:g} e⁻/DN)"] if args.gain is not None else []) + (
            [f"read {args.read_noise:g} DN"] if args.read_noise > 0 else [])
        seeds = f"seed {args.seed}" if len(paths) == 1 else \
            f"seeds {args.seed}…{args.seed + len(paths) - 1}"
        noise = " + ".join(parts) + f" noise, {seeds}"
    depth = f"{bits}-bit" if bits is not None else "float32"
    where = str(paths[0]) if len(paths) == 1 else f"{len(paths)} frames {paths[0]} … {paths[-1]}"
    print(f"wrote {where}: {cols}×{rows} px, {depth}, {noise}, rendered in {elapsed:.1f} s")
    print(f"  camera: {args.pixel_size:g} µm/px, PSF σ {args.psf:g} px, {args.polarity} dots, "
          f"background {args.background:g} DN, contrast {args.contrast:g} DN")
    half = codes[0].size / 2 / args.pixel_size * math.sqrt(2)
    shown = reports if len(reports) <= 2 else [reports[0], reports[-1]]
    for report in shown:
        if len(reports) > 1:
            print(f"  {report['file']}:")
        for c in report["codes"]:
            x, y = c["x"], c["y"]
            inside = half <= x <= cols - 1 - half and half <= y <= rows - 1 - half
            note = "" if inside else "  (may extend past the border)"
            print(f"  code N = {c['n_modules']}, period {c['period']:g} µm, ID {c['id']}: "
                  f"x {x:.6f} px, y {y:.6f} px, θ {c['theta']:.8f} rad{note}")
