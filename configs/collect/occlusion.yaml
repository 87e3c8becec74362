# Extra expert data on the occlusion scenarios (the four of `configs/eval/occlusion.yaml`, where a challenger is
# hidden from the vehicles and the RSU sees it), with the contrast plan (`contrast_gap`, needed by
# `loss.contrast_weight`) and stop perturbations (restarts from standstill, session 32). Its own seed (33): none of
# its env seeds is one of the default dataset's or a benchmark route's (tests/imitation/test_collect.py).
# Used beside the default data as `extra_data` (results, session 33): one epoch of fine-tuning with it makes the RSU
# worth +7.52 DS to D2P on `occlusion` over four seeds (+3.47 with the same amount of the default mix) and puts D2P
# 6.12 DS above `single` fine-tuned the same way (SE 1.85), D2P's own DS unchanged and `single` 1.7 lower; with
# another fine-tune seed at two of the four bases the gap is 4.63 (SE 1.72).
# ~2-2.5 min, ~49.7k samples, ~2.9 GB.
# Only what differs from CollectConfig's defaults (which `default.yaml` writes out: 160 episodes, the same V2X ranges
# and DART perturbations).
seed: 33
scenarios: [ghost_pedestrian, vru_emerging, right_turn_vru, occluded_crossing]
env:
  duration: 25.0  # [s]
  vru_margin: 1.0  # [m] as default.yaml: datasets drawn with different margins cannot train one planner
contrast: expert_ego
workers: 2
perturb:
  stop_prob: 0.3  # a third of the perturbed segments brake to a standstill instead
