# Model-O, an obstacle: a post stands below the straight line from the grasp to the goal, down and
# to the left; the cylinder must roll left high above the post (the thumb pulls, the pair releases)
# and only then come down beside it.
name: model_o_cyl35_post_left
description: Model-O, cylinder 35 mm - roll left over a post, then down beside it
object: cyl35
hand: model_o
start: grasp
goal:
  position: [12.0, 97.0]
  tolerance: 2.0
workspace: {x: [-40, 110], y: [65, 115]}
obstacles:
  - {name: post, rect: [25.0, 60, 31.0, 83.0]}
planner: {name: rrt, time: 30, seed: 0}
controller: {type: carrot, lookahead: 10}
