# Seconds-long collection for tests and CI: 2 short episodes, 2 vehicles.
episodes: 2
seed: 0
scenarios: [occluded_crossing, vru_emerging]
env:
  n_vehicles: 2
  duration: 4.0
latency_ms: [0, 200, 400]
packet_loss: [0.0, 0.3]
pose_noise: [0.0, 0.6]
