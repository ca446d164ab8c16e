# Drop-prone, little training data: the fingers closed far down on the cylinder, near where closing
# further squeezes it out of the grasp (long-hold sim data drops it from about y 86-89 here); sim shoot
# exploration never closes this far (no transition below y 99 at x 20-30 in 20,000).
name: cyl35_squeeze_low
description: cylinder 35 mm - closed far down, near where the grasp squeezes it out
object: cyl35
hand: blue
start: grasp
goal:
  position: [22.0, 91.5]
  tolerance: 2.0
workspace: {x: [-40, 100], y: [65, 115]}
planner: {name: rrt, time: 30, seed: 0}
controller: {type: carrot, lookahead: 10}
