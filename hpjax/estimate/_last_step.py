"""The last step of :func:`hpjax.detect`: maximum-likelihood refinement where noise matters.

The phase estimate alone is within 1e-6 px of the truth on noise-free images but, on noisy
ones, 1.2–3× above the Cramér–Rao bound depending on the code design (the efficiency study);
:func:`hpjax.refine` reaches the bound. :func:`refine_measured` refines a frame's markers with
a camera whose noise (read noise, gain where measurable) is estimated from the image itself
(:func:`hpjax.estimate_noise`), plus the quantisation noise of an integer image; with
``refine="auto"`` it does so only where the estimated noise makes the bound larger than the
phase estimate's own noise-free error.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from ..render._camera import Camera
from ._gray import as_gray_image
from ._marker import Marker
from ._noise import NoiseEstimate, estimate_noise
from ._refine import refine

__all__ = ["AUTO_NOISE_TO_CONTRAST", "check_refine_option", "noise_camera", "refine_measured",
           "worth_refining"]

AUTO_NOISE_TO_CONTRAST = 1e-3
"""``refine="auto"`` refines when the estimated pixel noise std exceeds this fraction of the
code's contrast: the bound is then ≳ 5e-5 px (an N = 33 code with 4 px modules), far above the
phase estimate's error on noise-free images (≤ 1e-6 px), and the refinement gains 20–65 % in
std. Below it (noise-free, or a 12-bit image's quantisation alone) the phase estimate is kept."""


def check_refine_option(refine_option) -> bool | str | Camera:
    """``refine`` of :func:`hpjax.detect` checked: "auto", True, False or a :class:`Camera`."""
    if isinstance(refine_option, (bool, np.bool_)):
        return bool(refine_option)
    if isinstance(refine_option, Camera) or refine_option == "auto":
        return refine_option
    raise ValueError(f"refine must be 'auto', True, False or a Camera, got {refine_option!r}")


def _measured(markers: Sequence[Marker]) -> list[int]:
    return [i for i, m in enumerate(markers) if m.ok]


def noise_camera(image, markers: Sequence[Marker], psf_sigma: float = 1.0,
                 noise: NoiseEstimate | None = None) -> Camera:
    """The :class:`Camera` for :func:`hpjax.refine` of ``markers`` in ``image``: the image's
    own noise (``noise``, else :func:`hpjax.estimate_noise`; at least 1/√12 DN for integer
    images), the first measured marker's pixel size and polarity, PSF σ ``psf_sigma`` (px, a
    starting value)."""
    noise = estimate_noise(image, markers, psf_sigma=psf_sigma) if noise is None else noise
    read = noise.read_noise
    if np.asarray(image).dtype.kind in "iub":  # integer DN: at least the quantisation noise
        read = math.hypot(read, 1 / math.sqrt(12))
    first = markers[(_measured(markers) or [0])[0]]
    return Camera(noise.shape, pixel_size=float(first.pixel_size), psf_sigma=psf_sigma,
                  polarity=first.polarity, read_noise=read, gain=noise.gain)


def worth_refining(camera: Camera, noise: NoiseEstimate) -> bool:
    """Whether the pixel noise std of ``camera`` at the brighter of the image's two levels
    exceeds :data:`AUTO_NOISE_TO_CONTRAST` of their difference (the codes' contrast)."""
    contrast = abs(noise.levels[1] - noise.levels[0])
    var = float(camera.read_noise) ** 2
    if camera.gain is not None:
        var += max(max(noise.levels), 0.0) / float(camera.gain)
    return not contrast > 0 or math.sqrt(var) > AUTO_NOISE_TO_CONTRAST * contrast


def refine_measured(image, markers: Sequence[Marker], refine_option="auto", *,
                    psf_sigma: float = 1.0) -> list[Marker]:
    """``markers`` with the ok ones refined by :func:`hpjax.refine` (the others are passed
    through, and their codes masked out of the fits).

    ``refine_option``: False — none; True — all, with the camera of :func:`noise_camera`; a
    :class:`Camera` — all, with that camera; "auto" — with the estimated camera, when
    :func:`worth_refining` says the image's noise matters. Markers keep their order; a
    refined marker carries the ``refine_*`` quality entries.
    """
    refine_option = check_refine_option(refine_option)
    if refine_option is False or not _measured(markers):
        return list(markers)
    if isinstance(refine_option, Camera):
        camera = refine_option
    else:
        noise = estimate_noise(image, markers, psf_sigma=psf_sigma)
        camera = noise_camera(image, markers, psf_sigma, noise)
        if refine_option == "auto" and not worth_refining(camera, noise):
            return list(markers)
    return refine(as_gray_image(image), markers, camera)  # gray: RGB(A) images too
