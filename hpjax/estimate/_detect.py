"""``detect``: image → finder triples → snapshots → batched fine estimate → ID → markers."""

from __future__ import annotations

import dataclasses
import math
import warnings

import jax.numpy as jnp
import numpy as np
from scipy import ndimage

from .._pose import Pose
from ..layout import FINDER_SIZE
from ..layout import _check_n_modules as check_n_modules
from ..render._camera import Camera
from ..render._validate import check_int, check_number
from ._decode import ID_ERROR_THRESHOLD, read_id
from ._finder_scan import Pyramid, noise_sigma, scan_finders
from ._finders import (
    CoarseCode,
    coarse_codes_reduced,
    find_finders,
    group_triples,
    nearest_code_size,
    noise_to_range,
)
from ._gray import as_gray_image
from ._last_step import check_refine_option, refine_measured
from ._marker import Marker
from ._pairs import pair_codes
from ._phase import OK, STATUS_NAMES, EstimatorConfig, estimate_phase
from ._saturation import flag_saturated

SNAPSHOT_SIZES = (64, 80, 96, 128, 160, 192, 256, 320, 384, 512, 640, 768, 1024)
"""Snapshot sides (px) detect and the Tracker pick from: powers of two and 1.25× / 1.5× them
(fast FFT sizes, 2^k·5 and 2^k·3), so a code never gets a snapshot of more than 1.33× its
rotated side."""
REDUCTIONS = (3, 2)  # point-sampling factors of the fast finder search, tried in turn
MIN_REDUCED_SIDE = 384  # px: smallest reduced image side worth a reduced search
MIN_SAMPLES_PER_MODULE = 2.25  # reduced px per module for a trusted reduced search
NOISY_RANGE = 0.03
"""Level-1 noise / intensity range (≈ half the full image's for white noise) from which the
vectorised ring-model search (:func:`scan_finders`) runs before the labelling search."""


class _NonFinite(Exception):
    """A snapshot or code region of the fast path holds NaN/inf: redo on the cleaned image."""


def standard_snapshot_size(side: float) -> int:
    """Smallest of :data:`SNAPSHOT_SIZES` ≥ ``side`` (px), else the largest."""
    for s in SNAPSHOT_SIZES:
        if s >= side:
            return s
    return SNAPSHOT_SIZES[-1]


def snapshot_size_for(code: CoarseCode) -> int:
    """Smallest standard snapshot size holding the code, rotated by its coarse angle, with a
    module of margin on every side (and a module more for the coarse angle's error)."""
    turn = abs(math.cos(code.theta)) + abs(math.sin(code.theta))  # 1 … √2
    return standard_snapshot_size(((code.n_modules + 2) * turn + 1) * code.module)


def extract_snapshot(image: np.ndarray, cx: float, cy: float, size: int, out=None):
    """S×S crop centred on (cx, cy), padded with the crop's median (the background around a
    code: its dots cover a minority of the crop) where it leaves the image.

    Returns the snapshot (written into ``out``, an S×S array, when given) and its top-left
    offset (col, row) in image pixels.
    """
    rows, cols = image.shape
    ox = int(round(cx)) - size // 2
    oy = int(round(cy)) - size // 2
    r0, r1 = max(oy, 0), min(oy + size, rows)
    c0, c1 = max(ox, 0), min(ox + size, cols)
    part = image[r0:r1, c0:c1]
    snap = np.empty((size, size)) if out is None else out
    if part.shape != (size, size):  # leaves the image: pad with the crop's median
        fill = float(np.median(part)) if part.size else 0.0
        snap[...] = fill if math.isfinite(fill) else float(np.mean(part))
    if part.size:
        snap[r0 - oy : r1 - oy, c0 - ox : c1 - ox] = part
    return snap, (ox, oy)


MEASURE_MARGIN = -2.0
"""Smallest coarse margin (modules; negative: cut) of a code that is measured; codes cut
further keep their coarse pose (status "border")."""


