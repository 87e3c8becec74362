# A few seconds: tiny planner, few iterations (tests and CI).
models: [tiny]
batch_sizes: [1]
n_vehicles: 3
warmup: 1
iters: 3
trim: 0.0
train_batch: 4
train_warmup: 1
train_iters: 1
device: auto
threads: null
seed: 0
