# Seconds: one ghost_pedestrian route (the RSU shows the pedestrian before the vehicles do).
benchmark: occlusion
scenarios: [ghost_pedestrian]
routes: 1
kind: vrus
