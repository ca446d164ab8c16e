# Model-O (three fingers: a pair side by side in depth on -x, the thumb on +x), peg-in-hole, the plain case:
# a pocket right under the grasped cylinder (2.5 mm clearance each side); close the hand to press
# the cylinder in.
name: model_o_cyl35_pocket
description: Model-O, cylinder 35 mm - close straight down into a pocket under the grasp
object: cyl35
hand: model_o
start: grasp
goal:
  position: [36.0, 98.0]
  tolerance: 2.0
workspace: {x: [-40, 110], y: [65, 115]}
obstacles:
  - {name: pocket left wall, rect: [-25, 60, 16.0, 85]}
  - {name: pocket right wall, rect: [56.0, 60, 90, 85]}
planner: {name: rrt, time: 30, seed: 0}
controller: {type: carrot, lookahead: 10}
