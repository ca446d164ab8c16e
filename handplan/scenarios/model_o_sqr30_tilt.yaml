# Model-O, an orientation goal: the pair of fingers pulling alone rolls the square toward the thumb
# and tilts it; reach the pose with the square turned 0.2 rad (within 0.1 rad), above a floor that a
# grasp sagging as it tilts the square would hit.
name: model_o_sqr30_tilt
description: Model-O, square 30 mm - roll right and tilt the square to 0.2 rad (within 0.1 rad)
object: sqr30
hand: model_o
start: grasp
goal:
  position: [45.0, 100.5]
  tolerance: 2.0
  angle: 0.2
  angle_tolerance: 0.1
workspace: {x: [-40, 110], y: [65, 115]}
obstacles:
  - {name: floor, rect: [10, 60, 75, 80.5]}
planner: {name: rrt, time: 30, seed: 0}
controller: {type: carrot, lookahead: 10}
