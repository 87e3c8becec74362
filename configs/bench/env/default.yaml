# d2p-rl bench env: stock intersection-multi-agent-v1 vs ours, 3 vehicles (+ RSU), 300 steps each
steps: 300
warmup: 10
seed: 0
env:
  n_vehicles: 3
  scenario: dense_traffic
channel:
  latency_ms: 200
  packet_loss: 0.1
  pose_noise: 0.2
