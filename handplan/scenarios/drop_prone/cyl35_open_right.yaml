# Drop-prone: right of the grasp at the top of what the hand holds there (long-hold sim data drops the
# cylinder when it opens further from x 57, y 99.5-102.6).
name: cyl35_open_right
description: cylinder 35 mm - right, at the top of the band where opening further drops it
object: cyl35
hand: blue
start: grasp
goal:
  position: [57.0, 100.5]
  tolerance: 2.0
workspace: {x: [-40, 100], y: [65, 115]}
planner: {name: rrt, time: 30, seed: 0}
controller: {type: carrot, lookahead: 10}
