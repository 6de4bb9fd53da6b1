"""Dimensions shared by the model generator (make_models.py) and the ground truth (the named
targets of diagram/ground_truth.py): the one place these numbers are typed. Metres and radians;
vehicle frame: x forward, y left, z up, origin on the cabin floor under the seat.

Importing this module is cheap (no OpenCV, no file writing): the ground truth reads it at run
time; the generator, which imports OpenCV, only runs to rewrite the files.
"""

from __future__ import annotations

import math

# Seat top height and the pelvis pose on it (the "seat" frame of vehicle.sdf).
SEAT_TOP_Z = 0.50
PELVIS_ON_SEAT = (0.0, 0.0, 0.08)

# The robot's thighs (the "knees" the head sees), boxes on the pelvis: the left one's centre in
# the pelvis frame (the right one's is mirrored in y) and their size.
THIGH_CENTER = (0.24, 0.11, -0.02)
THIGH_SIZE = (0.46, 0.13, 0.13)

# Steering wheel: a torus rim around WHEEL_CENTER in a plane tilted WHEEL_TILT from horizontal
# (its axis points up and back, at the driver), with a cylindrical hub on the axis.
WHEEL_CENTER = (0.47, 0.0, 0.93)
WHEEL_TILT = 1.05
WHEEL_RIM_RADIUS = 0.17           # centre to the rim's centre line
WHEEL_TUBE_RADIUS = 0.016         # the rim's cross-section
WHEEL_HUB_RADIUS = 0.05
WHEEL_HUB_LENGTH = 0.05
# Pitch (rotation about y) of the wheel frame in the vehicle frame; the wheel frame's x-y plane
# is the wheel's plane, its z the wheel's axis.
WHEEL_PITCH = WHEEL_TILT - math.pi / 2 + math.pi

# Gear-shift lever on the centre console, with a sphere for a handle on its top end.
SHIFTER_BASE = (0.52, -0.30, 0.55)
SHIFTER_LENGTH = 0.20
SHIFTER_TILT = -0.35              # lever leans back towards the driver (rotation about y)
SHIFTER_HANDLE_RADIUS = 0.035

# The dashboard's rear face (towards the driver): its x and its bottom and top edges.
DASH_FACE_X = 0.58
DASH_BOTTOM_Z = 0.58
DASH_TOP_Z = 0.92


def wheel_point(angle: float, radius: float = WHEEL_RIM_RADIUS) -> tuple[float, float, float]:
    """The point at ``angle`` (about the wheel's axis, from the wheel frame's x) on the circle
    of ``radius`` around the wheel centre in the wheel's plane, in the vehicle frame."""
    c, s = math.cos(WHEEL_PITCH), math.sin(WHEEL_PITCH)
    lx, ly = radius * math.cos(angle), radius * math.sin(angle)
    wx, wy, wz = WHEEL_CENTER
    return (wx + c * lx, wy + ly, wz - s * lx)


def wheel_axis() -> tuple[float, float, float]:
    """The wheel frame's z (the wheel's axis) in the vehicle frame."""
    return (math.sin(WHEEL_PITCH), 0.0, math.cos(WHEEL_PITCH))


def shifter_handle_center() -> tuple[float, float, float]:
    """Centre of the shifter's handle (a sphere on the lever's top end)."""
    x, y, z = SHIFTER_BASE
    return (x - SHIFTER_LENGTH * math.sin(-SHIFTER_TILT), y,
            z + SHIFTER_LENGTH * math.cos(SHIFTER_TILT))


# The right hand: a box hanging from the wrist pitch axis along the hand link's -z. Its -x face
# is the palm: the r_palm frame sits at that face's centre, its +z out of the palm.
HAND_SIZE = (0.05, 0.09, 0.08)          # m: thickness (x), width (y), length (z)
HAND_CENTER_Z = -0.05                   # m, box centre below the wrist axis
PALM_POINT_Z = -0.10                    # m, the r_hand point (the 2013 notes' /right_f1_base)


# The hand's two fingers: plates hinged on the palm face's long edges (along the hand's length,
# the r_palm frame's x), one on each side (y = ±HAND_SIZE[1]/2). Angle 0 points a finger
# straight out of the palm; positive angles turn its tip inwards, towards the other finger.
# Open, they lie swept back along the hand's sides, so the palm is still a flat face that can
# touch a surface; closed, they wrap the rim's tube (about 0.9 rad) or the shifter's ball
# (about 0.25 rad). One joint is actuated, the other follows it (a coupler constraint).
FINGER_LENGTH = 0.05                    # m, hinge to tip (tips meet at 0.9 rad, past the tube)
FINGER_WIDTH = 0.025                    # m, along the hinge (narrow: a straight finger
                                        # meets the curved rim near one point)
FINGER_THICKNESS = 0.008                # m
FINGER_OPEN = -3.1                      # rad (flat along the sides: 5 mm proud of them)
FINGER_CLOSED = 1.3                     # rad, the joint's upper limit
