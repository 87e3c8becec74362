# D2P with the RSU's objects also merged into the ego raster (fusion `planning_late`, d2p_rl/model/fusion.py):
# the road stream and the planning-stage fusion of `default`, plus late (object-level) fusion at the ego
# stream's input, so an object only the RSU sees (the pedestrian behind a parked car) is drawn where the ego
# would see it. Compose onto a size: `model=[default,d2p_late]`.
# The merge is `late_fusion`'s (PlannerConfig.late, its defaults: vehicles + vrus by max, vx / vy, nearest warp).
name: d2p_late
fusion: planning_late
