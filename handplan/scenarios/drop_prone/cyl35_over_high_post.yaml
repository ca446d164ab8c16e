# Drop-prone: a post 2.5 mm higher than cyl35_over_post's, so the cylinder must pass over it with its
# centre above y 106, where the opened hand starts to lose it (bench_drop_edge.py: from y 106-115); a
# plan skimming the post's top touches it on a perturbed hand, one passing higher risks the drop.
name: cyl35_over_high_post
description: cylinder 35 mm - right over a higher post, where the open hand starts to lose it
object: cyl35
hand: blue
start: grasp
goal:
  position: [66.0, 92.0]
  tolerance: 2.0
workspace: {x: [-40, 100], y: [65, 120]}
obstacles:
  - {name: high post, rect: [44, 40, 46, 88.5]}
planner: {name: rrt, time: 30, seed: 0}
controller: {type: carrot, lookahead: 10}
