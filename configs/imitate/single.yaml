# The single-agent baseline (no road stream), trained exactly like configs/imitate/default.yaml
# (rsu_dropout has nothing to drop there).
model: [default, single]
data: default
epochs: 5
batch_size: 128
precision: bf16  # autocast of the training forward (AMX/AVX-512 bf16 on this CPU); the planning head stays fp32
rsu_dropout: 0.2  # a fifth of the training samples lose the RSU stream: the ego stream must drive on its own
val_fraction: 0.1
val_batches: 20
log_every: 10
checkpoint_every: 100
optim:
  lr: 1.4e-3  # 1e-3 at batch 64, sqrt-scaled to batch 128
  warmup_steps: 50
loss:
  lambda_router: 0.03
  router_anneal_steps: 500
  lambda_moe: 0.01
eval_config: default
eval_benchmark: default
eval_workers: 2
# Two DAgger rounds after the behaviour-cloning epochs: best.pt drives (the expert takes 30 % of the 2 s
# segments), the expert labels the states reached, training continues for 2 epochs on all data so far.
dagger:
  rounds: 2
  episodes: 80
  mix: 0.3
  epochs: 2
  lr_scale: 0.3
