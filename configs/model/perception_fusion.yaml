# CoDriving-like perception-stage fusion: warped road BEV features fused into the ego BEV features with
# fixed learned per-channel weights, then one MotionNetwork + tokenizer. No purification (CoDriving has none).
name: perception_fusion
fusion: perception
purify: {kind: none}
