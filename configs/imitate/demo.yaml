# `make demo`: the default D2P planner for two epochs on the demo dataset, then the default benchmark.
# The model of default.yaml (D2P + the RSU's objects merged into the ego raster, moved by their velocity times the
# message's age, each history frame warped at its own step's pose + the ego-occupancy head);
# `model=[default]` is the paper's.
model: [default, d2p_late, ego_aux, late_sync, late_align]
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
