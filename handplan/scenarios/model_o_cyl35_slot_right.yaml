# Model-O, peg-in-hole: a slot on the right whose left wall sits under the grasped cylinder; roll
# the cylinder right over that wall (the pair pulls, the thumb releases), then close down into the
# slot (2.5 mm clearance each side).
name: model_o_cyl35_slot_right
description: Model-O, cylinder 35 mm - roll right over a wall, then close down into a slot
object: cyl35
hand: model_o
start: grasp
goal:
  position: [52.0, 97.0]
  tolerance: 2.0
workspace: {x: [-40, 110], y: [65, 115]}
obstacles:
  - {name: slot left wall, rect: [-10, 60, 32.0, 84]}
  - {name: slot right wall, rect: [72.0, 60, 105, 84]}
planner: {name: rrt, time: 30, seed: 0}
controller: {type: carrot, lookahead: 10}
