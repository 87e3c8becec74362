"""The observation and action contract between the env (``d2p_rl.envs``) and every planner.

Neither side imports the other; both import this module. Rasters are ``uint8`` in ``[0, 255]``:
binary layers use 0 / 255, velocity layers encode ``v`` [m/s] as ``128 + v * 127 / VELOCITY_SCALE``
(saturating at +-VELOCITY_SCALE, far above the intersection's 10 m/s speed limit). A planner reads a
raster as ``x.float() / 255``.
"""

from __future__ import annotations

from d2p_rl.geometry import RasterGrid

T_HIST = 5  # frames of history in every raster observation (1 s at 5 Hz)
T_FUTURE = 10  # waypoints in a plan (2 s at 5 Hz)
POLICY_DT = 0.2  # [s] between policy steps and between waypoints
VELOCITY_SCALE = 16.0  # [m/s] speed mapped to the full uint8 range of a velocity channel
VELOCITY_CODE_ZERO = 128  # the uint8 code of v = 0 (and of every pixel without an object)
VELOCITY_CODE_RANGE = 127  # codes from VELOCITY_CODE_ZERO to +-VELOCITY_SCALE
OBJECT_HALF = 127  # the largest code at or below 0.5 once divided by 255: a binary pixel above it is set

EGO_CHANNELS = ("drivable", "lane_lines", "route", "vehicles", "vrus", "visibility", "vx", "vy")
RSU_CHANNELS = ("drivable", "lane_lines", "vehicles", "vrus", "visibility", "vx", "vy", "intents")
# `intents` (RSU only): where the connected vehicles say they are going, reported to the RSU each step and relayed
# with its frame (env.intent: their routes' next metres, or their current plans); each is a vehicle-wide band along
# a polyline, INTENT_NEAR where the vehicle is fading to INTENT_FAR at the polyline's end (so the band also tells how
# soon it gets there), 0 elsewhere. A vehicle's copy never shows its own.
INTENT_NEAR, INTENT_FAR = 255, 128

# Vehicle view: 36 m ahead, 12 m behind, +-24 m sideways at 0.75 m/px -> 64 x 64.
EGO_GRID = RasterGrid(x_min=-12.0, x_max=36.0, y_min=-24.0, y_max=24.0, res=0.75)
# RSU view: centred on the intersection, +-32 m at 1 m/px -> 64 x 64.
RSU_GRID = RasterGrid(x_min=-32.0, x_max=32.0, y_min=-32.0, y_max=32.0, res=1.0)

COMMANDS = ("left", "straight", "right")  # one-hot order of the `command` observation

# Vehicle observation keys and shapes (T = T_HIST):
#   bev       uint8   [T, len(EGO_CHANNELS), *EGO_GRID.shape]   oldest frame first, current last
#   rsu_bev   uint8   [T, len(RSU_CHANNELS), *RSU_GRID.shape]   RSU frames as received, in the RSU frame
#   rsu_pose  float32 [3]  RSU frame's (x [m], y [m], yaw [rad]) in the ego frame, with pose noise
#   past_poses float32 [T, 3]  the vehicle's own pose at each history frame in its current frame (x [m], y [m],
#                              yaw [rad]), oldest first: odometry, without the pose noise of rsu_pose; the last row
#                              is (0, 0, 0), and rows before the episode's first step repeat its pose (the history
#                              repeats the first frame), so all rows are zero at the first step
#   rsu_valid float32 [1]  1 when the newest rsu_bev frame was received, else 0
#   rsu_age   float32 [1]  [s] age of the newest rsu_bev frame at delivery (0 when not valid)
#   target    float32 [2]  route target point in the ego frame [m]
#   command   float32 [3]  one-hot over COMMANDS
#   speed     float32 [1]  [m/s]
# RSU observation: bev uint8 [T, len(RSU_CHANNELS), *RSU_GRID.shape].
# Vehicle action: float32 [T_FUTURE, 2] waypoints (x, y) [m] in the ego frame, POLICY_DT apart.
# RSU action: float32 [G, G] in [0, 1], G = RSU_MASK_GRID; cells >= 0.5 are transmitted.
RSU_MASK_GRID = 8

VEHICLE_OBS_KEYS = ("bev", "rsu_bev", "rsu_pose", "past_poses", "rsu_valid", "rsu_age", "target", "command", "speed")
