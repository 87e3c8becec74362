# A few minutes on a CPU: short 2-vehicle episodes, 2 PPO iterations of 120 frames, the 2-route smoke benchmark.
algo: ppo
env:
  n_vehicles: 2
  scenario: any
  duration: 6.0
frames_per_batch: 120
total_frames: 240
workers: 1
ppo:
  epochs: 2
  minibatch_size: 30
  critic_warmup: 0
eval_config: smoke
eval_benchmark: smoke
eval_workers: 1
eval_every: 0
eval_at_start: true
