# Drop-prone, concave object near the right end of its reach: the star goes right and down the arc
# into a slot with 3 mm of clearance each side.
name: str40_slot_right
description: star 40 mm - right and down into a slot near the end of the arc
object: str40
hand: blue
start: grasp
goal:
  position: [72.0, 89.5]
  tolerance: 2.0
workspace: {x: [-40, 100], y: [65, 115]}
obstacles:
  - {name: slot left wall, rect: [20, 40, 49, 74.5]}
  - {name: slot right wall, rect: [95, 40, 120, 74.5]}
planner: {name: rrt, time: 30, seed: 0}
controller: {type: carrot, lookahead: 10}
