# Two short routes for tests and CI.
routes:
- {scenario: occluded_crossing, seed: 10000}
- {scenario: vru_emerging, seed: 10001}
env: {n_vehicles: 2, duration: 6.0}
