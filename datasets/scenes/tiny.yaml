# A tiny scene for tests: one terrace pair, 10 m rows, one alley each way (~1 minute).
name: tiny
seed: 1
world:
  n_terraces: 2
  row_length_m: 10.0
route:
  alleys: [0, 1]
  headland_m: 2.0
odometry:
  rate_hz: 25.0
render:
  time_of_day_h: 16.0
  cloud_cover: 0.6
