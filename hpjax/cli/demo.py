"""``hpjax demo``: render a two-code microscope scene, detect it, compare with the truth."""

from __future__ import annotations

import argparse
import math
import time
from pathlib import Path

from ._common import EXIT_FAILED, PROG, Formatter, add_overwrite_option, check_outputs, integer

SHAPE = (512, 640)  # rows, cols (px)
N, PERIOD = 33, 8.0  # modules, µm
POSES = ((185.37, 262.81, 0.1234), (455.62, 249.19, 1.6180))  # x, y (px), θ (rad)
IDS = (1, 2)
CAMERA = dict(pixel_size=1.0, psf_sigma=1.0, background=600.0, contrast=2000.0, bits=12,
              gain=2.0, read_noise=8.0)
# hidden `--size small` (tests): a 256×320 scene of N = 33 codes with a 6 µm period
SMALL = dict(shape=(256, 320), period=6.0, poses=((90.37, 130.81, 0.1234),
                                                  (228.62, 124.19, 1.6180)))
VIEW_SCALE = 16  # the PNG holds the 12-bit data × 16: full 16-bit range, visible in a viewer


def add_parser(sub) -> None:
    p = sub.add_parser(
        "demo", help="render a two-code microscope scene, detect it, compare with the truth",
        formatter_class=Formatter,
        description=(
            "Render a realistic 640×512 px microscope image of two HP codes (N = 33, period\n"
            "8 µm, IDs 1 and 2) at known sub-pixel poses — 1 µm/px, Gaussian PSF σ = 1 px,\n"
            "background 600 DN, contrast 2000 DN, shot noise (gain 2 e⁻/DN), read noise\n"
            "8 DN, 12-bit — save it as hpjax_demo.png (16-bit PNG: the 12-bit data × 16, so\n"
            "that it shows in an image viewer), read it back, detect the codes and print true\n"
            "vs measured poses, the errors, the Cramér–Rao bounds, the pixel size and the pose\n"
            "of code 2 in the axes of code 1. Needs no data files."
        ),
        epilog="example:\n  hpjax demo --out results --seed 3",
    )
    p.add_argument("--out", type=Path, default=Path("."), metavar="DIR",
                   help="folder for hpjax_demo.png (created if missing)")
    p.add_argument("--seed", type=integer(0), default=0, help="seed of the image noise")
    add_overwrite_option(p)
    p.add_argument("--size", choices=("full", "small"), default="full", help=argparse.SUPPRESS)
    p.set_defaults(func=run)


def _angle_diff(a: float, b: float) -> float:
    return math.remainder(a - b, 2 * math.pi)


def _bounds(codes, truth_poses) -> dict[int, list[float]]:
    """CRLB std of x, y (px), θ (rad), pixel size of each code alone on a crop around it."""
    import hpjax

    bounds = {}
    for code, truth in zip(codes, truth_poses, strict=True):
        half = int(math.ceil(code.size / CAMERA["pixel_size"] * 0.75)) + 4
        crop = hpjax.Camera((2 * half, 2 * half), **CAMERA)
        local = hpjax.Pose(truth[0] - round(truth[0]) + half, truth[1] - round(truth[1]) + half,
                           truth[2])
        b = hpjax.crlb(code, local, crop)
        bounds[code.marker_id] = [float(b.x), float(b.y), float(b.theta), float(b.pixel_size)]
    return bounds


def _print_table(found, bounds, truth_poses) -> None:
    print(f"  {'id':>2}  {'':12} {'true':>13} {'measured':>15} {'error':>19} "
          f"{'CRLB σ':>16} {'error/σ':>8}")
    s = CAMERA["pixel_size"]
    for marker_id, truth in zip(IDS, truth_poses, strict=True):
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
                  f"{unit:5} {abs(err) / sigma:8.2f}")


