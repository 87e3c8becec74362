# Ablation "w/o Channel-wise Purification": every road feature channel enters the road MotionNetwork.
name: no_purify
purify: {kind: none}
