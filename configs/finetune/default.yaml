# d2p-rl finetune --algo ppo --checkpoint PATH: PPO on the AR decoder and MoE routers, an hour on a laptop CPU.
# Training env = the conditions of configs/evaluate/default (3 vehicles, 200 ms latency, 10 % loss, 0.2 pose
# noise), every scenario, seeds [0, 10000); evaluation on the held-out default benchmark (seeds >= 10000).
algo: ppo
env:
  n_vehicles: 3
  scenario: any
channel:
  latency_ms: 200
  packet_loss: 0.1
  pose_noise: 0.2
train_seed_start: 0
train_seed_end: 10000
frames_per_batch: 1200  # ~35 s of 2-worker collection: rollout DS over ~30 finished routes
total_frames: 0
max_minutes: 60.0
workers: 2
ppo:
  epochs: 4
  minibatch_size: 64
  lr: 1.0e-5
  target_kl: 0.05
  critic_lr: 1.0e-3
  init_std: 0.1  # [m]: usable since the follower reads speed as progress along the heading
  anchor: l1
  anchor_coeff: 0.1
  critic_warmup: 1
eval_config: default
eval_benchmark: default
eval_workers: 2
eval_every: 10
eval_at_start: true
