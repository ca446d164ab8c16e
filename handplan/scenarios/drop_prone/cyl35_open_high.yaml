# Drop-prone: right of the grasp and high in the hand, near the most the fingers can open before the
# cylinder slips out (the sim's drops all come from opening too far); few sim transitions go there.
name: cyl35_open_high
description: cylinder 35 mm - right and high, near where opening further drops the object
object: cyl35
hand: blue
start: grasp
goal:
  position: [52.0, 103.0]
  tolerance: 2.0
workspace: {x: [-40, 100], y: [65, 115]}
planner: {name: rrt, time: 30, seed: 0}
controller: {type: carrot, lookahead: 10}
