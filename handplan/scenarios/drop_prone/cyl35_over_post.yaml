# Drop-prone: a low post under the arc right of the grasp, so the cylinder must pass over it high in
# the hand, where the fingers are open far and the grasp is weakest; a plan skimming the post's top
# touches it on a perturbed hand, one keeping clear of it goes nearer the opening that drops it.
name: cyl35_over_post
description: cylinder 35 mm - right over a low post, high in the hand
object: cyl35
hand: blue
start: grasp
goal:
  position: [66.0, 92.0]
  tolerance: 2.0
workspace: {x: [-40, 100], y: [65, 115]}
obstacles:
  - {name: low post, rect: [44, 40, 46, 86.0]}
planner: {name: rrt, time: 30, seed: 0}
controller: {type: carrot, lookahead: 10}
