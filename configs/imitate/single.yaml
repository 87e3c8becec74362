# The single-agent baseline (no road stream), trained exactly like configs/imitate/default.yaml
# (rsu_dropout has nothing to drop there).
model: [default, single, ego_aux]  # the ego-occupancy head too, as default.yaml
data: default
epochs: 4
batch_size: 64
precision: auto  # bf16 autocast where native (AMX / AVX512-BF16 here, CUDA), else fp32; the head stays fp32
in_memory: true  # the datasets in RAM (~61 kB per sample, ~4.5 GB after two DAgger rounds): vectorised batches
rsu_dropout: 0.2  # a fifth of the training samples lose the RSU stream: the ego stream must drive on its own
val_fraction: 0.1
val_batches: 40
log_every: 20
checkpoint_every: 200
optim:
  lr: 1.0e-3
  warmup_steps: 100
loss:
  lambda_router: 0.03
  router_anneal_steps: 1000
  lambda_moe: 0.01
  # starts from standstill and stops (losses.keyframes, ~17 % of the samples) weigh 3x: the copycat
  # planner otherwise stays stopped and brakes late (results, session 14: full +9.29 / +1.78 over 2 seeds)
  keyframe_weight: 3.0
  # as default.yaml: plans that brake or speed up by >= 3 m/s are keyframes too (measured for D2P, results, session 21)
  keyframe_speed_change: 3.0  # [m/s]
eval_config: default
eval_benchmark: default
eval_workers: 2
# Two DAgger rounds after the behaviour-cloning epochs: best.pt drives (the expert takes 30 % of the 2 s
# segments), the expert labels the states reached, training continues for 2 epochs on all data so far.
dagger:
  rounds: 2
  episodes: 60
  mix: 0.3
  epochs: 2
  lr_scale: 0.3
