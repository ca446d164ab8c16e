"""Kinodynamic planning of within-hand manipulation with OMPL.

    from handplan.planners import plan, load_plan
    p = plan("scenarios/cyl35_slot_left.yaml", model=None, planner="rrt", time=10, seed=0)
    p.exact, p.states, p.actions, p.predicted_goal_error_mm
    p.save("plan.json"); load_plan("plan.json")

The planning state is the object's in-hand pose; the propagator is any
transition model (the pymunk hand with its full simulator state, or a learned
model in its feature space). OMPL's RRT, KPIECE1 and EST run as they are;
SST is handplan's own `ompl.base.Planner` because OMPL 2.0.1's bindings
cannot construct theirs.
"""

from handplan.planners.core import PLANNERS, check_plan_states, plan, verify_plan
from handplan.planners.plan_file import PLAN_FORMAT, PLAN_VERSION, Plan, load_plan

__all__ = ["plan", "Plan", "load_plan", "verify_plan", "check_plan_states", "PLANNERS",
           "PLAN_FORMAT", "PLAN_VERSION"]
