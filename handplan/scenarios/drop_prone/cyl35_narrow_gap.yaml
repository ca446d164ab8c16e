# Drop-prone narrow passage: the cylinder passes between two posts at x 42-52 (2 mm of clearance above
# and below its centre line at y 100.5) on its way down the arc to the right.
name: cyl35_narrow_gap
description: cylinder 35 mm - right through a gap between two posts, +-2 mm
object: cyl35
hand: blue
start: grasp
goal:
  position: [65.0, 95.0]
  tolerance: 2.0
workspace: {x: [-40, 100], y: [65, 115]}
obstacles:
  - {name: lower post, rect: [42, 50, 52, 81]}
  - {name: upper post, rect: [42, 120, 52, 150]}
planner: {name: rrt, time: 30, seed: 0}
controller: {type: carrot, lookahead: 10}
