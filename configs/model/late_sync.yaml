# The late fusions' merge moves every RSU object by its own velocity times the message's age before merging it
# (LateFusionConfig.compensate_latency, d2p_rl/model/warp.py: latency_shift): a frame received 600 ms late draws a
# car at 8 m/s 4.8 m behind where it is, beside the ego's own drawing of it when the ego sees it too. On the default
# data, of the RSU's vehicle pixels that the ego also sees, 47 % lie on the ego's own drawing of a vehicle at 600 ms
# and 75 % compensated (86 % at 0 ms, pose noise; results, session 51). Compose onto a late fusion:
# `model=[default,d2p_late,ego_aux,late_sync]`.
name: late_sync
late:
  compensate_latency: true
