"""The microscope: camera geometry, common-mode vibration and slow drift, window rendering.

World frame: the bench, in µm, with the camera's nominal axes; the image centre sits at the
world origin at t = 0. At time t the camera is displaced by c(t) (µm) and turned by φ(t) (rad),
so a world pose (p, θ) appears in the image at

    p_img = centre + R(−φ)·(p − c)/s,    θ_img = θ − φ,

with s the pixel size (µm/px). c(t) = drift·t + vibration(t), φ(t) = φ₀ + drift_θ·t +
vibration_θ(t). This motion is *common mode*: it moves both codes in the image alike, so the
relative pose of the two codes does not see it, while a code measured once does (the published
observation, André et al., IEEE T-ASE 2022).

Only the snapshot window around each code is rendered (its own S×S window, both codes drawn in
it, so the neighbour's edge is there as in a full frame): the renderer is shift-equivariant
and the sensor noise is per pixel, so this equals cutting the window out of a full frame.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from .._pose import Pose
from ..render import Camera, render_image
from ._robot import as_float, rotation


def _arr(default):
    return eqx.field(converter=as_float, default=default)


class Microscope(eqx.Module):
    """Camera and microscope of the assembly cell.

    Attributes
    ----------
    frame_shape : (rows, cols) of the camera frame (px). Static.
    pixel_size : s (µm/px). Static (the renderer needs it concrete).
    psf_sigma : σ of the Gaussian PSF (px). Static.
    window : side S (px, even) of the rendered/measured window around each code. Static.
    neighbours : draw the other code too in each window (as in a full frame: at d = 680 µm
        the neighbour's edge is 14 px inside a 128 px window; it moves the estimate by
        ≈ 1e-7 px); False draws only the window's own code, ≈ 40 % cheaper. Static.
    quadrature : Gauss–Legendre order of the pixel-aperture integral (1: the pixel centre;
        on these images it moves the estimate by < 1e-6 px from order 4, far below the noise,
        at 1/5 of the cost). Static.
    background, contrast : substrate level and dot contrast (DN). Static.
    gain : electrons per DN for shot noise (None: none). Static.
    read_noise : read-noise std (DN). Static.
    bits : quantisation bits (None: float images). Static.
    rotation : φ₀, the true angle (rad) of the camera axes from the world axes.
    vibration_rms : rms (µm) of the common-mode vibration along each image axis.
    vibration_rotation_rms : rms (rad) of the camera's rotational vibration.
    vibration_frequency : resonance (Hz) of the microscope stand.
    vibration_damping : damping ratio ζ of that resonance.
    drift : slow camera drift velocity (µm/s, µm/s, rad/s).
    """

    frame_shape: tuple[int, int] = eqx.field(static=True, default=(480, 640))
    pixel_size: float = eqx.field(static=True, default=6.5)
    psf_sigma: float = eqx.field(static=True, default=1.0)
    window: int = eqx.field(static=True, default=128)
    neighbours: bool = eqx.field(static=True, default=True)
    quadrature: int = eqx.field(static=True, default=1)
    background: float = eqx.field(static=True, default=600.0)
    contrast: float = eqx.field(static=True, default=2000.0)
    gain: float | None = eqx.field(static=True, default=2.0)
    read_noise: float = eqx.field(static=True, default=8.0)
    bits: int | None = eqx.field(static=True, default=12)
    rotation: Float[Array, ""] = _arr(5e-3)
    vibration_rms: Float[Array, ""] = _arr(0.5)
    vibration_rotation_rms: Float[Array, ""] = _arr(5e-5)
    vibration_frequency: Float[Array, ""] = _arr(2.0)
    vibration_damping: Float[Array, ""] = _arr(0.15)
    drift: Float[Array, "3"] = _arr((0.05, -0.03, 2e-6))

    @property
    def centre(self) -> tuple[float, float]:
        """Image centre (x, y) in px."""
        rows, cols = self.frame_shape
        return (cols - 1) / 2, (rows - 1) / 2

    def window_camera(self) -> Camera:
        """The :class:`hpjax.Camera` of one S×S window.

        Built with concrete fields even under ``jit`` (``ensure_compile_time_eval``): the
        renderer needs a concrete pixel size and σ to draw only the modules near each pixel
        (with traced ones it draws the whole grid, 4× slower here).
        """
        with jax.ensure_compile_time_eval():
            return Camera(
                (self.window, self.window), pixel_size=self.pixel_size,
                psf_sigma=self.psf_sigma, background=self.background, contrast=self.contrast,
                gain=self.gain, read_noise=self.read_noise, bits=self.bits,
                quadrature=self.quadrature,
            )

    def vibration(self, n_frames: int, dt: float, key) -> Float[Array, "n 3"]:
        """Common-mode vibration (µm, µm, rad) at each frame.

        Stationary Gaussian noise shaped by a second-order resonance |H(f)|² =
        1 / ((1 − (f/f₀)²)² + (2ζf/f₀)²) (flat below f₀: stand sway; a peak at f₀), scaled to
        the requested rms per axis (circular over the run, so every frame has that rms).
        """
        dtype = self.drift.dtype
        f = jnp.abs(jnp.fft.fftfreq(n_frames, dt)).astype(dtype)
        r = f / self.vibration_frequency
        h2 = 1.0 / ((1 - r**2) ** 2 + (2 * self.vibration_damping * r) ** 2)
        h = jnp.sqrt(h2 / jnp.mean(h2))  # unit variance after filtering
        w = jax.random.normal(key, (3, n_frames), dtype)
        y = jnp.real(jnp.fft.ifft(jnp.fft.fft(w, axis=-1) * h[None], axis=-1))
        rms = jnp.stack([self.vibration_rms, self.vibration_rms, self.vibration_rotation_rms])
        return (y * rms[:, None]).T

    def camera_motion(self, t, vibration):
        """Camera displacement c (µm, 2) and angle φ (rad) at time t (s)."""
        c = self.drift[:2] * t + vibration[:2]
        phi = self.rotation + self.drift[2] * t + vibration[2]
        return c, phi

    def to_image(self, pose_world: Float[Array, "3"], c, phi) -> Float[Array, "3"]:
        """Image pose (px, px, rad) of a world pose (µm, µm, rad)."""
        cx, cy = self.centre
        p = rotation(-phi) @ (pose_world[:2] - c) / self.pixel_size
        return jnp.stack([p[0] + cx, p[1] + cy, pose_world[2] - phi])

    def to_world(self, pose_image: Float[Array, "3"], c, phi) -> Float[Array, "3"]:
        """World pose (µm, µm, rad) of an image pose (px, px, rad)."""
        cx, cy = self.centre
        d = jnp.stack([pose_image[0] - cx, pose_image[1] - cy]) * self.pixel_size
        p = rotation(phi) @ d + c
        return jnp.stack([p[0], p[1], pose_image[2] + phi])


def render_window(microscope: Microscope, codes, poses_image, origin, key):
    """Render the S×S window at integer ``origin`` (col, row) with the given codes in it.

    ``poses_image`` : (K, 3) image poses (px, px, rad) of the K codes. Returns (S, S) (DN).
    """
    o = origin.astype(poses_image.dtype)
    poses = [Pose(p[0] - o[0], p[1] - o[1], p[2]) for p in poses_image]
    return render_image(list(codes), poses, microscope.window_camera(), key=key)


def render_windows(microscope: Microscope, codes, poses_image, origins, key):
    """The windows of all K codes, (K, S, S) (DN): window i at ``origins[i]`` (col, row) holds
    code i, and the other codes too when ``microscope.neighbours``."""
    keys = jax.random.split(key, len(codes))
    if microscope.neighbours:
        return jax.vmap(lambda o, k: render_window(microscope, codes, poses_image, o, k))(
            origins, keys)
    return jnp.stack([render_window(microscope, [c], poses_image[i:i + 1], origins[i], keys[i])
                      for i, c in enumerate(codes)])
