"""Frame-to-frame tracking of HP codes: one compiled step per frame, ``lax.scan``-able.

:func:`track_step` / :func:`track_run` are the pure, jit-compiled pieces (:mod:`._step`);
:class:`Tracker` is the host loop that seeds them from :func:`hpjax.detect` and re-detects lost
codes (:mod:`._tracker`).
"""

from ..estimate._frame import FrameStatus as FrameStatus
from ._step import _TRACES as _TRACES
from ._step import EMPTY as EMPTY
from ._step import LOST_ESTIMATE as LOST_ESTIMATE
from ._step import LOST_JUMP as LOST_JUMP
from ._step import LOST_OUT_OF_FRAME as LOST_OUT_OF_FRAME
from ._step import LOST_SIGNAL as LOST_SIGNAL
from ._step import TRACK_OK as TRACK_OK
from ._step import TRACK_STATUS_NAMES as TRACK_STATUS_NAMES
from ._step import TrackResult as TrackResult
from ._step import TrackSpec as TrackSpec
from ._step import TrackState as TrackState
from ._step import track_run as track_run
from ._step import track_step as track_step
from ._tracker import Tracker as Tracker
