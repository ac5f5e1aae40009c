"""Fine phase estimation, coarse detection, ID decoding, baselines and refinement."""

from ._baselines import centroid_centre as centroid_centre
from ._baselines import finder_centre as finder_centre
from ._decode import decode as decode
from ._detect import detect as detect
from ._detect import extract_snapshot as extract_snapshot
from ._finders import find_finders as find_finders
from ._finders import group_triples as group_triples
from ._marker import Marker as Marker
from ._noise import NoiseEstimate as NoiseEstimate
from ._noise import estimate_noise as estimate_noise
from ._phase import STATUS_NAMES as STATUS_NAMES
from ._phase import EstimatorConfig as EstimatorConfig
from ._phase import PhaseEstimate as PhaseEstimate
from ._phase import crop_size as crop_size
from ._phase import estimate_phase as estimate_phase
from ._phase import with_band_window as with_band_window
from ._refine import REFINE_STATUS as REFINE_STATUS
from ._refine import RefineResult as RefineResult
from ._refine import RefineStatus as RefineStatus
from ._refine import refine as refine
from ._refine import refine_batch as refine_batch
from ._relative import relative_pose as relative_pose
