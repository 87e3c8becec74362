# Overlay: the paper's full 3D-convolution MotionNetworks in both streams (e.g. "default+motion_3d").
name: motion_3d
ego_motion: {variant: 3d}
road_motion: {variant: 3d}
