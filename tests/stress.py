"""Stress images for ``detect`` with known truth: rendered HP codes under image defects.

:func:`stress_frame` renders one HP code (N = 33, 8 px period, σ_PSF = 1 px, background
1000 DN, contrast 2000 DN) on a small frame, applies one defect class of :data:`CLASSES`, adds
read noise (σ 60 DN) and rounds to 12 bits, and turns the frame by a number of quarter turns.
Decoy classes (``clutter``, ``qr-decoy``) hold no HP code and must give no marker; the other
classes hold one, fully inside the frame (the ``border`` class: within one module of an edge,
with ≥ 0.5 module of margin).
"""

from __future__ import annotations

import dataclasses
import io

import numpy as np
from matplotlib import image as mpimg
from scipy import ndimage

from hpjax import Camera, HPCode, Pose, render_image
from hpjax.layout import finder_pattern

N, PERIOD, MODULE = 33, 8.0, 4.0  # modules, px, px
BACKGROUND, CONTRAST, READ_NOISE, FULL_SCALE = 1000.0, 2000.0, 60.0, 4095.0
HALF = N * MODULE / 2  # px: half the code's side

CLASSES = ("clean", "scratches", "halo", "occluded-lattice", "occluded-finder", "ramp",
           "gradient", "vignetting", "dead-hot", "jpeg", "clutter", "qr-decoy", "border")
DECOYS = ("clutter", "qr-decoy")


@dataclasses.dataclass(frozen=True)
class Truth:
    """A code in a stress frame: pose (px, rad), ID, N, and its margin to the nearest frame
    edge in modules (corners of the rotated code)."""

    pose: Pose
    marker_id: int
    n_modules: int
    margin: float


def _corners(x, y, theta, half):
    c, s = np.cos(theta), np.sin(theta)
    uv = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]], float) * half
    return x + c * uv[:, 0] - s * uv[:, 1], y + s * uv[:, 0] + c * uv[:, 1]


def _margin(x, y, theta, shape):
    """Smallest distance (modules) of the code's corners to the frame's edge pixels."""
    xs, ys = _corners(x, y, theta, HALF)
    rows, cols = shape
    return float(min(xs.min(), ys.min(), cols - 1 - xs.max(), rows - 1 - ys.max()) / MODULE)


def _render(pose, marker_id, shape):
    cam = Camera(shape, pixel_size=1.0, psf_sigma=1.0, background=0.0, contrast=CONTRAST)
    return np.asarray(render_image(HPCode(N, PERIOD, marker_id), pose, cam), dtype=np.float64)


def _finder_centres(pose):
    """Image (x, y) of the three finder centres (corner, right, bottom), px."""
    d = (N - 7) / 2 * MODULE
    c, s = np.cos(float(pose.theta)), np.sin(float(pose.theta))
    return [(float(pose.x) + c * u - s * v, float(pose.y) + s * u + c * v)
            for u, v in ((-d, -d), (d, -d), (-d, d))]


def _disc(shape, cx, cy, r):
    yy, xx = np.indices(shape)
    return (xx - cx) ** 2 + (yy - cy) ** 2 <= r * r


def _scratches(img, rng):
    """Thin bright and dark lines (1–2 px) across the frame."""
    rows, cols = img.shape
    yy, xx = np.indices(img.shape)
    for _ in range(4):
        a = rng.uniform(0, np.pi)
        x0, y0 = rng.uniform(0, cols), rng.uniform(0, rows)
        dist = np.abs((xx - x0) * np.sin(a) - (yy - y0) * np.cos(a))
        line = np.clip(rng.uniform(1.0, 2.0) - dist, 0, 1)
        img = img + rng.choice([-1, 1]) * 0.8 * CONTRAST * line
    return img


