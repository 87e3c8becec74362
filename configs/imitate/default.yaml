# The D2P planner trained by imitation on the default expert dataset (configs/collect/default.yaml, collected
# first unless --data is given), then evaluated in closed loop. Aimed at <= 30 minutes on the 2-core CPU, dataset
# included: the paper's D2P (`model=[default]`) took 29.6 min from nothing on the AVX2-only box on a fast day (fp32,
# ~280-300 training samples/s with the allocator tuned, d2p_rl/runtime.py: results, session 21) and 37.1 min on a slow
# one (session 34); this recipe trains at ~210 samples/s there: 35.5 min given the data plus 3.2 min of collection.
# Session 43 (the late merge on uint8, one merge per step: a step 0.86x the time): 31.9 min from nothing at seed 1,
# 36.6 min at seed 0 on a day whose box collected the same episodes 1.23x slower.
# D2P with the RSU's objects also merged into the ego stream's raster (configs/model/d2p_late.yaml): the only
# variant whose plans follow a pedestrian only the RSU shows (`d2p-rl probe`), +5.33 / +11.19 DS over `single` on
# `occlusion` at seeds 0 / 1 (results, session 35); `model=[default]` is the paper's D2P.
# With the auxiliary ego-occupancy head (configs/model/ego_aux.yaml): the ego tokens must also say where the
# pedestrians are, so neither init tried (seeds 0, 2) leaves the planner blind to them (results, session 38:
# seed 2 from 61.69 to 76.40 on `occlusion`, seed 0 80.72 -> 77.92; `single` gets the same head).
# With the late merge's latency compensation (configs/model/late_sync.yaml): the RSU's objects are moved by their
# velocity times the message's age before they are drawn into the ego raster, so a car at 8 m/s is no longer drawn
# up to 4.8 m behind where it is (results, session 51, seeds 0-3: D2P - `single` on `occlusion` +1.94 -> +3.57, SE
# over seeds 3.45 -> 1.24; with - without +1.63 (SE 3.91), within the noise at four seeds; the routes with a crash
# between our own connected vehicles 118 -> 90; `default` 75.20 -> 77.15).
# With the late merge's history alignment (configs/model/late_align.yaml): each RSU history frame is warped into the
# ego frame of its own step (`rsu_pose` composed with the `past_poses` observation), as each ego history frame is
# drawn; before, the RSU's objects in the oldest frame (0.8 s back) lay off by the ego's motion since then (results,
# session 52, seeds 0-3 on the same data: D2P - `single` on `occlusion` +3.57 -> +6.20, SE over seeds 2.33; with -
# without +2.63 (SE 3.00), within the noise at four seeds; `default` 77.15 -> 76.48; a training step 1.15x).
# Over eight seeds of this recipe (0-4, 6-8; session 53): D2P - `single` on `occlusion` +5.80 (SE 1.71, t interval
# [+1.76, +9.85]), `default` 75.73 on average; given the data 21.1-25.9 min at seeds 4 and 6-8, 22.8-27.1 at 0, 1, 3.
model: [default, d2p_late, ego_aux, late_sync, late_align]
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
  # plans that brake or speed up by >= 3 m/s (~32 % of the samples with the starts and stops) are keyframes
  # too (results, session 21: full +1.86 / +7.57 paired over seeds 0 / 1, default +1.95 / +4.82)
  keyframe_speed_change: 3.0  # [m/s]
eval_config: default
eval_benchmark: default
eval_workers: 2
# Two DAgger rounds after the behaviour-cloning epochs: best.pt drives (the expert takes 30 % of the 2 s
# segments), the expert labels the states reached, training continues for 2 epochs on all data so far.
# 25.1-29.3 min from nothing on a machine with native bf16 (sessions 8-9, same computation; 37.3 min in
# session 5), 33.9 min on an AVX2-only one (fp32, session 10). A
# cheaper recipe (3 BC epochs, rounds of 80 episodes trained 1 epoch at lr x 0.5, 28.8 min in session 6)
# drove worse: held-out full DS 67.03 vs 71.73, paired -4.70 (SE 2.37), crashes 130 vs 75 (results).
# So did shorter rounds on all the new data and a quarter of the old (dagger.replay=0.25, 28.6 min from nothing):
# occlusion -7.71 / -6.59 DS at seeds 0 / 1, crashes 50 -> 74 / 31 -> 66 (results, session 36).
dagger:
  rounds: 2
  episodes: 60
  mix: 0.3
  epochs: 2
  lr_scale: 0.3
