"""CT-joint force–displacement sensor (André et al., IEEE T-ASE 2022).

Stiffness model (:class:`CTJoint`), force and displacements from the two codes' pose streams
(:func:`measure`, :func:`relative_pose`, :func:`detect_contact`), calibration by gradient
fitting (:func:`calibrate`, :func:`fit_thickness`, :func:`aggregate`), object stiffness from a
compression (:func:`identify_stiffness`, :class:`FibreContact`), and the simulated experiments
in :mod:`hpjax.sensor.simulate`. SI units; poses in px/rad with the pixel size in µm/px.
"""

from . import simulate as simulate  # noqa: E402, I001  (uses the names above)
from ._calibrate import STATUS_MESSAGES as STATUS_MESSAGES
from ._aggregate import Aggregate as Aggregate
from ._aggregate import Summary as Summary
from ._aggregate import aggregate as aggregate
from ._calibrate import CalibrationResult as CalibrationResult
from ._calibrate import FitStatus as FitStatus
from ._calibrate import ThicknessResult as ThicknessResult
from ._calibrate import calibrate as calibrate
from ._calibrate import fit_thickness as fit_thickness
from ._fibre import FibreContact as FibreContact
from ._identify import IDENTIFY_STATUS as IDENTIFY_STATUS
from ._identify import IdentifyStatus as IdentifyStatus
from ._identify import StiffnessFit as StiffnessFit
from ._identify import identify_stiffness as identify_stiffness
from ._joint import CTJoint as CTJoint
from ._measure import Contact as Contact
from ._measure import Reading as Reading
from ._measure import contact_threshold as contact_threshold
from ._measure import detect_contact as detect_contact
from ._measure import measure as measure
from ._measure import relative_pose as relative_pose
from ._measure import repeatability as repeatability
