# `make demo`: a small expert dataset (about 1-2 minutes): every scenario, 3 connected vehicles.
episodes: 20
seed: 0
scenarios: [occluded_crossing, unprotected_left, vru_emerging, right_turn_vru, dense_traffic, ghost_pedestrian]
env:
  n_vehicles: 3
  duration: 20.0
  vru_margin: 1.0  # [m] as default.yaml: datasets drawn with different margins cannot train one planner
latency_ms: [0, 200, 400]
packet_loss: [0.0, 0.2]
pose_noise: [0.0, 0.4]
policy: expert
workers: 2
