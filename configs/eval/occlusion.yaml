# The occlusion scenarios (a challenger hidden by a corner building): where the RSU's view must matter.
# 8 held-out seeds (>= 10000) x 3 scenarios = 24 episodes; used to compare D2P with the `single` baseline.
routes:
- {scenario: occluded_crossing, seed: 10000}
- {scenario: occluded_crossing, seed: 10001}
- {scenario: occluded_crossing, seed: 10002}
- {scenario: occluded_crossing, seed: 10003}
- {scenario: occluded_crossing, seed: 10004}
- {scenario: occluded_crossing, seed: 10005}
- {scenario: occluded_crossing, seed: 10006}
- {scenario: occluded_crossing, seed: 10007}
- {scenario: vru_emerging, seed: 10000}
- {scenario: vru_emerging, seed: 10001}
- {scenario: vru_emerging, seed: 10002}
- {scenario: vru_emerging, seed: 10003}
- {scenario: vru_emerging, seed: 10004}
- {scenario: vru_emerging, seed: 10005}
- {scenario: vru_emerging, seed: 10006}
- {scenario: vru_emerging, seed: 10007}
- {scenario: right_turn_vru, seed: 10000}
- {scenario: right_turn_vru, seed: 10001}
- {scenario: right_turn_vru, seed: 10002}
- {scenario: right_turn_vru, seed: 10003}
- {scenario: right_turn_vru, seed: 10004}
- {scenario: right_turn_vru, seed: 10005}
- {scenario: right_turn_vru, seed: 10006}
- {scenario: right_turn_vru, seed: 10007}
