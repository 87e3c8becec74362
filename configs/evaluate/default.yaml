# d2p-rl evaluate: the default benchmark with 3 connected vehicles and a mildly imperfect V2X link.
benchmark: default
policy: expert
episodes: 1
workers: 2
env:
  n_vehicles: 3
channel:
  latency_ms: 200
  packet_loss: 0.1
  pose_noise: 0.2
# Trained planners (--checkpoint, and the closing evaluations of imitate / finetune) fuse every new plan with
# their last 5 (temporal ensembling, d2p_rl/imitation/ensemble.py); `ensemble.window=1` drives each plan as
# predicted. Scripted policies (--policy) ignore it.
ensemble:
  window: 6
  decay: 0.2  # [1/step] weight exp(-decay * age) of a plan `age` policy steps old
  fusion: mean  # or medoid: the recent plan closest to the others (FUSIONS in d2p_rl/imitation/ensemble.py)
