# Drop-prone, concave object in a region with little training data: the crescent left of the grasp,
# where sim exploration passes rarely (34 transitions within 2 mm of the goal in 20,000), over a floor.
name: cre55_edge_left
description: crescent 55 mm - left, where the sim data is sparse, above a floor
object: cre55
hand: blue
start: grasp
goal:
  position: [-8.0, 98.5]
  tolerance: 2.0
workspace: {x: [-40, 100], y: [65, 115]}
obstacles:
  - {name: floor, rect: [-40, 40, 5, 72]}
planner: {name: rrt, time: 30, seed: 0}
controller: {type: carrot, lookahead: 10}