def border_margin(image_shape, x, y, theta, n_modules, module) -> float:
    """Distance (modules) of the code's outer corners (rotated square of N modules) inside the
    frame's edge pixels: negative where the code is cut by the border."""
    rows, cols = image_shape
    h = n_modules / 2 * module
    ct, st = math.cos(theta), math.sin(theta)
    xs = [x + (ct * su - st * sv) * h for su, sv in ((-1, -1), (1, -1), (1, 1), (-1, 1))]
    ys = [y + (st * su + ct * sv) * h for su, sv in ((-1, -1), (1, -1), (1, 1), (-1, 1))]
    return min(min(xs), min(ys), cols - 1 - max(xs), rows - 1 - max(ys)) / module


def cut_fraction(image_shape, x, y, theta, n_modules, module) -> float:
    """Fraction of the code's modules whose centres lie outside the frame."""
    idx = (np.arange(n_modules) - (n_modules - 1) / 2) * module
    u, v = np.meshgrid(idx, idx)
    ct, st = math.cos(theta), math.sin(theta)
    px, py = x + ct * u - st * v, y + st * u + ct * v
    rows, cols = image_shape
    inside = (px >= -0.5) & (px <= cols - 0.5) & (py >= -0.5) & (py <= rows - 0.5)
    return float(1.0 - inside.mean())


def _inside(image_shape, code: CoarseCode, margin_modules: float = 1.0) -> bool:
    return border_margin(image_shape, code.x, code.y, code.theta, code.n_modules,
                         code.module) >= margin_modules


def _impulses(img: np.ndarray, step: float) -> np.ndarray:
    """Pixels below the minimum or above the maximum of their 8 neighbours by more than
    ``step`` and, by more than ``step`` too, off the value a quadratic surface through those
    neighbours gives the pixel (the frame extended by its edge pixels, as ``scipy.ndimage``
    mode "nearest").

    The quadratic a + bx + cy + dx² + ey² + fxy fitted to the 8 neighbours predicts
    a = m_x + m_y − m_d (the means of the two horizontal, the two vertical and the four
    diagonal neighbours): exact for ramps and separable curvature, so a blurred dot's peak
    (which stands above its neighbours by up to ≈ 0.45 of the 1–99 % intensity range at 2 px
    modules) is no impulse, while a dead or hot pixel, on a flat area or an edge, is.

    The neighbours' mean m₈ lies between their minimum and maximum, so an impulse differs
    from m₈ by more than ``step`` and from the 3×3 mean m₉ = (v + 8·m₈)/9 by more than
    8/9·``step``: only those pixels (one separable 3×3 mean, less a rounding allowance) have
    their neighbours gathered and tested exactly.
    """
    rows, cols = img.shape
    dev = ndimage.uniform_filter(img, 3, mode="nearest")
    np.subtract(img, dev, out=dev)
    np.abs(dev, out=dev)
    slack = 1e-9 * (float(np.max(np.abs(img))) + abs(step))
    r, c = np.nonzero(dev > 8 / 9 * step - slack)
    del dev
    out = np.zeros(img.shape, bool)
    if len(r):
        # neighbours (−1,−1) (−1,0) (−1,1) (0,−1) (0,1) (1,−1) (1,0) (1,1)
        nb = np.stack([img[np.clip(r + dr, 0, rows - 1), np.clip(c + dc, 0, cols - 1)]
                       for dr in (-1, 0, 1) for dc in (-1, 0, 1) if dr or dc], axis=1)
        v = img[r, c]
        beyond = (v < nb.min(axis=1) - step) | (v > nb.max(axis=1) + step)
        quadratic = ((nb[:, 3] + nb[:, 4]) / 2 + (nb[:, 1] + nb[:, 6]) / 2
                     - (nb[:, 0] + nb[:, 2] + nb[:, 5] + nb[:, 7]) / 4)
        out[r, c] = beyond & (np.abs(v - quadratic) > step)
    return out


