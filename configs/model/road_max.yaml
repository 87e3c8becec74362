# D2P whose road stream max-pools the RSU's object layers to its occupancy maps (MotionConfig.max_pool) instead
# of area-pooling them: a pedestrian the RSU sees, one 1 m pixel, keeps its full value in its 4 m cell instead
# of 1/16. The ego stream is unchanged, so `single` stays the same baseline. Compose: `model=[default,road_max]`.
name: road_max
road_motion: {max_pool: [vehicles, vrus]}
