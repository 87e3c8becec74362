# A few seconds: checks the bench runs and writes its keys.
steps: 15
warmup: 2
env:
  n_vehicles: 2
  scenario: dense_traffic