def _strokes(img, rng, count):
    """Text-like strokes: short thick polylines of letter size."""
    rows, cols = img.shape
    yy, xx = np.indices(img.shape)
    for _ in range(count):
        x, y = rng.uniform(10, cols - 10), rng.uniform(10, rows - 10)
        level = rng.choice([-1, 1]) * rng.uniform(0.5, 1.0) * CONTRAST
        width = rng.uniform(1.0, 2.5)
        for _ in range(rng.integers(2, 5)):
            a = rng.uniform(0, 2 * np.pi)
            length = rng.uniform(6, 18)
            x1, y1 = x + length * np.cos(a), y + length * np.sin(a)
            t = np.clip(((xx - x) * (x1 - x) + (yy - y) * (y1 - y)) / length**2, 0, 1)
            dist = np.hypot(xx - (x + t * (x1 - x)), yy - (y + t * (y1 - y)))
            img = np.where(dist <= width, BACKGROUND + level, img)
            x, y = x1, y1
    return img


def _finder_squares(img, rng, count, module):
    """Finder-like 1:1:3:1:1 squares at random places and angles (no right-angle triple)."""
    pattern = np.pad(finder_pattern(), 1).astype(float)  # 9×9 modules, quiet border
    for _ in range(count):
        tile = np.kron(pattern, np.ones((int(module), int(module))))
        tile = ndimage.rotate(tile, rng.uniform(0, 90), order=1, reshape=True)
        h, w = tile.shape
        r0 = rng.integers(0, img.shape[0] - h)
        c0 = rng.integers(0, img.shape[1] - w)
        img[r0 : r0 + h, c0 : c0 + w] += CONTRAST * ndimage.gaussian_filter(tile, 1.0)
    return img


def qr_grid(size, rng) -> np.ndarray:
    """A plain QR code's modules (True: dark): three finders, timing rows, random data."""
    grid = rng.random((size, size)) < 0.5
    grid[:8, :8] = grid[:8, -8:] = grid[-8:, :8] = False
    for r0, c0 in ((0, 0), (0, size - 7), (size - 7, 0)):
        grid[r0 : r0 + 7, c0 : c0 + 7] = finder_pattern()
    grid[6, 8:-8] = np.arange(8, size - 8) % 2 == 0
    grid[8:-8, 6] = np.arange(8, size - 8) % 2 == 0
    return grid


def _qr_decoy(shape, rng, module=4):
    """A plain QR-code-like bitmap (:func:`qr_grid`, no dot lattice) of 33 modules, blurred,
    at a random angle in the frame centre."""
    grid = qr_grid(N, rng)
    tile = np.kron(np.pad(grid, 4).astype(float), np.ones((module, module)))
    tile = ndimage.rotate(tile, rng.uniform(0, 360), order=1, reshape=True)
    out = np.zeros(shape)
    h, w = tile.shape
    r0, c0 = (shape[0] - h) // 2, (shape[1] - w) // 2
    out[r0 : r0 + h, c0 : c0 + w] = tile
    return CONTRAST * ndimage.gaussian_filter(out, 1.0)


def _jpeg(img, quality):
    """The 12-bit frame through an 8-bit JPEG at ``quality`` and back (DN)."""
    scale = 255.0 / FULL_SCALE
    rgb = np.repeat(np.clip(img * scale, 0, 255).astype(np.uint8)[..., None], 3, axis=-1)
    buf = io.BytesIO()
    mpimg.imsave(buf, rgb, format="jpg", pil_kwargs={"quality": quality})
    buf.seek(0)
    back = mpimg.imread(buf, format="jpg")
    return np.asarray(back[..., 0], np.float64) / scale


def _pose(rng, shape, kind):
    rows, cols = shape
    theta = rng.uniform(-np.pi, np.pi)
    if kind != "border":
        return Pose(cols / 2 + rng.uniform(-20, 20), rows / 2 + rng.uniform(-20, 20), theta)
    # near an edge: the rotated code's corners 0.5–1 module from the left edge (other edges
    # follow from the quarter turns)
    x0, y0 = cols / 2, rows / 2 + rng.uniform(-20, 20)
    xs, _ = _corners(x0, y0, theta, HALF)
    shift = xs.min() - rng.uniform(0.5, 1.0) * MODULE
    return Pose(x0 - shift, y0, theta)


