"""Timing helpers shared by the bench scripts (run as ``python bench/NAME.py``)."""

from __future__ import annotations

import time

import jax
import jax.numpy as jnp


def timed(fn, *args):
    """Wall time (s) of one call, waiting for the device, and its output."""
    t = time.perf_counter()
    out = jax.block_until_ready(fn(*args))
    return time.perf_counter() - t, out


def _best_fft(shape, dtype, max_calls: int, min_calls: int) -> float:
    """Best time (s) of a jit-compiled 2-D complex FFT of random data of ``shape`` (warmed up;
    at least ``min_calls`` calls, then more for up to 1 s)."""
    cdt = jnp.complex64 if jnp.dtype(dtype) == jnp.float32 else jnp.complex128
    z = jax.random.normal(jax.random.key(2), shape, jnp.dtype(dtype)).astype(cdt)
    fft = jax.jit(jnp.fft.fft2).lower(z).compile()
    jax.block_until_ready(fft(z))  # warm-up
    times = []
    t0 = time.perf_counter()
    while len(times) < max_calls and (len(times) < min_calls or time.perf_counter() - t0 < 1.0):
        times.append(timed(fft, z)[0])
    return min(times)


def fft_seconds(size: int, dtype=jnp.float64) -> float:
    """Best time (s) of one jit-compiled 2-D complex FFT of ``size``², the unit of the ratios."""
    return _best_fft((size, size), dtype, 200, 5)


def batched_fft_seconds(size: int, batch: int, dtype=jnp.float64) -> float:
    """Best time (s) per array of one jit-compiled 2-D complex FFT of a (batch, size, size)
    stack: the FFT of one snapshot as it costs inside a batch (a batch does not fit in cache)."""
    return _best_fft((batch, size, size), dtype, 50, 3) / batch


def cpu_timed(fn, *args):
    """Processor time (s, all threads of this process) of one call, waiting for the device,
    and its output: on a shared machine a steadier measure of the work than the wall time."""
    t = time.process_time()
    out = jax.block_until_ready(fn(*args))
    return time.process_time() - t, out


def fft_cpu_seconds(size: int, dtype=jnp.float64, calls: int = 100) -> float:
    """Best processor time (s) of one jit-compiled 2-D complex FFT of ``size``²."""
    cdt = jnp.complex64 if jnp.dtype(dtype) == jnp.float32 else jnp.complex128
    z = jax.random.normal(jax.random.key(2), (size, size), jnp.dtype(dtype)).astype(cdt)
    fft = jax.jit(jnp.fft.fft2).lower(z).compile()
    jax.block_until_ready(fft(z))
    return min(cpu_timed(fft, z)[0] for _ in range(calls))
