# The ego stream max-pools its raster's vehicle and pedestrian layers into its occupancy maps
# (MotionConfig.max_pool) instead of area-pooling them: a pedestrian, one or two 0.75 m pixels, keeps its full
# value in its 6 m cell instead of ~1/64. The road_max overlay does the same for the road stream. Compose:
# `model=[default,road_max,ego_max]`, `model=[single,ego_max]`.
name: ego_max
ego_motion: {max_pool: [vehicles, vrus]}
