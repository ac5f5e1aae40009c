"""Visual servoing of two-part micro-assembly (chip alignment), simulated end to end.

The published experiment (André et al., IEEE T-ASE 2022): a stick-slip robot aligns an upper
glass chip (HP code 2) to a lower one (HP code 1) under a microscope, with the control law
v = −γ·L⁺·e, q̇ = J⁻¹(q)·v on the task error e = pose(code 2 in code-1 axes) − d. Here the
stage (:class:`Stage`), the microscope with common-mode vibration and drift
(:class:`Microscope`) and the controller (:class:`Controller`) form one ``jax.lax.scan``
(:func:`servo_loop`) that renders and measures both codes in every frame with hpjax;
:func:`simulate` checks the settings and runs it compiled; :func:`summarize` gives settling
times and steady-state figures; :func:`tune_gain` tunes γ by gradient descent through the
differentiable loop. Units: µm, rad, s; image poses in px.
"""

from ._control import Controller as Controller
from ._control import command as command
from ._control import interaction_matrix as interaction_matrix
from ._control import robot_jacobian as robot_jacobian
from ._loop import ESTIMATE_FAILED as ESTIMATE_FAILED
from ._loop import JUMP as JUMP
from ._loop import OK as OK
from ._loop import OUT_OF_VIEW as OUT_OF_VIEW
from ._loop import STATUS_NAMES as STATUS_NAMES
from ._loop import ServoSetup as ServoSetup
from ._loop import ServoTrace as ServoTrace
from ._loop import servo_loop as servo_loop
from ._robot import Stage as Stage
from ._robot import stage_displacement as stage_displacement
from ._robot import stage_step as stage_step
from ._scene import Microscope as Microscope
from ._simulate import TOLERANCE as TOLERANCE
from ._simulate import ServoError as ServoError
from ._simulate import ServoSummary as ServoSummary
from ._simulate import ServoWarning as ServoWarning
from ._simulate import check_setup as check_setup
from ._simulate import simulate as simulate
from ._simulate import status_message as status_message
from ._simulate import summarize as summarize
from ._tune import GainTuning as GainTuning
from ._tune import settling_objective as settling_objective
from ._tune import tune_gain as tune_gain
