# Does the planner react to the pedestrians and cyclists the RSU shows before the ego sees them? The first six
# routes of the two occlusion scenarios whose hazard is a VRU stepping out from behind a parked car or a corner
# (ghost_pedestrian, vru_emerging), driven as `evaluate --checkpoint` drives them. ~1-2 min for the default planner.
benchmark: occlusion
scenarios: [ghost_pedestrian, vru_emerging]
routes: 6
kind: vrus
threshold: 0.1  # [m]
