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


def fft_seconds(size: int, dtype=jnp.float64) -> float:
    """Best time (s) of one jit-compiled 2-D complex FFT of ``size``², the unit of the ratios."""
    cdt = jnp.complex64 if jnp.dtype(dtype) == jnp.float32 else jnp.complex128
    z = jax.random.normal(jax.random.key(2), (size, size), jnp.dtype(dtype)).astype(cdt)
    fft = jax.jit(jnp.fft.fft2).lower(z).compile()
    jax.block_until_ready(fft(z))  # warm-up
    times = []
    t0 = time.perf_counter()
    while len(times) < 200 and (len(times) < 5 or time.perf_counter() - t0 < 1.0):
        times.append(timed(fft, z)[0])
    return min(times)


def batched_fft_seconds(size: int, batch: int, dtype=jnp.float64) -> float:
    """Best time (s) per array of one jit-compiled 2-D complex FFT of a (batch, size, size)
    stack: the FFT of one snapshot as it costs inside a batch (a batch does not fit in cache)."""
    cdt = jnp.complex64 if jnp.dtype(dtype) == jnp.float32 else jnp.complex128
    z = jax.random.normal(jax.random.key(3), (batch, size, size), jnp.dtype(dtype)).astype(cdt)
    fft = jax.jit(jnp.fft.fft2).lower(z).compile()
    jax.block_until_ready(fft(z))  # warm-up
    times = []
    t0 = time.perf_counter()
    while len(times) < 50 and (len(times) < 3 or time.perf_counter() - t0 < 1.0):
        times.append(timed(fft, z)[0])
    return min(times) / batch
