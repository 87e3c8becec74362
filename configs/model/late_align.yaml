# The late fusions' merge warps each RSU history frame with the RSU's pose in the ego frame of that frame's step
# (LateFusionConfig.align_history: rsu_pose composed with the past_poses observation), not the current one: every
# ego history frame is drawn at its own step's pose, so with the current pose the RSU's objects in the oldest frame
# (0.8 s back) lie off by the ego's motion since then, up to 8 m at 10 m/s. Compose onto a late fusion:
# `model=[default,d2p_late,ego_aux,late_sync,late_align]`.
name: late_align
late:
  align_history: true
