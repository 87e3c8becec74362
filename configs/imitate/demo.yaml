# `make demo`: the default D2P planner for two epochs on the demo dataset, then the default benchmark.
# D2P with the RSU's objects also merged into the ego stream's raster (configs/model/d2p_late.yaml): the only
# variant whose plans follow a pedestrian only the RSU shows (`d2p-rl probe`), +5.33 / +11.19 DS over `single` on
# `occlusion` at seeds 0 / 1 (README, session 35); `model=[default]` is the paper's D2P.
model: [default, d2p_late]
data: demo
epochs: 2
batch_size: 64
precision: auto
in_memory: true
val_fraction: 0.15
log_every: 10
optim:
  lr: 1.0e-3
  warmup_steps: 30
loss:
  router_anneal_steps: 100
  keyframe_weight: 3.0  # as the default config
  keyframe_speed_change: 3.0  # [m/s]
eval_config: default
eval_benchmark: default
eval_workers: 2
