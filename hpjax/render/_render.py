"""``render``: HP-code scene → continuous intensity → PSF → pixel integration → sensor."""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._pose import Pose
from ..layout import HPCode
from ._camera import Camera
from ._forward import chunk_size, image_windows, noise_free_image, window_reach
from ._sensor import expose
from ._validate import check_finite, check_memory


@eqx.filter_jit
def _render_one(codes, poses, camera, key, reaches, chunk, windows, grids):
    signal = noise_free_image(
        codes, poses, camera.shape, pixel_size=camera.pixel_size, psf_sigma=camera.psf_sigma,
        background=camera.background, contrast=camera.contrast, sign=camera.sign,
        quadrature=camera.quadrature, reaches=reaches, chunk=chunk, windows=windows,
        grids=grids)
    return expose(signal, camera, key)


def _as_lists(code, pose, camera):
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
    if not isinstance(camera, Camera):
        raise TypeError(f"render expects a Camera, got {type(camera).__name__}")
    return tuple(codes), poses


def scene_batch(poses, what: str = "render") -> tuple[int, ...]:
    """The batch shape, () or (B,) with B ≥ 1, of a scene's poses (their fields broadcast);
    ValueError for other shapes and for concrete non-finite values."""
    try:
        shape = np.broadcast_shapes(*(np.shape(f) for p in poses for f in (p.x, p.y, p.theta)))
    except ValueError:
        raise ValueError(f"{what}: the poses' fields do not broadcast to one batch") from None
    if len(shape) > 1:
        raise ValueError(f"{what}: pose fields must be scalars or 1-D batches, got shape {shape}")
    if shape and shape[0] == 0:
        raise ValueError(f"{what}: the pose batch is empty")
    for p in poses:
        for name, field in (("x", p.x), ("y", p.y), ("theta", p.theta)):
            check_finite(field, f"{what}: pose.{name}")
    return shape


def check_scene_memory(codes, camera: Camera, batch: int, what: str = "render") -> None:
    """ValueError before allocating when the images (and the codes' padded module grids, for
    non-separable layouts) would not fit in memory."""
    itemsize = np.dtype(jnp.result_type(float)).itemsize
    n_bytes = batch * camera.shape[0] * camera.shape[1] * itemsize
    for c in codes:
        if c.grid_factors() is None:
            n_bytes += (c.n_modules + 64) ** 2 * itemsize
    check_memory(3 * n_bytes, f"{what} of {batch}×{camera.shape[0]}×{camera.shape[1]} px")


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

    Each code is evaluated only on the square window around it outside which its coverage is
    exactly 0 (its circumscribed circle plus the PSF's reach), where that is smaller than the
    frame: the cost grows with the codes' area, not the frame's.

    Differentiable in pose, ``pixel_size``, ``psf_sigma``, ``background`` and ``contrast``
    (``jax.grad`` and ``jax.jacfwd``); jit-compiled; usable under ``jax.vmap``.

    Raises ``ValueError`` for a non-finite concrete pose, an empty or inconsistent pose batch
    and images that would not fit in memory (estimated before allocating); traced poses are not
    checked (a NaN pose then renders a NaN image).
    """
    codes, poses = _as_lists(code, pose, camera)
    batch = scene_batch(poses)
    check_scene_memory(codes, camera, int(np.prod(batch)))
    # arrays, not Python floats: filter_jit would treat floats as static (one compile per pose)
    poses = [Pose(*(jnp.broadcast_to(jnp.asarray(f), batch) for f in (p.x, p.y, p.theta)))
             for p in poses]
    reaches = tuple(window_reach(c, camera.pixel_size, camera.psf_sigma) for c in codes)
    # each code evaluated on the window around it where that is smaller than the image
    windows = image_windows(codes, camera.pixel_size, reaches, camera.shape)
    codes, grids = _traced_grids(codes)
    n_pix = camera.shape[0] * camera.shape[1]
    if batch == ():
        chunk = chunk_size(n_pix, camera.quadrature, codes, reaches)
        return _render_one(codes, poses, camera, key, reaches, chunk, windows, grids)
    (size,) = batch
    if key is not None and jnp.ndim(jax.random.key_data(key) if _is_typed_key(key) else key) == 1:
        key = jax.random.split(key, size)
    # vmap multiplies every per-chunk intermediate by the batch size: keep within the budget
    chunk = chunk_size(n_pix, camera.quadrature, codes, reaches, batch=size)
    return jax.vmap(
        lambda ps, k: _render_one(codes, ps, camera, k, reaches, chunk, windows, grids))(
        poses, key)


def _traced_grids(codes):
    """The codes as the compiled renderer's static arguments, and their module grids as
    arrays: an :class:`HPCode` stands in as its ID-0 twin with its own grid passed as an
    array, so that codes differing only in their ID share one compilation (separable grids,
    e.g. :class:`hpjax.DotPatch`, stay constant)."""
    static, grids = [], []
    for c in codes:
        if c.grid_factors() is not None:
            static.append(c)
            grids.append(None)
            continue
        grids.append(jnp.asarray(c.modules))
        static.append(dataclasses.replace(c, marker_id=0) if type(c) is HPCode else c)
    return tuple(static), tuple(grids)


def _is_typed_key(key) -> bool:
    return jnp.issubdtype(getattr(key, "dtype", None), jax.dtypes.prng_key)
