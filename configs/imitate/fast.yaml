# The default D2P pipeline cut to fit 30 minutes on the 2-core CPU, dataset included: 3 behaviour-cloning
# epochs instead of 5 and 1 epoch per DAgger round instead of 2 (same data, same rounds).
model: [default]
data: default
epochs: 3
batch_size: 64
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
eval_config: default
eval_benchmark: default
eval_workers: 2
# Two DAgger rounds after the behaviour-cloning epochs: best.pt drives (the expert takes 30 % of the 2 s
# segments), the expert labels the states reached, training continues for 1 epoch on all data so far.
dagger:
  rounds: 2
  episodes: 80
  mix: 0.3
  epochs: 1
  lr_scale: 0.3
