"""The constants the PDM scorer shares with the rest of the project (nuPlan / NAVSIM values).

One definition of each: the ego vehicle (nuPlan's Chrysler Pacifica, `get_pacifica_parameters`),
the 10 Hz simulation step, NAVSIM's `StateIndex` layout of an ego state vector, and the sizes and
enumerations of a `ScoringScene`. `pdm.scene`, `pdm.build`, `pdm.simulate`, `pdm.metrics`, `pdm.metrics_v2`,
`pdm.pdm_closed`, the data readers and the synthetic world import them from here.
"""

from __future__ import annotations

# --- nuPlan Chrysler Pacifica (rear-axle frame) -------------------------------------------------
EGO_WIDTH = 2.297  # [m]
EGO_FRONT_LENGTH = 4.049  # [m] rear axle -> front bumper
EGO_REAR_LENGTH = 1.127  # [m] rear axle -> rear bumper
EGO_LENGTH = EGO_FRONT_LENGTH + EGO_REAR_LENGTH  # [m] 5.176
EGO_WHEEL_BASE = 3.089  # [m]
EGO_REAR_AXLE_TO_CENTER = 1.461  # [m] rear axle -> box centre, along the heading

# --- PDMS v1 = NC * DAC * (5 EP + 5 TTC + 2 C) / 12: the weights of its averaged sub-metrics ---------
WEIGHT_EP, WEIGHT_TTC, WEIGHT_C = 5.0, 5.0, 2.0

# --- Time -------------------------------------------------------------------------------------------
DT = 0.1  # [s] 10 Hz: simulation, observation and comfort-metric step
NUM_POSES = 40  # NAVSIM proposal_sampling.num_poses: 40 x 0.1 s (41 states incl. t = 0)

# --- NAVSIM StateIndex (an ego state vector, velocities / accelerations at the rear axle, ego frame)
STATE_DIM = 11
X, Y, HEADING, VX, VY, AX, AY, STEER, STEER_RATE, ANG_VEL, ANG_ACC = range(STATE_DIM)

# --- ScoringScene sizes and enumerations -------------------------------------------------------------
NUM_OBS_STEPS = 51  # 10 Hz, t = 0..5 s (v1 observation); v2 uses the first 41
NUM_HISTORY_10HZ = 16  # t = -1.5 ... 0.0 s
AGENT_TYPES = ("vehicle", "pedestrian", "bicycle")  # nuPlan AGENT_TYPES (ego excluded)
STATIC_TYPES = ("traffic_cone", "barrier", "czone_sign", "generic_object")
ALL_TYPES = AGENT_TYPES + STATIC_TYPES
AREA_ROADBLOCK, AREA_INTERSECTION, AREA_CARPARK = 0, 1, 2
DEFAULT_SPEED_LIMIT = 15.0  # [m/s] PDM-Closed fallback
EDGE_BLOCK = 8  # polygon edges are also stored in blocks of this many (fast point-in-polygon)
MAP_RADIUS = 100.0  # [m] drivable-area map: objects touching the 200 m square around the ego centre
