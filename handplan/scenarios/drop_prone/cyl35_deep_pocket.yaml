# Drop-prone, little training data: closing the hand deep into a pocket 2 mm wider than the cylinder
# each side; sim exploration rarely closes the fingers this far (no transition within 2 mm of the goal
# in 20,000 shoot transitions).
name: cyl35_deep_pocket
description: cylinder 35 mm - close deep into a tight pocket right of the grasp
object: cyl35
hand: blue
start: grasp
goal:
  position: [33.0, 97.5]
  tolerance: 2.0
workspace: {x: [-40, 100], y: [65, 115]}
obstacles:
  - {name: pocket left wall, rect: [-25, 50, 13.5, 85]}
  - {name: pocket right wall, rect: [52.5, 50, 90, 85]}
planner: {name: rrt, time: 30, seed: 0}
controller: {type: carrot, lookahead: 10}
