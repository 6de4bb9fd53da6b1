"""Dimensions shared by the model generator (make_models.py) and the scene's named targets:
the one place these numbers are typed. Vehicle frame: x forward, y left, z up, origin on the
cabin floor under the seat.

Importing this module is cheap (no OpenCV, no file writing): the scene reads it at run time,
the generator only when the files are regenerated.
"""

from __future__ import annotations

import math

# Seat top height and the pelvis pose on it (the "seat" frame of vehicle.sdf).
SEAT_TOP_Z = 0.50
PELVIS_ON_SEAT = (0.0, 0.0, 0.08)

# Steering wheel: rim centre, and the tilt of its plane from horizontal (axis up-back).
WHEEL_CENTER = (0.47, 0.0, 0.93)
WHEEL_TILT = 1.05          # rad

# Gear-shift lever on the centre console.
SHIFTER_BASE = (0.52, -0.30, 0.55)
SHIFTER_LENGTH = 0.20
SHIFTER_TILT = -0.35       # lever leans back towards the driver (rotation about y)

DASH_FACE_X = 0.58         # the dashboard's rear face


def shifter_handle_center() -> tuple[float, float, float]:
    """Centre of the shifter's handle (a sphere on the lever's top end)."""
    x, y, z = SHIFTER_BASE
    return (x - SHIFTER_LENGTH * math.sin(-SHIFTER_TILT), y,
            z + SHIFTER_LENGTH * math.cos(SHIFTER_TILT))
