# Drop-prone passage with room for a margin: the gap of cyl35_narrow_gap widened to 4 mm either side
# of its centre line (y 100.5), where a plan that keeps to the middle clears both posts.
name: cyl35_wide_gap
description: cylinder 35 mm - right through a gap between two posts, +-4 mm
object: cyl35
hand: blue
start: grasp
goal:
  position: [65.0, 95.0]
  tolerance: 2.0
workspace: {x: [-40, 100], y: [65, 115]}
obstacles:
  - {name: lower post, rect: [42, 50, 52, 79]}
  - {name: upper post, rect: [42, 122, 52, 150]}
planner: {name: rrt, time: 30, seed: 0}
controller: {type: carrot, lookahead: 10}
