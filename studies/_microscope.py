"""The simulated microscope of André et al., IEEE T-ASE 2022, §III (shared by the studies
``methods`` and ``noise``).

A 5× objective on a camera with 3.45 µm pixels (0.69 µm/px), 12-bit at 20 fps, looking at an
N = 33 HP code (17 periods of 40 µm: 660 µm, ≈ 957 px). Every frame is the hpjax renderer's
noise-free image of the scene (:func:`hpjax.render_image`) exposed through
:func:`hpjax.render.expose`
(shot + read noise, 12-bit quantisation), so a scene held still for many frames is rendered once.

Noise model (calibrated by ``studies/noise.py`` against the published static std, Table I):

- camera noise: Gaussian shot noise at an *equivalent* photon level of ``GAIN`` electrons/DN
  (background 800 DN, dots 2800 DN) plus 2 DN read noise — the level at which the phase
  estimator's angle std is the published 4.56 µrad (camera noise is the only source of angle
  noise in this model);
- stage jitter: an independent, frame-to-frame rigid translation of the sample, std
  ``JITTER`` (nm, x and y), which makes up the rest of the published 1.8 nm (x) and 2.4 nm (y)
  and leaves the angle alone. Every estimator here follows a nm-scale rigid translation of the
  scene one-to-one, so the jitter is added to the measured positions rather than rendered.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

import hpjax
from hpjax.estimate import finder_centre
from hpjax.render import expose

PIXEL_PITCH = 3.45
"""Camera pixel pitch (µm)."""
MAGNIFICATION = 5.0
PIXEL_SIZE = PIXEL_PITCH / MAGNIFICATION
"""Object-side pixel size (µm/px): 0.69."""
PERIOD = 40.0
"""Code period λ (µm)."""
N_MODULES = 33
"""17 periods."""
PSF_SIGMA = 1.2
"""PSF σ (px): a 5×/NA 0.14 objective at 550 nm, σ ≈ 0.21 λ/NA = 0.83 µm."""
FPS = 20.0
BITS = 12
BACKGROUND = 800.0
CONTRAST = 2000.0
"""Substrate and dot levels: 800 and 2800 DN of 4095."""
GAIN = 0.33
"""Equivalent photon level (electrons/DN): 920 e⁻ at the dot level (the full noise.py run's
calibration: 0.327)."""
READ_NOISE = 2.0
"""Read noise (DN)."""
JITTER = (1.43, 2.15)
"""Stage jitter std (nm) in x and y (the full noise.py run's calibration)."""
SHAPE = (1100, 1100)
"""Image (px): the code and a quiet zone at small angles."""
ROTATION_SHAPE = (1400, 1400)
"""Image (px) that holds the code at any angle."""
SNAPSHOT = 1024
"""Snapshot of the phase estimator (px): the smallest standard size holding the code."""
CENTRE = (550.31, 549.73)
"""Code position (px) in a SHAPE image, off the pixel grid."""


def code() -> hpjax.HPCode:
    return hpjax.HPCode(N_MODULES, PERIOD)


def camera(shape=SHAPE, gain: float = GAIN, read_noise: float = READ_NOISE,
           noisy: bool = True) -> hpjax.Camera:
    """The camera (DN); ``noisy=False`` gives the ideal float camera of the same geometry."""
    common = dict(pixel_size=PIXEL_SIZE, psf_sigma=PSF_SIGMA, background=BACKGROUND,
                  contrast=CONTRAST)
    if not noisy:
        return hpjax.Camera(tuple(shape), **common)
    return hpjax.Camera(tuple(shape), **common, gain=gain, read_noise=read_noise, bits=BITS)


def signal(pose: hpjax.Pose, shape=SHAPE) -> jax.Array:
    """Noise-free image (DN, float) of the code at ``pose`` (px, rad)."""
    return hpjax.render_image(code(), pose, camera(shape, noisy=False))


EXPOSE_CHUNK = 4
"""Frames exposed per compiled call: every count reuses one compiled program (a frame's noise
depends on its key alone, so the chunking changes no value)."""


@jax.jit
def _expose_many(sig, keys, cam):
    return jax.vmap(lambda k: expose(sig, cam, k))(keys)


def exposures(sig, key, n: int, cam: hpjax.Camera) -> np.ndarray:
    """``n`` independent 12-bit frames (DN) of the noise-free image ``sig``."""
    keys = jax.random.split(key, n)
    pad = -n % EXPOSE_CHUNK
    keys = jnp.concatenate([keys, jnp.repeat(keys[-1:], pad, axis=0)]) if pad else keys
    out = [np.asarray(_expose_many(sig, keys[i:i + EXPOSE_CHUNK], cam))
           for i in range(0, n + pad, EXPOSE_CHUNK)]
    return np.concatenate(out)[:n]


def jitter(key, n: int, std_nm=JITTER) -> np.ndarray:
    """(n, 2) stage jitter (px) in x, y."""
    std = np.asarray(std_nm, float) * 1e-3 / PIXEL_SIZE
    return np.asarray(jax.random.normal(key, (n, 2))) * std


def coarse(frame: np.ndarray) -> hpjax.Pose:
    """Coarse pose (px, rad) from the finders (``finder_centre``): the rough pose of the phase
    method and the finder-edge baseline itself. NaNs when no code is found."""
    found = finder_centre(frame, n_modules=N_MODULES)
    if len(found) != 1:
        return hpjax.Pose(math.nan, math.nan, math.nan)
    p = found[0]
    return hpjax.Pose(float(p.x), float(p.y), float(p.theta))


def _crop(frame, cx, cy, size):
    ox, oy = int(round(cx)) - size // 2, int(round(cy)) - size // 2
    rows, cols = frame.shape
    ox, oy = min(max(ox, 0), cols - size), min(max(oy, 0), rows - size)
    return frame[oy:oy + size, ox:ox + size], ox, oy


def phase(frames, rough, chunk: int = 4, size: int = SNAPSHOT) -> np.ndarray:
    """Phase-method poses (px, rad), (n, 3), of ``frames`` (n, rows, cols) from rough poses.

    ``rough`` is one :class:`hpjax.Pose` for all frames or a list (one per frame). Each
    snapshot is ``size`` px around the rough centre; :func:`hpjax.estimate_phase` (defaults)
    runs on batches of ``chunk`` snapshots. Rows of failed estimates (status ≠ ok) are NaN.
    """
    frames = np.asarray(frames)
    n = frames.shape[0]
    roughs = list(rough) if isinstance(rough, (list, tuple)) else [rough] * n
    out = np.full((n, 3), np.nan)
    for i0 in range(0, n, chunk):
        idx = list(range(i0, min(i0 + chunk, n)))
        out[idx] = _phase_chunk(frames, roughs, idx, chunk, size)
    return out


def _phase_chunk(frames, roughs, idx, chunk, size):
    """Poses (len(idx), 3) of the frames ``idx``: snapshots around their rough poses, padded to
    ``chunk`` (one compiled estimator for every count; the padding changes no value)."""
    snaps, offs, rx, ry, rt = [], [], [], [], []
    for i in idx + [idx[-1]] * (chunk - len(idx)):
        r = roughs[i]
        if not np.all(np.isfinite([r.x, r.y, r.theta])):
            r = roughs[0]
        s, ox, oy = _crop(frames[i], float(r.x), float(r.y), size)
        snaps.append(s)
        offs.append((ox, oy))
        rx.append(float(r.x) - ox)
        ry.append(float(r.y) - oy)
        rt.append(float(r.theta))
    est = hpjax.estimate_phase(np.stack(snaps), hpjax.Pose(np.array(rx), np.array(ry),
                                                           np.array(rt)),
                               np.full(chunk, PERIOD / PIXEL_SIZE), n_modules=N_MODULES)
    ok = np.asarray(est.status) == 0
    o = np.asarray(offs, float)
    vals = np.stack([np.asarray(est.pose.x) + o[:, 0], np.asarray(est.pose.y) + o[:, 1],
                     np.asarray(est.pose.theta)], axis=-1)
    return np.where(ok[:, None], vals, np.nan)[:len(idx)]


def pose_at(dx_nm: float = 0.0, dtheta: float = 0.0, theta0: float = 0.01,
            centre=CENTRE) -> hpjax.Pose:
    """Pose of the code displaced by ``dx_nm`` (nm, along image x) and rotated by ``dtheta``
    (rad) from the reference pose (``centre`` px, ``theta0`` rad)."""
    return hpjax.Pose(jnp.asarray(centre[0] + dx_nm * 1e-3 / PIXEL_SIZE),
                      jnp.asarray(float(centre[1])), jnp.asarray(theta0 + dtheta))
