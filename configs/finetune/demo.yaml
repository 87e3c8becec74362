# `make demo`: 5 minutes of PPO on the imitation planner (default training env and held-out benchmark),
# evaluated before and after.
algo: ppo
env:
  n_vehicles: 3
  scenario: any
channel:
  latency_ms: 200
  packet_loss: 0.1
  pose_noise: 0.2
frames_per_batch: 400
total_frames: 0
max_minutes: 5.0
workers: 2
ppo:
  lr: 1.0e-5
  init_std: 0.1
  target_kl: 0.05
eval_config: default
eval_benchmark: default
eval_workers: 2
eval_every: 0
eval_at_start: true
