# Drop-prone orientation goal at the edge of reach: the ellipse at the far left end of its arc, tilted
# to -0.46 rad (+-0.08).
name: elp40_edge_left
description: ellipse 25x40 mm - far left end of the arc, tilted to -0.45 rad
object: elp40
hand: blue
start: grasp
goal:
  position: [-14.0, 92.5]
  tolerance: 2.0
  angle: -0.45
  angle_tolerance: 0.08
workspace: {x: [-40, 100], y: [65, 115]}
planner: {name: rrt, time: 30, seed: 0}
controller: {type: carrot, lookahead: 10}
