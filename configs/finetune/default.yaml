# d2p-rl finetune --algo ppo --checkpoint PATH: PPO on the AR decoder and MoE routers, an hour on a laptop CPU.
# Training env = the conditions of configs/evaluate/default (3 vehicles, 200 ms latency, 10 % loss, 0.2 pose
# noise), every scenario, seeds [0, 10000); evaluation on held-out routes (seeds >= 10000).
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
# Checkpoints are chosen on the 300-route full benchmark (seeds 20000+, ~1.5 min per evaluation here): a DS on
# the 60-route default benchmark has a standard error of ~4, and the two disagreed by 10 DS on one checkpoint.
eval_benchmark: full
eval_workers: 2
eval_every: 20
eval_at_start: true
