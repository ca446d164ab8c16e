"""One tracking run, put together: plan check, model, controller, hand, runner, figures.

`handplan track` and `handplan compare` both go through here:

    from handplan.control import track_scenario
    result, figures = track_scenario(scenario, plan, "carrot", model="sim")

`make_controller` builds any controller from a scenario's settings (with
online adaptation and stall recovery as options); `check_plan` refuses a
plan made for another object or hand. The simulated hand can stand in for
other prints (`perturbed_hand`) and for a hand that changes mid-run
(`Drift`, `drifting_hand`: tendon gains, springs, dampers or frictions
scaled at a given step, in place, the grasp carrying on).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from handplan.control.carrot import CarrotController
from handplan.control.metrics import summarize
from handplan.control.mpc import MPCController
from handplan.control.mppi import MPPIController
from handplan.control.open_loop import OpenLoopController
from handplan.control.predictor import StepPredictor
from handplan.control.reference import Reference
from handplan.control.runner import TrackResult, run_closed_loop
from handplan.errors import InputError
from handplan.hardware.sim_hand import SimHand

CONTROLLERS = ("carrot", "mpc", "mppi", "open-loop")


def check_plan(plan, scenario, source: str = "plan") -> None:
    """A plan must be for the scenario's object and hand, and have steps to follow."""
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


def controller_model(spec, scenario):
    """The model a controller predicts with: "sim" (the pymunk hand), a model file, or a model object."""
    from handplan.dynamics.model import SimModel, load_model

    spec = scenario.model if spec is None else spec
    if isinstance(spec, (str, Path)):
        if str(spec) == "sim":
            return SimModel(scenario.profile(), scenario.hand)
        return load_model(spec)
    return spec


def make_controller(kind: str, model, reference: Reference, scenario, gate=None, options: dict | None = None):
    """A controller of `kind` for the reference, with the scenario's controller settings.

    Two options wrap any model-based controller: `adapt` (true, or a mapping of
    `adaptation.AdaptSettings`) corrects its model online from what it observes, `recover`
    adds stall recovery."""
    cs = scenario.controller
    opts = dict(cs.options if options is None else options)
    recover = bool(opts.pop("recover", False))
    adapt = opts.pop("adapt", False)
    ctrl = _make(kind, model, reference, scenario, gate, opts)
    if adapt is not False and adapt is not None:
        from handplan.control.adaptation import AdaptiveController, AdaptSettings

        if kind == "open-loop":
            raise InputError("controller.options", "adapt", "open loop predicts nothing: there is no model to adapt")
        ctrl = AdaptiveController(ctrl, AdaptSettings.from_options(adapt))
    if recover:
        from handplan.control.recovery import StallRecovery

        if kind == "open-loop":
            raise InputError("controller.options", "recover", "open loop has nothing to recover")
        ctrl = StallRecovery(ctrl, reference)
    return ctrl


def _make(kind: str, model, reference: Reference, scenario, gate, opts: dict):
    cs = scenario.controller
    if kind == "carrot":
        unknown = set(opts) - {"paced"}
        if unknown:
            raise InputError("controller.options", ", ".join(sorted(unknown)),
                             "unknown carrot option; expected paced")
        return CarrotController(StepPredictor(model), reference, lookahead=cs.lookahead, gate=gate, goal=scenario.goal,
                                paced=bool(opts.get("paced", False)))
    if kind == "mpc":
        return MPCController(model, reference, horizon=cs.horizon, gate=gate, goal=scenario.goal,
                             lookahead=cs.lookahead, **opts)
    if kind == "mppi":
        return MPPIController(model, reference, horizon=cs.horizon, gate=gate, goal=scenario.goal, **opts)
    if kind == "open-loop":
        return OpenLoopController(reference)
    raise InputError("--controller", None, f"unknown controller {kind!r}; expected one of {', '.join(CONTROLLERS)}")


def max_steps_for(plan, scenario) -> int:
    """The step cap: the scenario's, else three times the plan plus 10 s."""
    return scenario.controller.max_steps or 3 * plan.steps + 100