def repair_pixels(img: np.ndarray, bad: np.ndarray | None = None) -> np.ndarray:
    """The image with its defective pixels replaced by the median of their good 8 neighbours
    (clusters filled from their edges inwards): the ``bad`` ones (e.g. non-finite) and the
    impulses, pixels beyond the range of their 8 neighbours, and off the quadratic surface
    through them, by more than a quarter of the 1–99 % intensity range and 8σ of the pixel
    noise (dead and hot pixels; a blurred image's own extrema never stand out so:
    :func:`_impulses`). Returns ``img`` itself when none is found."""
    if bad is not None and bad.any():  # the impulse test on finite values
        img = np.where(bad, np.median(img[~bad]) if (~bad).any() else 0.0, img)
    lo, hi = np.percentile(img[::4, ::4], [1, 99])
    step = max(0.25 * (hi - lo), 8.0 * noise_sigma(img[::2, ::2]))
    impulses = _impulses(img, step)
    bad = impulses if bad is None else bad | impulses
    if not bad.any():
        return img
    out = np.where(bad, np.nan, img)
    rows, cols = img.shape
    padded = np.full((rows + 2, cols + 2), np.nan)
    for _ in range(16):  # clusters: filled from their edges inwards
        r, c = np.nonzero(np.isnan(out))
        if not len(r):
            break
        padded[1:-1, 1:-1] = out
        nb = np.stack([padded[r + 1 + dr, c + 1 + dc] for dr in (-1, 0, 1) for dc in (-1, 0, 1)
                       if dr or dc], axis=1)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN neighbours: next pass
            out[r, c] = np.nanmedian(nb, axis=1)
    return np.where(np.isnan(out), np.nanmedian(out), out)


def _pad_batch(n: int) -> int:
    return 1 << max(0, (n - 1).bit_length())


def detect(
    image,
    *,
    period: float,
    n_modules: int | None = None,
    polarity: str | None = None,
    snapshot: int | None = None,
    config: EstimatorConfig | None = None,
    min_layout_match: float = 0.85,
    finder_options: dict | None = None,
    downsample: int | None = None,
    refine: bool | str | Camera = False,
    psf_sigma: float = 1.0,
) -> list[Marker]:
    """Find and measure every HP code in an image.

    Parameters
    ----------
    image : 2-D gray or RGB(A) array, any numeric dtype (DN).
    period : the codes' period λ in physical units (µm): pixel size = λ / pixel period.
        Required (no default: a wrong period gives wrong pixel sizes silently).
    n_modules : expected N (odd ≥ 17); None accepts any.
    polarity : "bright" / "dark" to search one polarity only; None searches both.
    snapshot : snapshot size S (px) for the fine estimator; None picks the smallest of
        64…1024 that holds the rotated code.
    config : options of the fine estimator.
    min_layout_match : fraction of modules (ID row excluded) that must read as the HP-code
        layout at the measured pose; candidates below it (e.g. plain QR codes, clutter) are
        not HP codes and are dropped.
    finder_options : keyword options of :func:`find_finders` (given: full search only).
    downsample : reduction factor of a first, fast finder search (1: none), on every f-th
        pixel, then on f×f block means (noisy images). None tries 3 then 2 where the reduced
        side stays ≥ 384 px. A reduced search is trusted only when its modules span ≥ 2.25
        samples, no finder of that size is left unpaired and a code is then measured "ok" (the
        codes of one image share its pixel period, so the others are as well sampled);
        otherwise the full-resolution search runs.
    refine : the last step, maximum-likelihood refinement of the ok markers by
        :func:`hpjax.refine` (pose at the Cramér–Rao bound; ≈ 35 ms a marker of 33 modules
        at 4 px on one CPU core, after a first call that compiles for ≈ 10 s): False
        (default) — none, the phase estimate; True — with a
        camera whose noise is estimated from the image (:func:`hpjax.estimate_noise`); "auto" —
        the same, where that noise std exceeds 1e-3 of the codes' contrast (a noise-free image
        keeps its phase estimate, within 1e-6 px); a :class:`hpjax.Camera` — with that noise
        model. Refined markers carry the ``refine_*`` quality entries.
    psf_sigma : starting PSF σ (px) of the refinement.

    Returns
    -------
    Markers sorted by ID then position. Status "ok": pose measured and ID read with a
    probability of being wrong (``quality["id_error_probability"]``, from the module levels'
    likelihood) of at most ``ID_ERROR_THRESHOLD`` (1e-2); "id-uncertain" above it (pose
    measured, ID likeliest). A code near the frame's edge is measured on a snapshot padded
    with the crop's median; one cut by the edge (``quality["border_margin"]`` < 0 modules,
    ``quality["cut_fraction"]`` of its modules outside) is reported with status "border", with
    its measured pose (its coarse pose when cut by more than 2 modules or when the estimate
    fails); a failed fine estimate keeps its status name. A code whose third finder is hidden
    is found from the other two when its lattice has their period and angle and its modules
    read as the layout (``quality["finders"]`` = 2).
    Never raises for image content; ``ValueError`` for an invalid image or period.
    """
    refine = check_refine_option(refine)
    psf_sigma = check_number(psf_sigma, "psf_sigma", positive=True)
    markers = _detect_markers(image, period=period, n_modules=n_modules, polarity=polarity,
                              snapshot=snapshot, config=config,
                              min_layout_match=min_layout_match,
                              finder_options=finder_options, downsample=downsample)
    return refine_measured(image, markers, refine, psf_sigma=psf_sigma) if refine else markers


