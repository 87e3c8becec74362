# d2p-rl evaluate: the default benchmark with 3 connected vehicles and a mildly imperfect V2X link.
benchmark: default
policy: expert
episodes: 1
workers: 2
env:
  n_vehicles: 3
channel:
  latency_ms: 200
  packet_loss: 0.1
  pose_noise: 0.2
