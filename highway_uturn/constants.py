"""Physical constants of the 1:4-scale U-turn scenario: the single source of truth.

Every bound, size, radius, the goal and the control period used by the environment, the
HJ shield and the planners come from here (spec §1–§2, §6). Units: metres, radians,
seconds. States are ``[px, py, theta, v]``, controls ``[w, a]`` (yaw rate, acceleration).

This module imports nothing but the standard library and numpy, so that ``shield`` and
``planners`` can read the scenario's numbers without pulling in highway-env.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np


class ControlBox(NamedTuple):
    """Axis-aligned bounds of a control ``[w, a]`` (rad/s, m/s²)."""

    w_min: float
    w_max: float
    a_min: float
    a_max: float

    @property
    def low(self) -> np.ndarray:
        return np.array([self.w_min, self.a_min])

    @property
    def high(self) -> np.ndarray:
        return np.array([self.w_max, self.a_max])


# --- time ---------------------------------------------------------------------------
DT = 0.1  # control period (s)
EPISODE_STEPS = 100  # 10 s episodes

# --- controls and speeds ------------------------------------------------------------
EV_CONTROL_BOX = ControlBox(-math.pi / 3, math.pi / 3, -1.0, 1.0)
HV_CONTROL_BOX = ControlBox(-math.pi / 18, math.pi / 18, -1.0, 1.0)
SPEED_MIN = 0.0  # ours: nobody reverses
SPEED_MAX = 4.0  # ours: the HJ grid's speed range

# --- footprints ---------------------------------------------------------------------
VEHICLE_LENGTH = 1.0
VEHICLE_WIDTH = 0.4
CIRCLE_RADIUS = 0.3  # dual-circle model: two circles per vehicle ...
CIRCLE_OFFSET = 0.25  # ... centred this far ahead of and behind the centre
POST_RADIUS = 0.1

# Paper's point model: the EV is a point, other objects' radii are inflated.
POINT_MODEL_HV_RADIUS = 0.6
POINT_MODEL_POST_RADIUS = 0.4
# Footprint (dual-circle) model: centre distance between circles minus this.
FOOTPRINT_HV_RADIUS = 2 * CIRCLE_RADIUS  # 0.6
FOOTPRINT_POST_RADIUS = CIRCLE_RADIUS + POST_RADIUS  # 0.4

# --- road ---------------------------------------------------------------------------
LANE_WIDTH = 1.5
Y_MIN, Y_MAX = -1.5, 1.5  # lateral road boundaries
UPPER_LANE_Y = 0.75  # westbound (theta = pi)
LOWER_LANE_Y = -0.75  # eastbound (theta = 0)
ROAD_X_MIN, ROAD_X_MAX = -25.0, 20.0  # extent of the road network

# Posts on the centre line y = 0 with an opening for the U-turn (ours, spec §2):
# 10 posts west of the opening and 10 east of it, 1 m apart.
OPENING_X_MIN, OPENING_X_MAX = 0.0, 3.0
POST_SPACING = 1.0
# The divider: "solid" joins adjacent posts of each row by a wall as thick as a post, so that the
# opening is the only way from one lane to the other; "posts" leaves the 1 m gaps between them.
DIVIDER_MODES = ("solid", "posts")
POSTS_XY = np.array(
    [[OPENING_X_MIN - POST_SPACING * i, 0.0] for i in range(10)][::-1]
    + [[OPENING_X_MAX + POST_SPACING * i, 0.0] for i in range(10)]
)
POSTS_XY.setflags(write=False)

# --- task ---------------------------------------------------------------------------
EV_INITIAL_STATE = np.array([2.0, 0.7, math.pi, 0.5])
GOAL_STATE = np.array([2.0, -0.7, 0.0, 0.5])  # target lane-keeping state (no px penalty)
EV_INITIAL_STATE.setflags(write=False)
GOAL_STATE.setflags(write=False)

# Success (spec §6): in the target lane-keeping state for this many consecutive steps.
SUCCESS_LATERAL_TOL = 0.2
SUCCESS_HEADING_TOL = math.pi / 3
SUCCESS_MIN_SPEED = 0.2
SUCCESS_HOLD_STEPS = 5

# HV scenario draws (spec §2, ours for the positions): speeds U[0.5, 2.0] m/s.
HV_COUNT = 2  # the paper's scene: HVs in the target lane (config "hv_count", 0..MAX_HV_COUNT)
ONCOMING_COUNT = 0  # ours: HVs in the EV's start lane (config "oncoming_count", 0..MAX_ONCOMING_COUNT)
HV_SPEED_RANGE = (0.5, 2.0)

# --- HV scenario and behaviour (ours; the environment's part, see docs/environment.md) ---
# Initial x positions (m) of the HVs in the lower lane centre (theta = 0), front HV first.
# Drawn uniformly from these ranges so that the HVs reach the opening (x in [0, 3]) while
# the EV turns: at U[0.5, 2] m/s the front HV arrives after 0.75-8 s. The paper's two
# ranges are 2 m apart; the six more of a dense scene fill the lane to its west end 1.5 m
# apart, so no two HVs ever start with overlapping footprints (bodies 1 m long).
HV_X_RANGES = ((-4.0, -1.5), (-9.0, -6.0), (-11.5, -10.5), (-14.0, -13.0), (-16.5, -15.5), (-19.0, -18.0),
               (-21.5, -20.5), (-24.0, -23.0))
MAX_HV_COUNT = len(HV_X_RANGES)
# Oncoming HVs: in the EV's start lane (upper, theta = pi), east of the EV (which starts at
# x = 2), driving west; they reach the opening after the EV could have turned (>= 2.5 s at
# 2 m/s) and then queue behind a waiting EV or pass the opening once it has left their lane.
ONCOMING_X_RANGES = ((8.0, 9.5), (11.0, 12.5), (14.0, 15.5), (17.0, 18.5))
MAX_ONCOMING_COUNT = len(ONCOMING_X_RANGES)
# The paper's three behaviours, drawn uniformly per HV and trial; "random" (bounded uniform
# random controls) is ours and only used when asked for.
HV_MODES_PAPER = ("cooperative", "oblivious", "adversarial")
HV_MODES = HV_MODES_PAPER + ("random",)

# Intelligent driver model scaled to the 1:4 world (stock highway-env values are for 5 m
# cars at highway speeds). Lengths scale by 1/4; times by sqrt(1/4) (Froude scaling, which
# keeps accelerations); accelerations stay inside the HV box [-1, 1] m/s².
IDM_ACC_MAX = HV_CONTROL_BOX.a_max  # 1.0 m/s² (stock 6)
IDM_COMFORT_ACC_MAX = 0.5  # a (stock 3): half the maximum, as in stock
IDM_COMFORT_ACC_MIN = HV_CONTROL_BOX.a_min  # -b = -1.0 m/s² (stock -5)
IDM_DISTANCE_WANTED = VEHICLE_LENGTH + 5.0 / 4  # 2.25 m centre to centre (stock 5 + 5)
IDM_TIME_WANTED = 0.75  # s (stock 1.5)
IDM_DELTA = 4.0  # velocity exponent (stock 4)

# HV lane keeping: heading reference -atan(K_LAT * lateral offset), yaw rate
# K_HEADING * heading error, clipped to the HV box.
HV_LANE_GAIN_LATERAL = 1.0  # 1/m
HV_LANE_GAIN_HEADING = 2.0  # 1/s

# Observation bounds on positions (m): anything reachable in an episode from the road
# (<= 4 m/s for 10 s) lies well inside; gymnasium warns about infinite bounds.
OBS_POSITION_BOUND = 100.0
