"""Closed-loop control of a hand along a plan.

    from handplan.control import track_scenario
    result, figures = track_scenario(scenario, plan, "carrot", model="models/cyl35_nn.npz")

Modules: `base` (the Controller protocol, Decision), `predictor` (what
controllers ask of any transition model), `reference` (the path and the
progress along it), `carrot` (follow-the-carrot), `mpc` (CasADi MPC),
`mppi` (sampling MPC), `open_loop`, `recovery` (stall recovery),
`adaptation` (an online residual on the model, `--adapt`), `drift` (a
simulated hand whose parameters change mid-run), `runner` (the 10 Hz loop
on any Hand), `metrics` (tracking RMSE, goal error), `session` (one run put
together).
"""

from handplan.control.adaptation import AdaptSettings, OnlineResidual
from handplan.control.drift import Drift, drifting_hand, parse_drift
from handplan.control.runner import TrackResult, run_closed_loop
from handplan.control.session import (CONTROLLERS, available_controllers, check_plan, controller_model,
                                      controller_unavailable, make_controller, perturbed_hand, start_from_grasp,
                                      step_time, track_scenario)

__all__ = ["CONTROLLERS", "available_controllers", "controller_unavailable", "step_time", "AdaptSettings",
           "Drift", "OnlineResidual", "TrackResult", "drifting_hand",
           "parse_drift", "check_plan", "controller_model", "make_controller",
           "perturbed_hand", "run_closed_loop", "start_from_grasp", "track_scenario"]
