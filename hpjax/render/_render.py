"""``render``: HP-code scene → continuous intensity → PSF → pixel integration → sensor."""

from __future__ import annotations

from collections.abc import Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._pose import Pose
from ..layout import HPCode
from ._camera import Camera
from ._optics import elements_per_pixel, scene_coverage, window_reach
from ._sensor import expose

CHUNK_BUDGET = 1 << 21
"""Elements of the largest intermediate per chunk of pixels (bounds memory)."""


def _chunk_size(n_pix: int, order: int, codes, reaches) -> int:
    c = max(64, CHUNK_BUDGET // elements_per_pixel(codes, reaches, order))
    return int(min(c, n_pix))


@eqx.filter_jit
def _render_one(codes, poses, camera, key, reaches, chunk):
    cov = scene_coverage(codes, poses, camera.pixel_size, camera.psf_sigma, camera.shape,
                         camera.quadrature, reaches, chunk)
    signal = camera.background + camera.sign * camera.contrast * cov
    return expose(signal, camera, key)


def _as_lists(code, pose):
    codes = list(code) if isinstance(code, (list, tuple)) else [code]
    poses = list(pose) if isinstance(pose, (list, tuple)) else [pose]
    if len(codes) != len(poses):
        raise ValueError(f"render got {len(codes)} codes but {len(poses)} poses")
    if not codes:
        raise ValueError("render needs at least one code")
    for c in codes:
        if not isinstance(c, HPCode):
            raise ValueError(f"render expects HPCode objects, got {type(c).__name__}")
    for p in poses:
        if not isinstance(p, Pose):
            raise ValueError(f"render expects Pose objects, got {type(p).__name__}")
    return tuple(codes), poses


def render_image(
    code: HPCode | Sequence[HPCode],
    pose: Pose | Sequence[Pose],
    camera: Camera,
    key: jax.Array | None = None,
) -> jax.Array:
    """Render an image of one or several HP codes.

    Parameters
    ----------
    code, pose : one code and its pose, or lists of them (a scene of several codes, each with
        its own pose; the coverages add, so codes should not overlap).
    camera : the imaging model (:class:`Camera`), giving the image shape and pixel size.
    key : a PRNG key; noise is drawn only when one is given.

    Returns
    -------
    The image (DN), ``camera.shape``; with a batched pose (fields of shape ``(B,)``), a batch
    ``(B, rows, cols)`` rendered under one compiled ``vmap`` (a single key is split per image).

    Differentiable in pose, ``pixel_size``, ``psf_sigma``, ``background`` and ``contrast``
    (``jax.grad`` and ``jax.jacfwd``); jit-compiled; usable under ``jax.vmap``.
    """
    codes, poses = _as_lists(code, pose)
    # arrays, not Python floats: filter_jit would treat floats as static (one compile per pose)
    poses = [Pose(jnp.asarray(p.x), jnp.asarray(p.y), jnp.asarray(p.theta)) for p in poses]
    reaches = tuple(window_reach(c, camera.pixel_size, camera.psf_sigma) for c in codes)
    chunk = _chunk_size(int(np.prod(camera.shape)), camera.quadrature, codes, reaches)
    batch = {np.ndim(p.x) for p in poses} | {np.ndim(p.y) for p in poses}
    if batch == {0}:
        return _render_one(codes, poses, camera, key, reaches, chunk)
    if batch != {1}:
        raise ValueError("pose fields must be scalars or 1-D batches of one length")
    size = np.shape(poses[0].x)[0]
    if key is not None and jnp.ndim(jax.random.key_data(key) if _is_typed_key(key) else key) == 1:
        key = jax.random.split(key, size)
    poses = [Pose(jnp.asarray(p.x), jnp.asarray(p.y), jnp.broadcast_to(p.theta, (size,)))
             for p in poses]
    # vmap multiplies every per-chunk intermediate by the batch size: keep within the budget
    chunk = max(64, chunk // size)
    return jax.vmap(lambda ps, k: _render_one(codes, ps, camera, k, reaches, chunk))(poses, key)


def _is_typed_key(key) -> bool:
    return jnp.issubdtype(getattr(key, "dtype", None), jax.dtypes.prng_key)