def track_scenario(scenario, plan, controller: str = "carrot", model=None, gate=None, *, hand=None,
                   hand_params=None, seed: int | None = None, options: dict | None = None, on_step=None,
                   realtime: bool = False, max_steps: int | None = None, grasp: bool = True,
                   episode_start=None, drift: Drift | None = None) -> tuple[TrackResult, dict]:
    """Track `plan` on `hand` (default: a simulated hand at the scenario's start, with `hand_params`
    and grasp `seed` when given, whose parameters change mid-run as `drift` says when given). A
    given hand is grasped first unless `grasp` is False (it already holds the object; `episode_start`
    is then its grasp row). Returns the run and its figures (`metrics.summarize`)."""
    from handplan.planners.models import scenario_start

    check_plan(plan, scenario)
    reference = Reference.from_plan(plan)
    ctrl = make_controller(controller, controller_model(model, scenario), reference, scenario, gate, options)
    grasp_first = hand is not None and grasp
    first = episode_start
    if drift is not None and hand is not None:
        raise InputError("--drift", None, "only the simulated hand drifts on demand (not with --real)")
    if hand is None:
        planar, first, _ = scenario_start(scenario, hand_params=hand_params, seed=seed)
        hand = SimHand.holding(planar) if drift is None else drifting_hand(planar, drift)
    with hand:
        if grasp_first:
            # a given hand (the real one) starts open: grasp, and track from wherever that leaves the object
            hand.reset()
            if not hand.grasp():
                from handplan.errors import HandplanError

                why = getattr(hand, "stop_reason", None) or "the object was not held"
                raise HandplanError(f"the grasp failed: {why}")
            first = hand.observe()
        result = run_closed_loop(hand, ctrl, scenario.goal, max_steps=max_steps or max_steps_for(plan, scenario),
                                 episode_start=first, realtime=realtime, on_step=on_step)
    figures = summarize(result, plan.positions, scenario.goal, scenario.collision_checker())
    figures["scenario"] = scenario.name
    for counter in ("solves", "recoveries"):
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


def open_track_recording(target: str, scenario, plan, label: str | None = None):
    """A rerun recording of one tracking run (scene and plan logged), and the runner's `on_step`
    hook that logs every step to it."""
    from handplan.dynamics.hand_params import load_hand
    from handplan.viz import open_recording

    rec = open_recording(target, name=label or f"track {scenario.name}", hand=load_hand(scenario.hand),
                         kind="track", object=scenario.profile())
    rec.log_scenario(scenario)
    rec.log_plan(plan, tree=False)

    def on_step(step, row, d, dt):
        rec.log_step(step, row, action=d.action, reference=d.target, predicted=d.predicted,
                     predicted_std=d.predicted_std, p_fail=d.p_fail, compute_ms=dt * 1e3)

    return rec, on_step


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


# ---------------------------------------------------------------------------- a hand that drifts

#: what a drift changes: tendon gain (a stretched tendon is softer), joint springs, dampers, pad
#: friction (worn pads; "friction" also scales the object's). A trailing 1 or 2 limits it to the
#: finger of that actuator (tendon1: actuator 1's tendon only).
DRIFT_PARAMS = ("tendon", "stiffness", "damping", "friction")
_FINGER_FIELD = {"tendon": "tendon_gain", "stiffness": "stiffness", "damping": "damping", "friction": "pad_friction"}


@dataclass(frozen=True)
class Drift:
    """At applied action `step` (0 = the first) the parameters named in `params` are scaled by 1 + `fraction`."""

    step: int
    fraction: float
    params: tuple[str, ...] = ("tendon",)

    def label(self) -> str:
        return f"{self.step}:{self.fraction:g}:{','.join(self.params)}"


def parse_drift(text, source: str = "--drift") -> Drift:
    """`STEP:FRACTION[:PARAM,...]`, e.g. `40:-0.3` (both tendon gains 30 % lower from step 40),
    `40:-0.3:tendon,friction` or `40:-0.5:tendon1` (actuator 1's tendon only)."""
    if isinstance(text, Drift):
        return text
    parts = str(text).split(":")
    expected = (f"STEP:FRACTION[:PARAM,...] with PARAM one of {', '.join(DRIFT_PARAMS)} (optionally ending in "
                f"1 or 2: that actuator's finger only), e.g. 40:-0.3")
    if len(parts) not in (2, 3):
        raise InputError(source, None, f"expected {expected}; got {text!r}")
    try:
        step, fraction = int(parts[0]), float(parts[1])
    except ValueError:
        raise InputError(source, None, f"expected {expected}; got {text!r}") from None
    if step < 0:
        raise InputError(source, "STEP", f"expected a step >= 0, got {step}")
    if not (math.isfinite(fraction) and fraction > -1.0):
        raise InputError(source, "FRACTION", f"expected a fraction above -1 (a scale 1 + FRACTION > 0), got {fraction}")
    params = tuple(p.strip() for p in parts[2].split(",") if p.strip()) if len(parts) == 3 else ("tendon",)
    unknown = [p for p in params if _drift_param(p) is None]
    if unknown or not params:
        raise InputError(source, "PARAM", f"unknown {', '.join(unknown) or '(none)'}; expected {expected}")
    return Drift(step, fraction, params)


