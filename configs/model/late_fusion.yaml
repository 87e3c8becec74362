# Late (object-level) fusion: RSU vehicles / VRUs / vx / vy warped into the ego raster and merged; one stream.
name: late_fusion
fusion: late
late:
  object_channels: [vehicles, vrus]
  velocity_channels: [vx, vy]
  warp_mode: nearest
