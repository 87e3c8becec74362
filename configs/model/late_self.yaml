# The late fusions' merge drops the RSU's drawing of the receiving vehicle itself (LateFusionConfig.self_box,
# d2p_rl/model/fusion.py: ObjectMerge): the RSU draws every car, the ego too, and after 0-600 ms of latency that
# drawing lies on and up to ~5 m behind the ego, a third of the RSU-only vehicle pixels of a merged raster
# (results, session 39); with `late_sync` it is moved onto the ego. Box: the 5 x 2 m car, 600 ms at 8 m/s behind it, 0.5 m of pose noise about it.
# Compose onto a late fusion: `model=[default,d2p_late,ego_aux,late_self]`.
name: late_self
late:
  self_box: [-7.5, 3.0, 1.5]  # [x_min, x_max, half_width] [m], ego frame
