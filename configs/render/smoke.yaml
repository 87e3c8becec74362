# Seconds-long render for tests and CI.
env:
  n_vehicles: 2
  scenario: vru_emerging
policy: route
seed: 1
max_steps: 8
format: gif
rasters: true
scale: 2.0
