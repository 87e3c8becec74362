# D2P with the RSU's objects also merged into the ego raster (fusion `planning_late`, d2p_rl/model/fusion.py):
# the road stream and the planning-stage fusion of `default`, plus late (object-level) fusion at the ego
# stream's input, so an object only the RSU sees (the pedestrian behind a parked car) is drawn where the ego
# would see it. Compose onto a size: `model=[default,d2p_late]`.
name: d2p_late
fusion: planning_late
late:
  object_channels: [vehicles, vrus]
  velocity_channels: [vx, vy]
  warp_mode: nearest
