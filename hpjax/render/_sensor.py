"""Sensor stage: light levels → shot and read noise → saturation → quantisation (DN)."""

from __future__ import annotations

import jax
import jax.numpy as jnp


def straight_through_round(x):
    """``round(x)`` forward, identity gradient (``x + stop_gradient(round(x) − x)``).

    Plain JAX (no ``custom_vjp``), so forward-mode differentiation works too.
    """
    return x + jax.lax.stop_gradient(jnp.round(x) - x)


def expose(signal, camera, key=None):
    """Apply the sensor model of ``camera`` to a noise-free ``signal`` image (DN).

    Noise is drawn only when a ``key`` is given: shot noise of variance ``signal/gain`` (DN²;
    reparameterised Gaussian, or exact Poisson with ``shot_noise="poisson"``) and Gaussian read
    noise of std ``read_noise`` (DN). Then full-well saturation, and quantisation to
    ``[0, 2**bits − 1]`` with a straight-through gradient when ``bits`` is set.
    """
    x = signal
    if key is not None:
        k_shot, k_read = jax.random.split(key)
        if camera.gain is not None:
            electrons = jnp.maximum(x, 0) * camera.gain
            if camera.shot_noise == "poisson":
                x = jax.random.poisson(k_shot, electrons).astype(x.dtype) / camera.gain
            else:
                z = jax.random.normal(k_shot, x.shape, x.dtype)
                # double where: sqrt'(0) = inf would turn the gradient of dark pixels into NaN
                lit = electrons > 0
                std = jnp.where(lit, jnp.sqrt(jnp.where(lit, electrons, 1.0)), 0.0)
                x = x + std / camera.gain * z
        z = jax.random.normal(k_read, x.shape, x.dtype)
        x = x + camera.read_noise * z
    if camera.full_well is not None:
        x = jnp.minimum(x, camera.full_well / camera.gain)
    if camera.bits is not None:
        x = straight_through_round(jnp.clip(x, 0.0, camera.full_scale))
    return x
