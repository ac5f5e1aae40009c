"""Baselines of the paper's Fig. 5: centre from the finders, and the intensity centroid."""

import numpy as np

from hpjax import Camera, HPCode, Pose, render_image
from hpjax.estimate import centroid_centre, finder_centre


def test_finder_and_centroid_baselines_locate_the_code():
    code = HPCode(33, 6.0, marker_id=21)
    truth = Pose(160.3, 151.8, 0.4)
    img = np.asarray(render_image(code, truth, Camera((320, 320), pixel_size=1.0, psf_sigma=1.0)))
    (coarse,) = finder_centre(img)
    assert abs(float(coarse.x) - 160.3) < 0.5 and abs(float(coarse.y) - 151.8) < 0.5
    assert abs(float(coarse.theta) - 0.4) < 0.02
    c = centroid_centre(img, coarse, code, pixel_size=1.0)
    # the layout's own centroid offset (ID bits included) is removed, so it estimates the centre
    assert abs(float(c.x) - 160.3) < 0.1 and abs(float(c.y) - 151.8) < 0.1
    # a sub-pixel shift moves the centroid by the same amount (what the study measures)
    shifted = np.asarray(render_image(code, Pose(160.55, 151.8, 0.4),
                                Camera((320, 320), pixel_size=1.0, psf_sigma=1.0)))
    c2 = centroid_centre(shifted, coarse, code, pixel_size=1.0)
    assert abs((float(c2.x) - float(c.x)) - 0.25) < 0.02
