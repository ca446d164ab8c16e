"""One tracking run, put together: plan check, model, controller, hand, runner, figures.

`handplan track` and `handplan compare` both go through here:

    from handplan.control import track_scenario
    result, figures = track_scenario(scenario, plan, "carrot", model="sim")

`make_controller` builds any controller from a scenario's settings (with
online adaptation and stall recovery as options); `check_plan` refuses a
plan made for another object or hand, and (unless forced) another
scenario; `controller_unavailable` says why a controller cannot run with a
model, `step_time` whether it keeps the control period; `start_from_grasp` starts a
scenario where a real hand's grasp left the object. The simulated hand
can stand in for other prints (`perturbed_hand`) and for a hand that
changes mid-run (`handplan.control.drift`).
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import time
from pathlib import Path

import numpy as np

from handplan.control.adaptation import AdaptiveController, AdaptSettings
from handplan.control.base import CLEARANCE, LOAD_GUARD
from handplan.control.carrot import CarrotController
from handplan.control.drift import Drift, drifting_hand
from handplan.control.metrics import summarize
from handplan.control.mpc import MPCController
from handplan.control.mppi import MPPIController
from handplan.control.open_loop import OpenLoopController
from handplan.control.predictor import StepPredictor
from handplan.control.recovery import StallRecovery
from handplan.control.reference import Reference
from handplan.control.runner import TrackResult, run_closed_loop
from handplan.dynamics.loading import load_model
from handplan.dynamics import SimModel
from handplan.dynamics.uncertainty import Capability, model_kind
from handplan.errors import HandplanError, InputError
from handplan.hardware.sim_hand import SimHand
from handplan.layout import CONTROL_PERIOD, hand_layout
from handplan.scenario import MAX_TRACK_STEPS, StartSpec
from handplan.scenario_start import scenario_start
from handplan.sim.hand_params import load_hand

CONTROLLERS = ("carrot", "mpc", "mppi", "open-loop")


def check_plan(plan, scenario, source: str = "plan", force: bool = False) -> None:
    """A plan must be for the scenario's object and hand, and have steps to follow; unless `force`,
    also for the scenario itself (its name and goal: a plan of another task leads elsewhere)."""
    obj = scenario.profile().name
    if plan.object != obj:
        raise InputError(source, "object", f"the plan is for {plan.object}, the scenario's object is {obj}")
    hand, want = plan.hand, scenario.hand
    if isinstance(hand, dict):
        hand = hand.get("name")
    if hand is not None and str(hand) != str(want) and Path(str(hand)).stem != Path(str(want)).stem:
        raise InputError(source, "hand", f"the plan is for hand {hand}, the scenario's hand is {want}")
    if plan.steps == 0:
        raise InputError(source, "actions", "the plan has no steps to follow")
    if not force:
        _check_plan_scenario(plan, scenario, source)


def _check_plan_scenario(plan, scenario, source: str) -> None:
    if plan.scenario != scenario.name:
        raise InputError(source, "scenario", f"the plan was made for scenario {plan.scenario}, not {scenario.name} "
                                             "(pass --force to track it anyway)")
    goal = plan.goal or {}
    if "position" in goal and not (np.allclose(goal["position"], scenario.goal.position, atol=1e-6)
                                   and math.isclose(goal.get("tolerance", math.nan), scenario.goal.tolerance,
                                                    abs_tol=1e-9)):
        raise InputError(source, "goal", f"the plan was made for the goal {list(goal['position'])} "
                                         f"(tolerance {goal.get('tolerance')}), the scenario's is "
                                         f"{list(scenario.goal.position)} (tolerance {scenario.goal.tolerance:g}); "
                                         "pass --force to track it anyway")


def controller_model(spec, scenario):
    """The model a controller predicts with: "sim" (the pymunk hand), a model file, or a model object."""
    spec = scenario.model if spec is None else spec
    if isinstance(spec, (str, Path)):
        if str(spec) == "sim":
            return SimModel(scenario.profile(), scenario.hand, walls=scenario.sim_walls())
        return load_model(spec)
    return spec


def controller_unavailable(kind: str, model) -> str | None:
    """Why controller `kind` cannot run with `model` (None when it can): the CasADi MPC needs a
    model with a CasADi step (an NN); the others take any model."""
    if kind != "mpc":
        return None
    what = model_kind(model)
    if Capability.CASADI not in model.capabilities:
        return f"mpc needs a differentiable model (an NN), and this is a {what} model"
    try:
        model.to_casadi("MX")
    except InputError as exc:
        return f"mpc needs a differentiable model (an NN): {exc.problem}"
    return None


def available_controllers(model) -> tuple[str, ...]:
    """The controllers that can run with `model`."""
    return tuple(c for c in CONTROLLERS if controller_unavailable(c, model) is None)


def step_time(kind: str, model, scenario, gate=None, options: dict | None = None, steps: int = 2) -> float:
    """Median seconds controller `kind` takes per step with `model` (the adaptation and recovery
    options included), over `steps` steps after a warm-up one, from the scenario's simulated start
    toward its goal: whether it can keep the control period, found before anything moves."""
    if kind == "open-loop":
        return 0.0  # nothing to compute
    _, first, row = scenario_start(scenario)
    goal = np.asarray(scenario.goal.position, dtype=float)
    line = row[:2] + np.linspace(0.0, 1.0, 31)[:, None] * (goal - row[:2])
    reference = Reference(line, np.zeros((30, 2)))
    ctrl = make_controller(kind, model, reference, scenario, gate, options)
    try:
        ctrl.reset(row, first)
        times = []
        for step in range(steps + 1):
            t0 = time.perf_counter()
            ctrl.act(row, step)
            times.append(time.perf_counter() - t0)
    finally:
        close_controller(ctrl)
    return float(np.median(times[1:]))


def close_controller(ctrl) -> None:
    """Release what a controller holds (MPPI's rollout pool)."""
    close = getattr(ctrl, "close", None)
    if callable(close):
        close()


def make_controller(kind: str, model, reference: Reference, scenario, gate=None, options: dict | None = None):
    """A controller of `kind` for the reference, with the scenario's controller settings.

    Two options wrap any model-based controller: `adapt` (true, or a mapping of
    `adaptation.AdaptSettings`) corrects its model online from what it observes, `recover`
    adds stall recovery."""
    cs = scenario.controller
    opts = dict(cs.options if options is None else options)
    recover = bool(opts.pop("recover", False))
    adapt = opts.pop("adapt", False)
    if adapt is not False and adapt is not None:
        if kind == "open-loop":
            raise InputError("controller.options", "adapt", "open loop predicts nothing: there is no model to adapt")
        # the controller is built on the model corrected online, and told every applied step
        ctrl = AdaptiveController.build(lambda m: _make(kind, m, reference, scenario, gate, opts), model,
                                        AdaptSettings.from_options(adapt))
    else:
        ctrl = _make(kind, model, reference, scenario, gate, opts)
    if recover:
        if kind == "open-loop":
            raise InputError("controller.options", "recover", "open loop has nothing to recover")
        ctrl = StallRecovery(ctrl, reference)
    return ctrl


def _make(kind: str, model, reference: Reference, scenario, gate, opts: dict):
    cs = scenario.controller
    if kind == "carrot":
        unknown = set(opts) - {"paced", "spread", "clearance", "load"}
        if unknown:
            raise InputError("controller.options", ", ".join(sorted(unknown)),
                             "unknown carrot option; expected paced, spread, clearance or load")
        return CarrotController(StepPredictor(model), reference, lookahead=cs.lookahead, gate=gate, goal=scenario.goal,
                                paced=bool(opts.get("paced", True)),
                                spread=_carrot_number(opts, "spread", 1e3, "a weight"),
                                clearance=_carrot_number(opts, "clearance", 50.0, "a distance (mm)", CLEARANCE),
                                profile=scenario.profile(), obstacles=scenario.obstacles,
                                max_load=load_hand(scenario.hand).max_load,
                                load=_carrot_number(opts, "load", 1.0, "a share of max_load", LOAD_GUARD))
    if kind == "mpc":
        return MPCController(model, reference, horizon=cs.horizon, gate=gate, goal=scenario.goal,
                             lookahead=cs.lookahead, **opts)
    if kind == "mppi":
        return MPPIController(model, reference, horizon=cs.horizon, gate=gate, goal=scenario.goal,
                              max_load=load_hand(scenario.hand).max_load, profile=scenario.profile(),
                              obstacles=scenario.obstacles, **opts)
    if kind == "open-loop":
        return OpenLoopController(reference)
    raise InputError("controller", None, f"unknown controller {kind!r}; expected one of {', '.join(CONTROLLERS)}")


def _carrot_number(opts: dict, key: str, most: float, what: str, default: float = 0.0) -> float:
    """The carrot's option `key`: a number in [0, most], `default` when not given."""
    value = opts.get(key, default)
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not 0.0 <= value <= most:
        raise InputError("controller.options", key, f"expected {what} in [0, {most:g}], got {value!r}")
    return float(value)


def start_from_grasp(hand, scenario):
    """Reset and grasp with `hand` (a real one, where the sim's grasp is not where the object is),
    and the scenario started from the state the grasp left: (that scenario, the observed row).
    A grasp that fails, or an object the camera does not see after it, is an error: nothing to
    plan from."""
    hand.reset()
    if not hand.grasp():
        raise HandplanError(f"the grasp failed: {hand.stop_reason or 'object not held'}")
    row = np.asarray(hand.observe(), dtype=float)
    if not np.isfinite(row[:2]).all():
        raise HandplanError("the camera does not see the object after the grasp: nothing to plan from")
    width = hand_layout(load_hand(scenario.hand).n_fingers).state_dim  # the scenario's hand's row (13: the T42)
    start = np.where(np.isfinite(row[:width]), row[:width], 0.0)
    return dataclasses.replace(scenario, start=StartSpec(kind="state", state=start)), row


def max_steps_for(plan, scenario) -> int:
    """The step cap: the scenario's, else three times the plan plus 10 s."""
    return scenario.controller.max_steps or 3 * plan.steps + 100


def track_scenario(scenario, plan, controller: str = "carrot", model=None, gate=None, *, hand=None,
                   hand_params=None, seed: int | None = None, options: dict | None = None, on_step=None,
                   realtime: bool = False, period: float = CONTROL_PERIOD, max_steps: int | None = None,
                   grasp: bool = True, episode_start=None, drift: Drift | None = None,
                   force: bool = False) -> tuple[TrackResult, dict]:
    """Track `plan` on `hand` (default: a simulated hand at the scenario's start, with `hand_params`
    and grasp `seed` when given, whose parameters change mid-run as `drift` says when given), in real
    time at `period` s a step when `realtime`. A given hand is grasped first unless `grasp` is False
    (it already holds the object; `episode_start` is then its grasp row). `force` tracks a plan made
    for another scenario of the same object and hand. Returns the run and its figures
    (`metrics.summarize`)."""
    if max_steps is not None and not 1 <= max_steps <= MAX_TRACK_STEPS:
        raise InputError("max_steps", None, f"expected a count in [1, {MAX_TRACK_STEPS}], got {max_steps}")
    check_plan(plan, scenario, force=force)
    reference = Reference.from_plan(plan)
    ctrl = make_controller(controller, controller_model(model, scenario), reference, scenario, gate, options)
    grasp_first = hand is not None and grasp
    first = episode_start
    if drift is not None and hand is not None:
        raise InputError("drift", None, "only the simulated hand drifts on demand (not with --real)")
    if hand is None:
        planar, first, _ = scenario_start(scenario, hand_params=hand_params, seed=seed)
        hand = SimHand.holding(planar) if drift is None else drifting_hand(planar, drift)
    with hand, _closing(ctrl):
        if grasp_first:
            # a given hand (the real one) starts open: grasp, and track from wherever that leaves the object
            hand.reset()
            if not hand.grasp():
                why = hand.stop_reason or "the object was not held"
                raise HandplanError(f"the grasp failed: {why}")
            first = hand.observe()
        result = run_closed_loop(hand, ctrl, scenario.goal, max_steps=max_steps or max_steps_for(plan, scenario),
                                 episode_start=first, realtime=realtime, period=period, on_step=on_step,
                                 reference=reference)
    figures = summarize(result, plan.positions, scenario.goal, scenario.collision_checker())
    figures["scenario"] = scenario.name
    for counter in ("solves", "recoveries", "lookaheads", "moved_on", "kept_clear", "guarded"):
        if hasattr(ctrl, counter):
            figures[counter] = getattr(ctrl, counter)
    figures.update(prediction_errors(result, None if drift is None else drift.step))
    if drift is not None:
        figures["drift"] = drift.label()
    if hasattr(ctrl, "adaptation"):
        stats = ctrl.adaptation
        figures["adaptation"] = stats
        figures["reidentifications"] = stats["reidentifications"]
    return result, figures


@contextlib.contextmanager
def _closing(ctrl):
    try:
        yield ctrl
    finally:
        close_controller(ctrl)


def prediction_errors(result: TrackResult, split: int | None = None) -> dict:
    """Mean one-step prediction error (mm) of the applied actions: the position the controller's
    model predicted against the one observed next, over the steps that had a prediction (None when
    none had: open loop); with `split`, also before and after that step (a drift's)."""

    def mean(err):
        err = err[np.isfinite(err)]
        return float(err.mean()) if len(err) else None

    err = np.hypot(*(result.rows[1:, :2] - result.predicted).T) if result.steps else np.zeros(0)
    out = {"pred_error_mm": mean(err)}
    if split is not None:
        out["pred_error_before_drift_mm"] = mean(err[:split])
        out["pred_error_after_drift_mm"] = mean(err[split:])
    return out


#: the largest `perturbed_hand` scale: factors 1 +- 3 scale stay positive (a negative friction or mass
#: would abort the physics engine)
MAX_HAND_NOISE = 0.3


def perturbed_hand(params, scale: float, rng: np.random.Generator):
    """Hand parameters with the springs, dampers, tendon gains, masses and frictions scaled by
    independent factors 1 + N(0, scale) (clipped to +-3 scale): the sim's stand-in for another print."""
    def f() -> float:
        return float(1.0 + np.clip(rng.normal(0.0, scale), -3 * scale, 3 * scale))

    fingers = tuple(dataclasses.replace(
        fp, stiffness=tuple(v * f() for v in fp.stiffness), damping=tuple(v * f() for v in fp.damping),
        link_mass=tuple(v * f() for v in fp.link_mass), tendon_gain=fp.tendon_gain * f(),
        pad_friction=fp.pad_friction * f()) for fp in params.fingers)
    return dataclasses.replace(params, fingers=fingers, object_friction=params.object_friction * f())
