# Fast development benchmark: 4 seeds x 6 scenarios = 24 episodes, 72 routes with 3 vehicles (held out: seeds
# >= 10000). Until session 7 it had 5 scenarios (60 routes): ghost_pedestrian is appended last.
routes:
- {scenario: occluded_crossing, seed: 10000}
- {scenario: occluded_crossing, seed: 10001}
- {scenario: occluded_crossing, seed: 10002}
- {scenario: occluded_crossing, seed: 10003}
- {scenario: unprotected_left, seed: 10000}
- {scenario: unprotected_left, seed: 10001}
- {scenario: unprotected_left, seed: 10002}
- {scenario: unprotected_left, seed: 10003}
- {scenario: vru_emerging, seed: 10000}
- {scenario: vru_emerging, seed: 10001}
- {scenario: vru_emerging, seed: 10002}
- {scenario: vru_emerging, seed: 10003}
- {scenario: right_turn_vru, seed: 10000}
- {scenario: right_turn_vru, seed: 10001}
- {scenario: right_turn_vru, seed: 10002}
- {scenario: right_turn_vru, seed: 10003}
- {scenario: dense_traffic, seed: 10000}
- {scenario: dense_traffic, seed: 10001}
- {scenario: dense_traffic, seed: 10002}
- {scenario: dense_traffic, seed: 10003}
- {scenario: ghost_pedestrian, seed: 10000}
- {scenario: ghost_pedestrian, seed: 10001}
- {scenario: ghost_pedestrian, seed: 10002}
- {scenario: ghost_pedestrian, seed: 10003}