def _print_relative(found, codes, truth_poses) -> None:
    import hpjax

    truth = [hpjax.Marker(id=c.marker_id, pose=hpjax.Pose(*p), pixel_size=CAMERA["pixel_size"],
                          n_modules=N, polarity="bright", period=c.period)
             for c, p in zip(codes, truth_poses, strict=True)]
    rel_true = hpjax.relative_pose(*truth)
    rel = hpjax.relative_pose(found[IDS[0]], found[IDS[1]])
    print()
    print(f"  pose of code {IDS[1]} in the axes of code {IDS[0]} "
          "(physical units, from the measured pixel size):")
    rows = (("u (µm)", float(rel_true.x), float(rel.x), float(rel.x - rel_true.x), "µm"),
            ("v (µm)", float(rel_true.y), float(rel.y), float(rel.y - rel_true.y), "µm"))
    for label, a, b, err, unit in rows:
        print(f"      {label:12} {a:13.6f} {b:15.8f} {err:+13.4f} {unit}")
    a, b = float(rel_true.theta), float(rel.theta)
    print(f"      {'θ (mrad)':12} {a * 1e3:13.6f} {b * 1e3:15.8f} "
          f"{_angle_diff(b, a) * 1e6:+13.4f} µrad")


def run(args) -> int:
    import jax
    import numpy as np

    import hpjax
    from hpjax.io import read_image, write_image

    small = args.size == "small"
    shape = SMALL["shape"] if small else SHAPE
    period = SMALL["period"] if small else PERIOD
    truth_poses = SMALL["poses"] if small else POSES
    cam = CAMERA
    path = args.out / "hpjax_demo.png"
    if args.out.exists() and not args.out.is_dir():
        from ._common import UserError

        raise UserError(f"--out '{args.out}' is a file; give a folder")
    args.out.mkdir(parents=True, exist_ok=True)
    check_outputs([("the demo image", path)], [], overwrite=args.overwrite,
                  hint="add --overwrite to replace it, or --out DIR")
    codes = [hpjax.HPCode(N, period, i) for i in IDS]
    poses = [hpjax.Pose(*p) for p in truth_poses]
    camera = hpjax.Camera(shape, **cam)

    print(f"hpjax {hpjax.__version__} demo: two HP codes (N = {N}, period {period:g} µm, "
          f"IDs {IDS[0]} and {IDS[1]}) on a {shape[1]}×{shape[0]} px image")
    print(f"  camera: {cam['pixel_size']:g} µm/px, PSF σ {cam['psf_sigma']:g} px, background "
          f"{cam['background']:g} DN, contrast {cam['contrast']:g} DN, {cam['bits']}-bit")
    print(f"  noise: shot (gain {cam['gain']:g} e⁻/DN) + read {cam['read_noise']:g} DN, "
          f"seed {args.seed}; JAX float64 on {jax.devices()[0].platform}")
    t = time.perf_counter()
    image = np.asarray(hpjax.render_image(codes, poses, camera, key=jax.random.key(args.seed)))
    t_render = time.perf_counter() - t
    write_image(path, np.rint(image) * VIEW_SCALE, bits=16)
    print(f"  rendered in {t_render:.1f} s; wrote {path} (16-bit PNG: the {cam['bits']}-bit "
          f"data × {VIEW_SCALE}, to show in an image viewer)")

    image = read_image(path) // VIEW_SCALE  # the 12-bit data again
    t = time.perf_counter()
    markers = hpjax.detect(image, period=period, n_modules=N)
    t_first = time.perf_counter() - t
    t = time.perf_counter()
    hpjax.detect(image, period=period, n_modules=N)
    t_again = time.perf_counter() - t
    print(f"  read it back and ran detect(period={period:g}): {len(markers)} markers in "
          f"{t_first:.1f} s (first call), {t_again:.2f} s the second time")
    print()

    found = {}
    for m in markers:
        if m.ok and m.id in IDS and m.id not in found:
            found[m.id] = m
    if len(found) < len(IDS):
        missing = [i for i in IDS if i not in found]
        print(f"{PROG} demo: code(s) {missing} not measured; found {markers}")
        return EXIT_FAILED
    t = time.perf_counter()
    bounds = _bounds(codes, truth_poses)
    print(f"  Cramér–Rao bounds (hpjax.crlb) computed in {time.perf_counter() - t:.1f} s")
    print()
    _print_table(found, bounds, truth_poses)
    _print_relative(found, codes, truth_poses)
    print()
    print(f"  next: hpjax detect {path} --period {period:g} --overlay overlay.png")
    return 0
