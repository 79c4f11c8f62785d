# The default steep-slope vineyard: three terraces of two 60 m rows each along a curved
# hillside contour. The robot drives alley 0, turns up into alley 1, up into alley 2, then
# comes back down and drives alley 1 a second time (a chance to close the loop).
# About 270 m of travel, ~7.5 minutes, ~2300 frames at 5 fps.
name: default
seed: 7
world:
  n_terraces: 3
  row_length_m: 60.0
route:
  alleys: [0, 1, 2, 1]
render:
  time_of_day_h: 10.5
  cloud_cover: 0.4
