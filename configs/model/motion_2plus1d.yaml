# Overlay: factorised (2+1)D MotionNetworks in both streams (e.g. "paper+motion_2plus1d").
name: motion_2plus1d
ego_motion: {variant: 2plus1d}
road_motion: {variant: 2plus1d}
