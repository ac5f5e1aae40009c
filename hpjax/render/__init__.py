"""Differentiable image formation of HP codes: scene → PSF-blurred coverage → pixel integration
→ sensor (gain, shot and read noise, saturation, quantisation)."""

from ._camera import Camera as Camera
from ._forward import gauss_legendre as gauss_legendre
from ._render import render_image as render_image
from ._sensor import expose as expose
from ._sensor import straight_through_round as straight_through_round
