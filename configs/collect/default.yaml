# The imitation dataset: the expert on every scenario of the suite with 3 connected vehicles, each
# episode's V2X link drawn from the ranges below. ~105 env steps and ~260 samples (61.6 kB each) per
# episode: 160 episodes are ~17k env steps, ~42k samples, ~2.5 GB, i.e. 4-7 min at 40-75 env steps/s
# (measured on the 2-core dev box: 32 steps/s under load 5, ~75 idle). Raise `episodes` and pass
# --resume to extend a dataset.
episodes: 160
seed: 0
scenarios: [occluded_crossing, unprotected_left, vru_emerging, right_turn_vru, dense_traffic, ghost_pedestrian]
env:
  n_vehicles: 3
  duration: 25.0
  vru_margin: 1.0  # [m] seen pedestrians and cyclists drawn 1 m larger: a 0.6 m pedestrian is 6-9 pixels, not one (results, sessions 34-35; the checkpoint records it)
latency_ms: [0, 200, 400, 600]
packet_loss: [0.0, 0.2]
pose_noise: [0.0, 0.6]
comm_range: 150.0
policy: expert
workers: 2  # episodes in parallel (spawned processes); the data does not depend on it
# Labels are the expert's plan from each state reached; half of every vehicle's 2 s segments it drives a
# DART-perturbed version of that plan (re-timed x0.6-1.35, shifted up to 0.8 m sideways), so the data
# shows how the expert recovers from the states a planner's own errors lead to.
labels: plan
perturb:
  prob: 0.5
  segment: 2.0  # [s]
  speed_scale: [0.6, 1.35]
  lateral: 0.8  # [m]
  ramp: 5