def _detect_markers(image, *, period, n_modules, polarity, snapshot, config, min_layout_match,
                    finder_options, downsample) -> list[Marker]:
    """:func:`detect` without its last step."""
    if np.iscomplexobj(image):
        raise TypeError("detect expects a real image, got complex values")
    period = check_number(period, "period (physical units)", positive=True)
    if n_modules is not None:
        n_modules = check_n_modules(n_modules)
    min_layout_match = check_number(min_layout_match, "min_layout_match", lo=0.0, hi=1.0)
    if polarity not in (None, "bright", "dark"):
        raise ValueError(f"polarity must be None, 'bright' or 'dark', got {polarity!r}")
    if snapshot is not None and (check_int(snapshot, "snapshot") < 16 or int(snapshot) % 2):
        raise ValueError(f"snapshot must be an even size ≥ 16 px, got {snapshot!r}")
    if downsample is not None:
        check_int(downsample, "downsample", minimum=1)
    if config is not None and not isinstance(config, EstimatorConfig):
        raise TypeError(f"config must be an EstimatorConfig, got {type(config).__name__}")
    if finder_options is not None and not isinstance(finder_options, dict):
        raise TypeError(f"finder_options must be a dict, got {type(finder_options).__name__}")
    img = as_gray_image(image)
    if min(img.shape) < 16:
        return []
    config = EstimatorConfig() if config is None else config
    options = dict(finder_options or {})
    args = (period, n_modules, snapshot, config, min_layout_match)

    # fast path: the finder search on point samples of a large image, trusted only where the
    # modules span enough samples and a code is then measured; else the full search below
    if downsample is None:
        factors = () if options else REDUCTIONS
    else:
        factors = () if int(downsample) <= 1 else (int(downsample),)
    tries = [(f, average) for f in factors for average in (False, True)
             if downsample is not None or min(img.shape) // f >= MIN_REDUCED_SIDE]
    max_factor = math.inf
    for f, average in tries:  # point samples first (cheap), block means when noisy
        if f > max_factor:
            continue
        coarse, small_module = coarse_codes_reduced(
            img, f, average=average, polarity=polarity, n_modules=n_modules,
            min_module=MIN_SAMPLES_PER_MODULE)
        if small_module is not None:  # modules seen too small for f: skip f and coarser
            max_factor = min(max_factor, small_module / MIN_SAMPLES_PER_MODULE, f - 1)
        if not coarse:
            continue
        try:
            markers = _markers(img, coarse, *args, check_finite=True)
        except _NonFinite:
            break
        if any(m.ok or m.status == "id-uncertain" for m in markers):
            return markers

    finite = np.isfinite(img)
    if not finite.all():
        if not finite.any():
            return []
        img = np.where(finite, img, np.median(img[finite]))
    if float(np.ptp(img)) == 0.0:
        return []
    img = repair_pixels(img, ~finite)

    if not options:  # noisy images: the vectorised ring-model search first
        pyramid = Pyramid.of(img)
        if pyramid.noise_to_range >= NOISY_RANGE:
            finders = scan_finders(pyramid, polarity)
            coarse = group_triples(finders, n_modules=n_modules)
            markers = _markers(img, coarse, *args) if coarse else []
            markers += _two_finder_markers(img, finders, markers, *args)
            if markers:
                return _sorted(markers)
    finders = find_finders(img, polarity=polarity, **options)
    coarse = group_triples(finders, n_modules=n_modules)
    if not coarse and "smoothing" not in options and noise_to_range(img) >= 0.02:
        # noisy image and nothing found: noise breaks rings at random, so try other scales
        for smoothing in (1.5, 1.0, 2.5):
            retry = find_finders(img, polarity=polarity, smoothing=smoothing, **options)
            coarse = group_triples(retry, n_modules=n_modules)
            if coarse:  # else the two-finder search below pairs the first search's finders
                finders = retry
                break
    markers = _markers(img, coarse, *args)
    return _sorted(markers + _two_finder_markers(img, finders, markers, *args))


def _sorted(markers: list[Marker]) -> list[Marker]:
    return sorted(markers, key=lambda m: (m.id, float(m.pose.y), float(m.pose.x)))


def _markers(img, coarse, period, n_modules, snapshot, config, min_layout_match,
             check_finite=False, pairs=False) -> list[Marker]:
    """Measure, decode and validate coarse codes; sorted markers.

    ``check_finite`` raises ``_NonFinite`` where a snapshot or a code region holds NaN/inf.
    ``pairs``: the codes are two-finder hypotheses (:func:`pair_codes`), kept only when
    measured, with the lattice period and angle the finders predict and a layout match of at
    least :data:`PAIR_LAYOUT_MATCH`.
    """
    markers: list[Marker] = []
    inside = []
    for code in coarse:
        if _inside(img.shape, code, MEASURE_MARGIN):
            inside.append(code)
        else:
            if check_finite and not np.isfinite(_code_region(img, code)).all():
                raise _NonFinite
            markers.extend(_coarse_marker(img, code, period, "border", min_layout_match))
    results = _measure(img, inside, snapshot, config, check_finite)
    # the finder module estimate gives N only to ±2: re-derive it from the finder spacing and
    # the measured lattice period, and measure again where it changes
    redo = {}
    for i, (code, res) in enumerate(zip(inside, results, strict=True)):
        if res["status"] != OK or n_modules is not None:
            continue
        spacing = code.module * (code.n_modules - FINDER_SIZE)
        n_fine = nearest_code_size(spacing / (res["pixel_period"] / 2) + FINDER_SIZE)
        if n_fine != code.n_modules:
            module = spacing / (n_fine - FINDER_SIZE)
            redo[i] = dataclasses.replace(code, n_modules=n_fine, module=module)
    if redo:
        for i, res in zip(redo, _measure(img, list(redo.values()), snapshot, config,
                                         check_finite), strict=True):
            inside[i], results[i] = redo[i], res
    for code, res in zip(inside, results, strict=True):
        if res["status"] != OK and pairs:
            continue
        if res["status"] != OK:
            name = STATUS_NAMES[res["status"]] if _inside(img.shape, code, 0.0) else "border"
            markers.extend(_coarse_marker(img, code, period, name, min_layout_match))
            continue
        n = code.n_modules
        lam = res["pixel_period"]
        reading = read_id(img, n, res["x"], res["y"], res["theta"], lam / 2, code.polarity)
        cut = cut_fraction(img.shape, res["x"], res["y"], res["theta"], n, lam / 2)
        if reading.layout_match < min_layout_match:  # (of the modules inside the frame)
            continue
        if pairs and not _confirms(code, res, reading):
            continue
        quality = {k: res[k] for k in _QUALITY}
        quality.update(_id_quality(reading), snapshot=res["snapshot"])
        margin = border_margin(img.shape, res["x"], res["y"], res["theta"], n, lam / 2)
        if margin < 0:
            status = "border"  # measured, but the code is cut: its ID may be unread
        elif reading.error_probability <= ID_ERROR_THRESHOLD:
            status = "ok"
        else:
            status = "id-uncertain"
        quality.update(border_margin=margin, cut_fraction=cut,
                       finders=3 - sum(math.isinf(f.score) for f in code.finders))
        markers.append(
            Marker(
                id=reading.marker_id,
                pose=Pose(res["x"], res["y"], res["theta"]),
                pixel_size=period / lam,
                n_modules=n,
                polarity=code.polarity,
                period=float(period),
                status=status,
                quality=quality,
            )
        )
    return _sorted(flag_saturated(img, markers))


PAIR_LAYOUT_MATCH = 0.9
"""Smallest layout match of a code confirmed by two finders and its lattice."""
PAIR_PERIOD_TOL = 0.05  # relative: measured lattice period against the finders' module × 2
PAIR_ANGLE_TOL = 0.05  # rad: measured lattice angle against the finders' direction


def _confirms(code: CoarseCode, res: dict, reading) -> bool:
    """A two-finder hypothesis's lattice has the finders' period and angle and its modules
    read as the layout (the missing finder's corner included)."""
    period_err = abs(res["pixel_period"] / code.pixel_period - 1)
    angle_err = abs(math.remainder(res["theta"] - code.theta, 2 * math.pi))
    return (reading.layout_match >= PAIR_LAYOUT_MATCH and period_err <= PAIR_PERIOD_TOL
            and angle_err <= PAIR_ANGLE_TOL)


def _two_finder_markers(img, finders, found: list[Marker], *args) -> list[Marker]:
    """Markers of codes with two of ``finders`` visible, away from the ``found`` codes."""
    # the finders outside every found code's square (its own finders are inside)
    taken = np.zeros(len(finders), bool)
    for m in found:
        taken |= _within_code(m, [f.x for f in finders], [f.y for f in finders])
    free = [f for f, t in zip(finders, taken, strict=True) if not t]
    hyps = [h for h in pair_codes(free, n_modules=args[1])
            if _inside(img.shape, h, MEASURE_MARGIN)]
    if not hyps:
        return []
    out: list[Marker] = []
    for m in sorted(_markers(img, hyps, *args, pairs=True),
                    key=lambda m: -m.quality["layout_match"]):
        module = m.period / m.pixel_size / 2
        if all(math.hypot(float(m.pose.x - k.pose.x), float(m.pose.y - k.pose.y)) > module
               for k in out + found):
            out.append(m)
    return out


def _within_code(m: Marker, xs, ys) -> np.ndarray:
    """Which image points (xs, ys) (px) lie within the marker's code square, half a module of
    margin included (code-frame coordinates, physical units)."""
    u, v = m.pose.to_code(np.asarray(xs, float), np.asarray(ys, float), m.pixel_size)
    return np.asarray(np.maximum(np.abs(u), np.abs(v)) <= (m.n_modules / 2 + 0.5) * m.period / 2)


def _code_region(img, code: CoarseCode) -> np.ndarray:
    """The image crop holding the rotated code and a module of margin (for finiteness)."""
    half = int(math.ceil((code.n_modules / 2 + 1) * code.module * math.sqrt(2))) + 1
    cx, cy = int(round(code.x)), int(round(code.y))
    return img[max(cy - half, 0) : cy + half + 1, max(cx - half, 0) : cx + half + 1]


def _measure(img, codes: list[CoarseCode], snapshot, config,
             check_finite=False) -> list[dict]:
    """Fine estimates of coarse codes, batched per (snapshot size, N); image coordinates."""
    dtype = np.dtype(jnp.result_type(float))
    groups: dict[tuple[int, int], list[int]] = {}
    for i, code in enumerate(codes):
        size = int(snapshot) if snapshot is not None else snapshot_size_for(code)
        groups.setdefault((size, code.n_modules), []).append(i)
    out: list[dict] = [{} for _ in codes]
    for (size, n), index in groups.items():
        members = [codes[i] for i in index]
        nb = _pad_batch(len(members))
        batch = np.zeros((nb, size, size), dtype)
        offsets = [extract_snapshot(img, c.x, c.y, size, out=batch[j])[1]
                   for j, c in enumerate(members)]
        if check_finite and not np.isfinite(batch).all():
            raise _NonFinite
        pad = nb - len(members)

        def column(values, fill, pad=pad):
            return np.asarray(list(values) + [fill] * pad, dtype)

        rough = Pose(
            column((c.x - o[0] for c, o in zip(members, offsets, strict=True)), size / 2),
            column((c.y - o[1] for c, o in zip(members, offsets, strict=True)), size / 2),
            column((c.theta for c in members), 0.0),
        )
        result = estimate_phase(
            batch,
            rough,
            # padding slots repeat a member's period: the smallest period sizes the windows
            column((c.pixel_period for c in members), members[0].pixel_period),
            n_modules=n,
            polarity=column((1.0 if c.polarity == "bright" else -1.0 for c in members), 1.0),
            config=config,
        )
        flat = {k: np.asarray(v) for k, v in _flatten(result).items()}
        for j, (i, (ox, oy)) in enumerate(zip(index, offsets, strict=True)):
            res = {k: float(v[j]) for k, v in flat.items()}
            res["status"] = int(flat["status"][j])
            res["x"] += ox
            res["y"] += oy
            res["snapshot"] = size
            out[i] = res
    return out


_QUALITY = ("pixel_period", "period_u", "period_v", "theta_u", "theta_v", "non_orthogonality",
            "peak_power", "residual_rms")


def _flatten(result) -> dict:
    out = {k: getattr(result, k) for k in _QUALITY}
    out.update(x=result.pose.x, y=result.pose.y, theta=result.pose.theta, status=result.status)
    return out


def _coarse_marker(img, code: CoarseCode, period, status, min_layout_match):
    """A marker with the coarse pose only (measurement failed or impossible)."""
    reading = read_id(img, code.n_modules, code.x, code.y, code.theta, code.module,
                      code.polarity)
    if status != "border" and reading.layout_match < min_layout_match:
        return []
    return [
        Marker(
            id=reading.marker_id,
            pose=Pose(code.x, code.y, code.theta),
            pixel_size=period / code.pixel_period,
            n_modules=code.n_modules,
            polarity=code.polarity,
            period=float(period),
            status=status,
            quality={**_id_quality(reading), "pixel_period": code.pixel_period},
        )
    ]


def _id_quality(reading) -> dict:
    """The ID reading's figures of a marker's quality."""
    return {"id_confidence": reading.confidence, "id_error_probability":
            reading.error_probability, "layout_match": reading.layout_match,
            "module_noise": reading.noise}