def _defect(kind, signal, pose, rng):
    """The frame (DN, before noise) of one defect class from the code's coverage ``signal``."""
    shape = signal.shape
    rows, cols = shape
    yy, xx = np.indices(shape) / np.array(shape, float)[:, None, None]
    img = BACKGROUND + signal
    if kind == "scratches":
        img = _scratches(img, rng)
    elif kind == "halo":
        for fx, fy in _finder_centres(pose):
            r2 = (np.arange(cols)[None, :] - fx) ** 2 + (np.arange(rows)[:, None] - fy) ** 2
            img = img + 0.6 * CONTRAST * np.exp(-r2 / (2 * (3.5 * MODULE) ** 2))
    elif kind in ("occluded-lattice", "occluded-finder"):
        if kind == "occluded-lattice":  # a disc over the lattice, off the finders and ID row
            c, s = np.cos(float(pose.theta)), np.sin(float(pose.theta))
            u, v = 5 * MODULE, 6 * MODULE
            cx, cy = float(pose.x) + c * u - s * v, float(pose.y) + s * u + c * v
            radius = 5 * MODULE
        else:
            cx, cy = _finder_centres(pose)[rng.integers(0, 3)]
            radius = 4.5 * MODULE
        level = rng.choice([BACKGROUND - 300, BACKGROUND + CONTRAST + 300])
        img = np.where(_disc(shape, cx, cy, radius), level, img)
    elif kind == "ramp":
        a = rng.uniform(0, 2 * np.pi)
        img = img + 1500.0 * (np.cos(a) * (xx - 0.5) + np.sin(a) * (yy - 0.5))
    elif kind == "gradient":
        a = rng.uniform(0, 2 * np.pi)
        img = img * (1 + 0.6 * (np.cos(a) * (xx - 0.5) + np.sin(a) * (yy - 0.5)))
    elif kind == "vignetting":
        img = img * (1 - 0.6 * ((xx - 0.5) ** 2 + (yy - 0.5) ** 2) / 0.5)
    elif kind == "clutter":
        img = np.full(shape, BACKGROUND)
        for _ in range(8):  # rectangles
            r0, c0 = rng.integers(0, rows - 20), rng.integers(0, cols - 20)
            h, w = rng.integers(5, 60, 2)
            img[r0 : r0 + h, c0 : c0 + w] += rng.choice([-1, 1]) * rng.uniform(0.3, 1) * CONTRAST
        img = _strokes(img, rng, 25)
        img = _finder_squares(img, rng, 4, MODULE)
        img = ndimage.gaussian_filter(img, 1.0)
    elif kind == "qr-decoy":
        img = BACKGROUND + _qr_decoy(shape, rng)
    return img


def stress_frame(kind: str, seed: int = 0, shape=(320, 320), quarter_turns: int = 0):
    """A 12-bit stress frame of class ``kind`` and its truths (empty for decoys).

    Returns ``(image, truths)``: the frame (float64 DN, 0…4095) turned by ``quarter_turns``
    counter-clockwise quarter turns (``np.rot90``), and a list of :class:`Truth` in the turned
    frame's pixel coordinates.
    """
    if kind not in CLASSES:
        raise ValueError(f"unknown stress class {kind!r}")
    rng = np.random.default_rng(seed)
    marker_id = int(rng.integers(0, 2**9))
    pose = _pose(rng, shape, kind)
    signal = np.zeros(shape) if kind in DECOYS else _render(pose, marker_id, shape)
    img = _defect(kind, signal, pose, rng)
    img = img + rng.normal(0.0, READ_NOISE, shape)
    if kind == "dead-hot":
        flat = img.ravel()
        bad = rng.choice(img.size, int(0.003 * img.size), replace=False)
        flat[bad] = np.where(rng.random(len(bad)) < 0.5, 0.0, FULL_SCALE)
    img = np.clip(np.round(img), 0, FULL_SCALE)
    if kind == "jpeg":
        img = _jpeg(img, quality=30)
    truths = [] if kind in DECOYS else [Truth(pose, marker_id, N, _margin(
        float(pose.x), float(pose.y), float(pose.theta), shape))]
    for _ in range(quarter_turns % 4):
        rows, cols = img.shape
        img = np.rot90(img)
        truths = [dataclasses.replace(t, pose=Pose(float(t.pose.y), cols - 1 - float(t.pose.x),
                                                   float(t.pose.theta) - np.pi / 2))
                  for t in truths]
    return np.ascontiguousarray(img), truths
