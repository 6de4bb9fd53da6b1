"""The reach's names where they were before diagram/reach/ (issue 24): the system is
diagram.reach.integrator.JacobianTransposeIntegrator, the maths diagram.reach.maths."""

from __future__ import annotations

from diagram.reach.collision_terms import ARM_BODIES, HAND_PARTS
from diagram.reach.intake import ON_ROBOT, TOUCH_RADIUS
from diagram.reach.integrator import (
    APPROACHES,
    HAND_BODY,
    MODES,
    PALM_FRAME,
    PELVIS,
    JacobianTransposeIntegrator,
)
from diagram.reach.kinematics import finite_difference_jacobian
from diagram.reach.maths import (
    jacobian_transpose_step,
    palm_alignment,
    palm_pose_error,
    smooth_move,
    straight_step,
)
from diagram.reach.sequencer import CONTACT_WINDOW, RELEASE_TIMEOUT
from diagram.types import ReachStatus

__all__ = ["APPROACHES", "ARM_BODIES", "CONTACT_WINDOW", "HAND_BODY", "HAND_PARTS", "MODES",
           "ON_ROBOT", "PALM_FRAME", "PELVIS", "RELEASE_TIMEOUT", "TOUCH_RADIUS",
           "JacobianTransposeIntegrator", "ReachStatus", "finite_difference_jacobian",
           "jacobian_transpose_step", "palm_alignment", "palm_pose_error", "smooth_move",
           "straight_step"]
