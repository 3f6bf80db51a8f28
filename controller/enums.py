"""The planner's enumerations: phases, modes, limiters, faults and abort reasons, by name and code.

One definition for everything that names them: the step function and the FMUs' variable table
(controller/), and the master's records, reports and run.mcap (grapple/, which imports this module
and no other of controller/: it holds nothing but the names, standard library only).
"""

from __future__ import annotations

from enum import IntEnum


class Phase(IntEnum):
    SEARCH = 0
    APPROACH = 1
    TRACK = 2
    ENTER = 3
    CAPTURE = 4
    HOLD = 5
    SAFE_STOP = 6
    RETREAT = 7  # an aborted entry backs out along the entry line to the tracking point, then tries again


class Mode(IntEnum):
    POSE_ONLY = 0  # paper section 2.1
    VELOCITY_FEEDBACK = 1  # paper section 2.2
    BASELINE = 2  # paper experiment 1: straight at the interface


class Limiter(IntEnum):
    TABLE1 = 0
    STRICT = 1
    DIRECTION = 2


class Fault(IntEnum):
    NONE = 0
    NON_FINITE_INPUT = 1
    VISION_STALE = 2
    GLOBAL_CAMERA_STALE = 3
    MARKER_LOST = 4
    STOP_REQUESTED = 5  # the stop_request input: a transport, drive or operator fault outside the FMU
    ATTEMPTS_EXHAUSTED = 6  # every capture attempt was aborted (abort_reason says why the last one was)
    IMPLAUSIBLE_INPUT = 7  # a finite input beyond its plausibility bound (plausible_* parameters)


class AbortReason(IntEnum):
    """Why the entry supervision ended an attempt (the abort_reason output keeps the latest)."""

    NONE = 0
    NO_PROGRESS = 1  # no advance along the entry line for entry_progress_time
    OFFSET = 2  # offset from the entry line above offset_abort_factor * corridor_L
    SINGULAR = 3  # smallest singular value of the weighted Jacobian below singularity_min
    OUT_OF_REACH = 4  # the capture point beyond the arm's reach: in ENTER, or for seek_timeout in TRACK
    GRASP_TIMEOUT = 5  # the fingers closed but grasp_confirmed did not come within gripper_close_time
    SEEK_TIMEOUT = 6  # APPROACH or RETREAT has not reached the tracking point within seek_timeout
