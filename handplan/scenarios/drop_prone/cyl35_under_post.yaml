# Drop-prone: a post hanging from above right of the grasp, so the cylinder must pass under it,
# squeezed low in the hand on its way down the arc; a plan skimming the post's end touches it.
name: cyl35_under_post
description: cylinder 35 mm - right under a post hanging from above
object: cyl35
hand: blue
start: grasp
goal:
  position: [62.0, 94.0]
  tolerance: 2.0
workspace: {x: [-40, 100], y: [65, 115]}
obstacles:
  - {name: hanging post, rect: [44, 116.5, 46, 160]}
planner: {name: rrt, time: 30, seed: 0}
controller: {type: carrot, lookahead: 10}
