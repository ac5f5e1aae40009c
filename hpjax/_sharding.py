"""Scale-out over devices with JAX's own machinery: a 1-D device mesh, a sharded chunked map.

:func:`sharded_map` maps a per-element function over the leading (batch) axis of a pytree of
arrays: the batch is padded to a multiple of ``devices × chunk`` (repeating its last element),
placed on a 1-D :class:`jax.sharding.Mesh` (``jax.make_mesh``, axis ``"batch"``) with
``NamedSharding(mesh, PartitionSpec("batch"))``, and every device runs ``lax.map`` over its
shard ``chunk`` elements at a time (``vmap`` inside a chunk); the padding is dropped from the
outputs. By default each device runs the same single-device ``jit`` program on its shard
(dispatched asynchronously, so the devices work concurrently): the results are **identical bit
for bit** to one device's, for the same ``chunk``, at the price of one compilation per device.
``spmd=True`` instead compiles one ``jit(shard_map(...))`` program for the whole mesh; XLA's
SPMD partitioner optimises it differently from a one-device program (measured: ≈ 1e-14 px
differences in the sizing study), so it matches one device only to rounding. Memory is bounded:
at most ``chunk`` elements per device are in flight (a sweep that renders its images inside
``fn`` never holds them all), and ``block`` streams a large host batch through the devices
``block`` elements per pass.

**Several CPU devices** (tests, a many-core CPU): set ``jax.config.update("jax_num_cpu_devices",
N)`` right after ``import jax``, before any JAX computation (:func:`set_cpu_devices` does it and
says clearly when it is too late). On GPUs the devices are the GPUs.

**Several hosts**: start one process per host and call ``jax.distributed.initialize()`` (with
``coordinator_address``, ``num_processes``, ``process_id`` where the cluster does not supply
them) in every process before anything else; :func:`device_mesh` then spans every host's
devices (``jax.devices()`` is global), every process runs the same script on the same inputs,
each device computes its block, and the outputs are gathered onto every host
(``multihost_utils.process_allgather``). This path follows JAX's documented multi-process model
but is tested here on one host only.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import AxisType, Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

AXIS = "batch"

__all__ = ["device_mesh", "estimate_sharded", "set_cpu_devices", "sharded_map"]


def set_cpu_devices(n: int) -> None:
    """Make JAX's CPU backend expose ``n`` devices (``jax_num_cpu_devices``).

    Must run before JAX initialises its backends (before the first computation); raises
    ``ValueError`` with the reason when that has already happened and fewer CPU devices exist.
    Harmless on GPU machines (the GPUs stay the default devices).
    """
    from jax._src import xla_bridge

    n = int(n)
    if n < 1:
        raise ValueError(f"the number of devices must be ≥ 1, got {n}")
    if xla_bridge.backends_are_initialized():
        have = len(jax.devices("cpu"))
        if jax.default_backend() == "cpu" and have < n:
            raise ValueError(
                f"{n} devices requested but JAX is already initialised with {have} CPU "
                f"device(s); set jax.config.update('jax_num_cpu_devices', {n}) right after "
                "'import jax', before any JAX computation")
        return
    if jax.config.jax_num_cpu_devices < n:
        jax.config.update("jax_num_cpu_devices", n)


def device_mesh(devices: int | Sequence | Mesh | None = None) -> Mesh:
    """A 1-D mesh with axis ``"batch"`` (:func:`jax.make_mesh`, automatic sharding axis).

    ``devices``: None → every device (``jax.devices()``, all hosts after
    ``jax.distributed.initialize``); an int N → the first N; a sequence of devices → those; a
    :class:`jax.sharding.Mesh` → its devices, flattened onto ``"batch"`` (the mesh itself when
    it is already such a mesh). ``ValueError`` when more devices are asked for than exist.
    """
    if isinstance(devices, Mesh):
        if devices.axis_names == (AXIS,) and devices.axis_types == (AxisType.Auto,):
            return devices
        devices = list(devices.devices.flat)
    if devices is None:
        devs = jax.devices()
    elif isinstance(devices, (int, np.integer)):
        n = int(devices)
        have = jax.devices()
        if n < 1:
            raise ValueError(f"the number of devices must be ≥ 1, got {n}")
        if n > len(have):
            hint = (" (on a CPU, set jax_num_cpu_devices before JAX initialises: "
                    "hpjax.set_cpu_devices)" if have[0].platform == "cpu" else "")
            raise ValueError(f"{n} devices requested but only {len(have)} "
                             f"{have[0].platform} device(s) exist{hint}")
        devs = have[:n]
    else:
        devs = list(devices)
        if not devs:
            raise ValueError("an empty list of devices")
    return jax.make_mesh((len(devs),), (AXIS,), (AxisType.Auto,), devices=devs)


@functools.lru_cache(maxsize=64)
def _local_mapper(fn: Callable, chunk: int):
    """jit(lax.map(fn, chunk)): the per-device program of the exact mode."""
    return jax.jit(lambda xs: jax.lax.map(fn, xs, batch_size=chunk))


@functools.lru_cache(maxsize=64)
def _spmd_mapper(fn: Callable, mesh: Mesh, chunk: int):
    """jit(shard_map(lax.map(fn, chunk))) over ``mesh``: one SPMD program."""
    spec = P(AXIS)

    def local(xs):
        return jax.lax.map(fn, xs, batch_size=chunk)

    return jax.jit(jax.shard_map(local, mesh=mesh, in_specs=spec, out_specs=spec,
                                 check_vma=False))


def _put(a, sharding: NamedSharding):
    """``a`` as a global array with ``sharding`` (from host data on every process)."""
    if jax.process_count() == 1:
        return jax.device_put(a, sharding)
    if jnp.issubdtype(a.dtype, jax.dtypes.prng_key):
        data = np.asarray(jax.random.key_data(a))
        impl = jax.random.key_impl(a)
        arr = jax.make_array_from_callback(data.shape, sharding, lambda i: data[i])
        return jax.random.wrap_key_data(arr, impl=impl)
    host = np.asarray(a)
    return jax.make_array_from_callback(host.shape, sharding, lambda i: host[i])


def _to_host(a) -> np.ndarray:
    """A global array as one numpy array on this host (gathered from every process)."""
    if not a.is_fully_addressable:
        from jax.experimental import multihost_utils

        a = multihost_utils.process_allgather(a, tiled=True)
    return np.asarray(a)


def _run_exact(fn: Callable, chunk: int, part, sharding: NamedSharding):
    """Each device's shard through the same single-device program (asynchronous dispatch,
    so the devices run concurrently); the outputs assembled with ``sharding``."""
    run = _local_mapper(fn, chunk)
    leaves, tree = jax.tree.flatten(part)
    by_dev = [{sh.device: sh.data for sh in leaf.addressable_shards} for leaf in leaves]
    order = sorted(leaves[0].addressable_shards, key=lambda sh: sh.index[0].start or 0)
    outs = [jax.tree.flatten(run(tree.unflatten([d[sh.device] for d in by_dev])))
            for sh in order]
    out_tree = outs[0][1]
    n = leaves[0].shape[0]
    res = []
    for k in range(len(outs[0][0])):
        local = [o[0][k] for o in outs]
        if jax.process_count() == 1:
            res.append(np.concatenate([np.asarray(x) for x in local]))
        else:
            glob = jax.make_array_from_single_device_arrays((n,) + local[0].shape[1:],
                                                            sharding, local)
            res.append(_to_host(glob))
    return out_tree.unflatten(res)


def sharded_map(fn: Callable, inputs: Any, *, devices: int | Sequence | Mesh | None = None,
                mesh: Mesh | None = None, chunk: int = 16, block: int | None = None,
                spmd: bool = False) -> Any:
    """``fn`` applied to every element of ``inputs`` along its leading axis, sharded over devices.

    Parameters
    ----------
    fn : per-element function (one element of every leaf, without the batch axis → a pytree of
        numeric arrays); jit-able and vmap-able. Keep the same ``fn`` object between calls:
        the compiled program is cached per (``fn``, ``chunk``) (and mesh, with ``spmd``).
    inputs : pytree of arrays (numpy or JAX, PRNG key arrays too) sharing a leading batch
        axis of size B ≥ 1.
    devices, mesh : the devices (see :func:`device_mesh`; default every device), or a 1-D mesh.
    chunk : elements per ``lax.map`` step on each device (``vmap`` width): the memory in
        flight per device. The batch is padded to a multiple of ``n_devices × chunk`` (with
        copies of its last element, whose results are dropped); ``chunk`` is lowered to B
        when larger.
    block : None → one pass over the whole batch; an int → the batch is streamed through
        the devices at most ``block`` elements per pass (rounded up to a multiple of
        ``n_devices × chunk``), so device memory holds one block of inputs.
    spmd : False (default) → the batch is placed with ``NamedSharding(mesh, P("batch"))`` and
        every device runs the same single-device program (``jit(lax.map)``, compiled once per
        device) on its shard: results **identical bit for bit** to one device's at the same
        ``chunk``. True → one ``jit(shard_map(...))`` SPMD program over the mesh (compiled
        once); XLA's partitioner then optimises it differently from the one-device program,
        so results agree with one device's to rounding (≈ 1e-14 relative in float64), and
        exactly between any two meshes of ≥ 2 devices.

    Returns
    -------
    ``fn``'s output pytree as numpy arrays with a leading axis of size B (on every host).
    """
    mesh = device_mesh(mesh if mesh is not None else devices)
    leaves = jax.tree.leaves(inputs)
    if not leaves:
        raise ValueError("sharded_map needs at least one input array")
    sizes = {int(np.shape(a)[0]) if np.ndim(a) else -1 for a in leaves}
    if len(sizes) != 1 or -1 in sizes:
        raise ValueError(f"every input needs the same leading batch axis, got sizes {sizes}")
    b = sizes.pop()
    if b < 1:
        raise ValueError("sharded_map needs a batch of at least one element")
    chunk = max(1, min(int(chunk), b))
    unit = mesh.devices.size * chunk
    step = b if block is None else max(1, int(block))
    step = unit * math.ceil(step / unit)
    sharding = NamedSharding(mesh, P(AXIS))
    outs = []
    for start in range(0, b, step):
        stop = min(b, start + step)
        padded = unit * math.ceil((stop - start) / unit)
        if start == 0 and padded == b:
            part = jax.tree.map(lambda a: _put(a, sharding), inputs)
        else:
            idx = np.minimum(np.arange(start, start + padded), b - 1)
            part = jax.tree.map(lambda a, idx=idx: _put(a[idx], sharding), inputs)
        if spmd:
            out = jax.tree.map(_to_host, _spmd_mapper(fn, mesh, chunk)(part))
        else:
            out = _run_exact(fn, chunk, part, sharding)
        outs.append(jax.tree.map(lambda a, n=stop - start: a[:n], out))
    if len(outs) == 1:
        return outs[0]
    return jax.tree.map(lambda *a: np.concatenate(a), *outs)


@functools.lru_cache(maxsize=32)
def _estimate_one(n_modules: int, config):
    from .estimate import estimate_phase

    def one(args):
        snap, rough, period, sign = args
        return estimate_phase(snap, rough, period, n_modules=n_modules, polarity=sign,
                              config=config)

    return one


def estimate_sharded(snapshots, rough, pixel_period, *, n_modules: int = 33,
                     polarity="bright", config=None, devices: int | Sequence | Mesh | None = None,
                     mesh: Mesh | None = None, chunk: int = 16, block: int | None = None,
                     spmd: bool = False):
    """:func:`hpjax.estimate_phase` on a batch of snapshots, sharded over devices
    (:func:`sharded_map`).

    Same arguments and result as :func:`hpjax.estimate_phase` for a (B, S, S) batch (px, rad; scalar
    rough fields, period or polarity are broadcast; numpy fields), plus ``devices``/``mesh``,
    ``chunk`` (snapshots per ``lax.map`` step per device), ``block`` (stream a large host batch)
    and ``spmd`` of :func:`sharded_map`. Results are identical for any number of devices.
    """
    from ._pose import Pose
    from .estimate import EstimatorConfig
    from .estimate._phase import config_for_periods

    config = EstimatorConfig() if config is None else config
    snaps = snapshots if isinstance(snapshots, (np.ndarray, jax.Array)) else np.asarray(snapshots)
    if snaps.ndim != 3 or snaps.shape[-1] != snaps.shape[-2]:
        raise ValueError(f"snapshots must be (B, S, S), got shape {snaps.shape}")
    if not jnp.issubdtype(snaps.dtype, jnp.floating):
        snaps = snaps.astype(jnp.result_type(float))
    b, dtype = snaps.shape[0], snaps.dtype
    if isinstance(polarity, str):
        if polarity not in ("bright", "dark"):
            raise ValueError(f"polarity must be 'bright' or 'dark', got {polarity!r}")
        polarity = 1.0 if polarity == "bright" else -1.0

    def field(v):
        return jnp.broadcast_to(jnp.asarray(v, dtype), (b,))

    inputs = (snaps, Pose(field(rough.x), field(rough.y), field(rough.theta)),
              field(pixel_period), field(polarity))
    # the mapped estimator sees traced periods: fix its period-dependent choices here
    config = config_for_periods(config, snaps.shape[-1], np.asarray(inputs[2], float),
                                int(n_modules))
    return sharded_map(_estimate_one(int(n_modules), config), inputs, devices=devices,
                       mesh=mesh, chunk=chunk, block=block, spmd=spmd)