def _drift_param(name: str) -> tuple[str, tuple[int, ...]] | None:
    """(parameter, the fingers it changes) of a drift PARAM name, None when unknown."""
    from handplan.dynamics.planar_hand import ACTUATOR_FINGER

    if name in DRIFT_PARAMS:
        return name, (0, 1)
    if name[:-1] in DRIFT_PARAMS and name[-1:] in ("1", "2"):
        return name[:-1], (ACTUATOR_FINGER[int(name[-1]) - 1],)
    return None


def drifted_hand(params, drift: Drift):
    """`params` with what `drift` names scaled by 1 + drift.fraction."""
    s = 1.0 + drift.fraction
    fingers = [dict() for _ in params.fingers]
    object_friction = params.object_friction
    for name in drift.params:
        what, which = _drift_param(name)
        if what == "friction" and which == (0, 1):
            object_friction = params.object_friction * s
        field = _FINGER_FIELD[what]
        for i in which:
            v = getattr(params.fingers[i], field)
            fingers[i][field] = tuple(x * s for x in v) if isinstance(v, tuple) else v * s
    return dataclasses.replace(params, object_friction=object_friction, fingers=tuple(
        dataclasses.replace(fp, **values) for fp, values in zip(params.fingers, fingers)))


def set_hand_params(sim, params) -> None:
    """Give a running planar hand `sim` new spring, damper, tendon and friction parameters in place.

    The tendon gains are read every substep from `sim.params`; the joint springs and the contact
    frictions live in pymunk and are updated here. Geometry, masses and the actuator's settings
    must not change (a rebuild would be needed for those, and a rebuild loses the solver's warm
    start: a 0.1-1 mm jolt of the held object).
    """
    import pymunk

    old = sim.params
    same = dataclasses.replace(params, fingers=tuple(
        dataclasses.replace(fp, tendon_gain=o.tendon_gain, stiffness=o.stiffness, damping=o.damping,
                            pad_friction=o.pad_friction) for fp, o in zip(params.fingers, old.fingers)),
        object_friction=old.object_friction)
    if same != old:
        raise ValueError("only tendon gains, joint springs and dampers, and frictions change in a running hand")
    for fp, (prox, dist) in zip(params.fingers, sim.links):
        for c in sim.space.constraints:
            if isinstance(c, pymunk.DampedRotarySpring) and c.b in (prox, dist):
                j = 0 if c.b is prox else 1
                c.stiffness, c.damping = fp.stiffness[j], fp.damping[j]
        for shape in list(prox.shapes) + list(dist.shapes):
            shape.friction = fp.pad_friction
    for shape in sim.body.shapes:
        shape.friction = params.object_friction
    sim.params = params


class DriftingSimHand(SimHand):
    """A SimHand whose parameters change once, just before its `drift.step`-th applied action.

    The change is made in place (`set_hand_params`): the bodies, contacts and solver state carry
    on, so the grasp holds and only the physics from then on differs (a drift of 0 changes nothing).
    """

    @classmethod
    def holding(cls, planar_hand, drift: Drift) -> "DriftingSimHand":
        hand = super().holding(planar_hand)
        hand.drift, hand.nominal = drift, planar_hand.params
        hand.applied, hand.drifted = 0, False
        return hand

    def reset(self, seed: int | None = None) -> None:
        set_hand_params(self.sim, self.nominal)
        super().reset(seed)
        self.applied, self.drifted = 0, False

    def apply(self, action) -> bool:
        if self.applied == self.drift.step and not self.drifted:
            set_hand_params(self.sim, drifted_hand(self.nominal, self.drift))
            self.drifted = True
        self.applied += 1
        return super().apply(action)


def drifting_hand(planar_hand, drift: Drift):
    """A `Hand` around `planar_hand` (holding its object) whose parameters drift as `drift` says."""
    return DriftingSimHand.holding(planar_hand, drift)
