"""hpjax: differentiable rendering and sub-pixel phase measurement of HP-code fiducial markers.

The subpackages are :mod:`hpjax.render` (image formation), :mod:`hpjax.estimate` (finders,
phase estimator, ID decoding, detection, refinement), :mod:`hpjax.sensor` (CT-joint force
sensor), :mod:`hpjax.servo` (chip-alignment simulation), :mod:`hpjax.io` (images and tables) and
:mod:`hpjax.mask` (SVG / GDSII masks); everything a user needs is re-exported here.
"""

import importlib.metadata as _metadata

from . import estimate as estimate
from . import io as io
from . import mask as mask
from . import plot as plot
from . import render as render
from . import sensor as sensor
from . import servo as servo
from ._cache import enable_compilation_cache as enable_compilation_cache
from ._pose import Pose as Pose
from ._pose import wrap_angle as wrap_angle
from ._sharding import device_mesh as device_mesh
from ._sharding import estimate_sharded as estimate_sharded
from ._sharding import set_cpu_devices as set_cpu_devices
from ._sharding import sharded_map as sharded_map
from .bounds import CRLB as CRLB
from .bounds import crlb as crlb
from .estimate import EstimatorConfig as EstimatorConfig
from .estimate import Marker as Marker
from .estimate import NoiseEstimate as NoiseEstimate
from .estimate import PhaseEstimate as PhaseEstimate
from .estimate import RefineResult as RefineResult
from .estimate import detect as detect
from .estimate import estimate_noise as estimate_noise
from .estimate import estimate_phase as estimate_phase
from .estimate import refine as refine
from .estimate import refine_batch as refine_batch
from .estimate import relative_pose as relative_pose
from .layout import DotPatch as DotPatch
from .layout import HPCode as HPCode
from .render import Camera as Camera
from .render import render_image as render_image
from .track import TRACK_STATUS_NAMES as TRACK_STATUS_NAMES
from .track import Tracker as Tracker
from .track import TrackResult as TrackResult
from .track import TrackSpec as TrackSpec
from .track import TrackState as TrackState
from .track import track_run as track_run
from .track import track_step as track_step

try:
    __version__ = _metadata.version("hpjax")
except _metadata.PackageNotFoundError:  # running from a source tree
    __version__ = "0.0.0+local"
