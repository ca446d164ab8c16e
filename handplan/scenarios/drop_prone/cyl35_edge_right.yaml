# Drop-prone: the far right end of the cylinder's reach (the arc ends near x 83), low in the hand.
name: cyl35_edge_right
description: cylinder 35 mm - to the far right end of the reachable arc
object: cyl35
hand: blue
start: grasp
goal:
  position: [78.0, 87.5]
  tolerance: 2.0
workspace: {x: [-40, 100], y: [65, 115]}
planner: {name: rrt, time: 30, seed: 0}
controller: {type: carrot, lookahead: 10}
