# d2p-rl render: one episode of a scripted policy as a GIF (see d2p_rl/envs/render.py:RenderConfig)
env:
  n_vehicles: 3
  scenario: occluded_crossing
channel:
  latency_ms: 200
  packet_loss: 0.1
  pose_noise: 0.2
policy: route
seed: 0
format: gif
rasters: true
agent: vehicle_0
