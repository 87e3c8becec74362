# About a minute: a tiny planner on a few collected episodes, then a 2-route closed-loop check.
model: [tiny]
data: smoke
epochs: 2
batch_size: 16
val_fraction: 0.3
log_every: 2
loss:
  router_anneal_steps: 10
eval_config: smoke
eval_benchmark: smoke
eval_workers: 1
