# Drop-prone orientation goal, elongated object: the ellipse right and low in the hand, tilted to the
# top of the angles it takes there (0.34-0.44 rad at x 60 in sim exploration).
name: elp40_tilt_right
description: ellipse 25x40 mm - right and low, tilted to 0.42 rad (+-0.08)
object: elp40
hand: blue
start: grasp
goal:
  position: [62.0, 95.5]
  tolerance: 2.0
  angle: 0.42
  angle_tolerance: 0.08
workspace: {x: [-40, 100], y: [65, 115]}
planner: {name: rrt, time: 30, seed: 0}
controller: {type: carrot, lookahead: 10}
