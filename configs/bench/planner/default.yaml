# Per-stage planner latency (the paper's table) and training throughput of the CPU default and the
# paper-size planner. On a 2-core CPU the whole run takes about two minutes (paper-size training at
# batch 64 is about 12 s a step there).
models: [default, paper]
batch_sizes: [1]
n_vehicles: 3
warmup: 10
iters: 50
trim: 0.1
train_batch: 64
train_warmup: 1
train_iters: 5
device: auto
threads: null
seed: 0
