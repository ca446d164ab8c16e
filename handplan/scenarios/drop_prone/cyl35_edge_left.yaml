# Drop-prone: the far left end of the cylinder's reach (the grasp's arc ends near x -20), where one
# finger is almost straight and the other closed; a plan that overshoots the end of the arc loses the grasp.
name: cyl35_edge_left
description: cylinder 35 mm - to the far left end of the reachable arc
object: cyl35
hand: blue
start: grasp
goal:
  position: [-14.0, 93.5]
  tolerance: 2.0
workspace: {x: [-40, 100], y: [65, 115]}
planner: {name: rrt, time: 30, seed: 0}
controller: {type: carrot, lookahead: 10}
