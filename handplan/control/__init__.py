"""Closed-loop control of a hand along a plan.

    from handplan.control import track_scenario
    result, figures = track_scenario(scenario, plan, "carrot", model="models/cyl35_nn.npz")

Modules: `base` (the Controller protocol, Decision), `predictor` (what
controllers ask of any transition model), `reference` (the path and the
progress along it), `carrot` (follow-the-carrot), `mpc` (CasADi MPC),
`mppi` (sampling MPC), `open_loop`, `runner` (the 10 Hz loop on any Hand),
`metrics` (tracking RMSE, goal error), `session` (one run put together).
"""

from handplan.control.runner import TrackResult, run_closed_loop
from handplan.control.session import (CONTROLLERS, check_plan, controller_model, make_controller,
                                      open_track_recording, perturbed_hand, track_scenario)

__all__ = ["CONTROLLERS", "TrackResult", "check_plan", "controller_model", "make_controller",
           "open_track_recording", "perturbed_hand", "run_closed_loop", "track_scenario"]
