"""The ego vehicle of every NAVSIM evaluation, nuPlan's Chrysler Pacifica: its dimensions, stated once.

Lengths are measured from the rear axle, the point NAVSIM's ego poses describe; `navsim_io.pdm.ego` turns them
into footprints.
"""

WIDTH = 1.1485 * 2.0
FRONT_LENGTH = 4.049  # rear axle -> front bumper
REAR_LENGTH = 1.127  # rear axle -> rear bumper
LENGTH = FRONT_LENGTH + REAR_LENGTH
HEIGHT = 1.777
HALF_LENGTH = LENGTH / 2.0
HALF_WIDTH = WIDTH / 2.0
REAR_AXLE_TO_CENTER = HALF_LENGTH - REAR_LENGTH  # 1.461 m
WHEEL_BASE = 3.089
