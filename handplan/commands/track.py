"""Track a planned scenario in closed loop, on the simulated hand or the real one.

Plans first when no --plan is given (the scenario's planner and model), then
runs the controller at 10 Hz: observe the hand, choose an action, apply it,
until the goal is reached, the object drops, the step cap, or Ctrl-C (the
hand is left safe). Controllers: carrot (follow-the-carrot over the 8
actions, as the reference tracked its plans), mpc (CasADi MPC, continuous
actions, needs an NN model), mppi (sampling MPC, any model), open-loop (the
plan's actions replayed). The controller predicts with --model (default: the
scenario's model, the simulated hand when it names none). A failure gate
(the scenario's, or --gate) removes risky actions. --adapt corrects the
model online: after every step the model's error on it is learnt (a ridge
fit on the last --adapt-window steps, recent ones weighted more), added to
every prediction, and re-identified when the error jumps. --drift changes
the simulated hand's parameters mid-run (a stretched tendon, worn pads) to
try it on. Before anything plans or moves, a few steps of the controller are
timed with its model: slower than the 100 ms control period is a warning on
the sim and refused with --real (the hand's watchdog would stop it). A --plan
made for another scenario is refused unless --force.

examples:
  handplan track scenarios/cyl35_pocket.yaml
  handplan track scenarios/cyl35_slot_left.yaml --plan plan.json --controller mpc --model models/cyl35_nn.npz
  handplan track cyl30_slot_right --controller mppi --model models/cyl30_nn.npz --json
  handplan track scenarios/poly10_hole_right.yaml --gate models/poly10_gate.npz --threshold 0.3
  handplan track scenarios/cyl35_pocket.yaml --out run.json --rerun run.rrd
  handplan track scenarios/elp40_hole_left.yaml --option paced=true --recover
  handplan track cyl35_slot_left --model models/cyl35_nn.npz --controller mppi --adapt --drift 60:-0.5:tendon
  handplan track cyl35_slot_left --model models/cyl35_nn.npz --adapt --adapt-window 60 --adapt-forgetting 0.95
  handplan track scenarios/cyl35_pocket.yaml --real --port /dev/ttyUSB0 --camera 0 --intrinsics cam.yaml
  handplan track scenarios/cyl35_pocket.yaml --real --port /dev/pts/5 --camera synthetic   (against `handplan hand emulate`)
  handplan track scenarios/model_o_cyl35_pocket.yaml --real --port /dev/pts/6 --camera synthetic
      (a Model-O's three servos, against `handplan hand emulate --hand model_o`)

Prints the tracking RMSE (time-indexed against the plan, and to the nearest
point of the path), the goal error, success, drops, compute per step, the
one-step prediction error of the applied actions and, with --adapt, the
re-identifications and that error before and after the correction.
Exit status: 0 when the goal was reached, 1 when not (drop, step cap, lost
tracking), 2 on bad input, 130 when interrupted.
"""

from __future__ import annotations

import functools
import json
import math
import sys

import yaml

from handplan.argtypes import MAX_BAUD, MAX_STEPS, add_rate_argument, count, number, seed
from handplan.control import (check_plan, controller_model, controller_unavailable, start_from_grasp, step_time,
                              track_scenario)
from handplan.commands._flags import adapt_options, add_adapt_arguments, add_drift_argument, real_camera
from handplan.control.drift import parse_drift
from handplan.data.run_file import write_run
from handplan.dynamics.coverage import coverage_warnings
from handplan.errors import InputError
from handplan.rate import DEFAULT_RATE_HZ, control_period
from handplan.jsonable import finite, summary_default
from handplan.layout import CONTROL_PERIOD
from handplan.outputs import check_output, save_or_keep
from handplan.scenario import load_scenario
from handplan.yamlfile import load_yaml

# planning, the failure gate, rerun logging, the real hand and the progress bar are imported by the functions
# that use them: `handplan --help` builds every command's parser (see handplan.commands)

NAME = "track"
HELP = "track a plan in closed loop (carrot, mpc, mppi, open-loop) on the sim or the real hand"


def add_arguments(p) -> None:
    p.add_argument("scenario", metavar="SCENARIO.yaml", help="scenario file (or the name of a shipped scenario)")
    p.add_argument("--plan", metavar="plan.json", help="plan to follow (default: plan now)")
    p.add_argument("--force", action="store_true", help="track a --plan made for another scenario (same object "
                                                         "and hand) instead of refusing it")
    p.add_argument("--controller", choices=("carrot", "mpc", "mppi", "open-loop"),
                   help="controller (default: the scenario's, else carrot)")
    p.add_argument("--model", metavar="sim|MODEL", help="the controller's model (default: the scenario's, else sim); "
                                                        "also the planner's when planning here")
    p.add_argument("--gate", metavar="FILE", help="failure classifier file to gate actions with "
                                                  "(default: the scenario's gate)")
    p.add_argument("--threshold", type=number(0, 1), metavar="P", help="gate threshold (default: the gate's)")
    p.add_argument("--no-gate", action="store_true", help="ignore the scenario's gate")
    p.add_argument("--option", action="append", default=[], metavar="KEY=VALUE",
                   help="a controller option (repeatable), e.g. paced=true (carrot), horizon options of mpc/mppi "
                        "such as effort=0.01 or samples=256; overrides the scenario's controller.options")
    p.add_argument("--recover", action="store_true", help="stall recovery: replay the plan for a while when the "
                                                           "object stops advancing along it")
    add_adapt_arguments(p)
    add_drift_argument(p)
    p.add_argument("--seed", type=seed, metavar="N", help="grasp seed of the simulated start (default: the scenario's)")
    p.add_argument("--max-steps", type=count(1, MAX_STEPS), metavar="N",
                   help=f"step cap (default: the scenario's, else 3x the plan + 100; at most {MAX_STEPS:,})")
    p.add_argument("--out", metavar="run.json", help="write the run (observed rows, actions, figures) as JSON")
    p.add_argument("--rerun", metavar="TARGET", help="log the run to rerun: FILE.rrd, spawn or connect[=ADDR]")
    real = p.add_argument_group("real hand")
    real.add_argument("--real", action="store_true", help="run on the real hand (Dynamixel servos + camera)")
    real.add_argument("--port", help="serial port of the servos, e.g. /dev/ttyUSB0 (or the emulator's pty)")
    real.add_argument("--baud", type=count(1, MAX_BAUD), default=57600, metavar="N", help="baud rate (default 57600)")
    real.add_argument("--camera", help="camera index, video file, image folder, or synthetic (with the emulator)")
    real.add_argument("--intrinsics", metavar="FILE", help="camera intrinsics file")
    real.add_argument("--calibration", metavar="FILE",
                      help="hand calibration file (`handplan hand calibrate`; default: the packaged one of the "
                           "scenario's hand, a Model-O's three servos for hand: model_o)")
    add_rate_argument(real)
    p.add_argument("--json", action="store_true", help="print a JSON summary on stdout")


def run(args) -> int:
    if args.max_steps is not None and args.max_steps < 1:
        raise InputError("--max-steps", None, f"expected a positive count, got {args.max_steps}")
    if args.out:
        check_output(args.out)  # before anything moves: a finished run is not lost to its output
    if not args.real and (args.port or args.camera or args.intrinsics or args.calibration
                          or args.rate != DEFAULT_RATE_HZ):
        raise InputError("--port/--camera/--rate", None, "only apply with --real")
    args.period = control_period(args.rate)
    if args.real and not args.port:
        raise InputError("--port", None, "--real needs the servos' serial port (e.g. /dev/ttyUSB0)")
    if args.force and not args.plan:
        raise InputError("--force", None, "only applies with --plan")
    if args.real and args.drift:
        raise InputError("--drift", None, "only the simulated hand drifts on demand (not with --real)")
    args.drift = None if args.drift is None else parse_drift(args.drift)
    args.adapt_settings = adapt_options(args, args.adapt)
    scenario = load_scenario(args.scenario)
    if args.real:
        # the calibration of the scenario's hand (a Model-O's three servos): checked before anything is planned
        from handplan.hardware.servos.ticks import calibration_for

        args.hand_calibration = calibration_for(args.calibration, scenario.hand)
    args.open_recording = _recorder(args.rerun)
    controller = args.controller or scenario.controller.type
    gate = _gate(args, scenario)
    planned = _planner(args)
    if args.plan:
        check_plan(planned(scenario), scenario, args.plan, force=args.force)  # before anything runs or moves
    args.controller_model = _check_pace(args, scenario, controller, gate)
    if args.real and not args.plan:
        return _real_from_its_grasp(args, scenario, controller, gate, planned)
    _warn_coverage(args.controller_model, goal=scenario.goal.position)
    plan = planned(scenario)
    _warn_coverage(args.controller_model, path=plan.positions)
    if not args.plan and plan.status == "interrupted":
        print("handplan track: interrupted while planning; nothing was run", file=sys.stderr)
        return 130
    hand = _real_hand(args, scenario) if args.real else None
    try:
        result, figures = _tracking(args, scenario, plan, controller, gate, hand=hand, seed=args.seed,
                                    drift=args.drift)
    finally:
        _say_unreleased(hand)
    return _report(args, scenario, result, figures, args.plan or "planned now")


def _check_pace(args, scenario, controller, gate):
    """The controller's model, once the controller is known to run with it and its time per step
    measured (a few steps from the scenario's simulated start): slower than the control period is
    a warning on the sim and refused on the real hand, whose watchdog would stop it. Before
    anything plans or moves."""
    model = controller_model(args.model, scenario)
    label = args.model or scenario.model
    why = controller_unavailable(controller, model)
    if why is not None:
        raise InputError("--controller", controller, f"{why} (the model here is {label}); "
                                                     "use --controller carrot or mppi, or --model NN")
    seconds = step_time(controller, model, scenario, gate, _controller_options(args, scenario, controller))
    period = args.period if args.real else CONTROL_PERIOD
    if seconds <= period:
        return model
    slow = (f"{controller} takes {seconds * 1e3:.0f} ms per step with the {label} model, more than the "
            f"{period * 1e3:.0f} ms control period")
    if args.real:
        raise InputError("--controller", controller, f"{slow}: the hand's watchdog would stop it; use a faster "
                                                     "controller (carrot) or model"
                                                     + (", or fewer samples (--option samples=N)"
                                                        if controller == "mppi" else ""))
    print(f"handplan track: warning: {slow}; the run goes slower than real time (about {seconds:.1f} s a step)",
          file=sys.stderr)
    return model


def _warn_coverage(model, goal=None, path=None) -> None:
    """Say when the goal or the plan lies outside the controller's model's training data."""
    for line in coverage_warnings(model, goal=goal, path=path):
        print(f"handplan track: warning: {line}", file=sys.stderr)


def _controller_options(args, scenario, controller) -> dict:
    options = dict(scenario.controller.options) if controller == scenario.controller.type else {}
    options.update(_parse_options(args.option))
    if args.recover:
        options["recover"] = True
    if args.adapt_settings is not None:
        options["adapt"] = args.adapt_settings
    return options


def _tracking(args, scenario, plan, controller, gate, **run):
    """The run, logged to rerun when asked (what was logged is kept whatever happens)."""
    from handplan.progress import progress_bar

    recording, log_step = args.open_recording(scenario, plan) if args.open_recording else (None, None)
    grasping = run.get("hand") is not None and run.get("grasp", True)
    try:
        with progress_bar(total=plan.steps, unit="step", desc=f"track {controller}") as bar:
            if grasping:
                bar.set_postfix_str("grasping")

            def on_step(step, row, decision, dt):
                if step == 0 and grasping:
                    bar.set_postfix_str("", refresh=False)
                bar.update_to(step + 1)
                if log_step is not None:
                    log_step(step, row, decision, dt)

            result, figures = track_scenario(scenario, plan, controller, model=args.controller_model, gate=gate,
                                             options=_controller_options(args, scenario, controller),
                                             on_step=on_step, realtime=args.real, period=args.period,
                                             max_steps=args.max_steps,
                                             force=args.force, **run)
            bar.finish(result.stop.replace("_", " "))
        if recording is not None:
            recording.log_tracked_path(result.rows)
    finally:
        if recording is not None:
            recording.close()
    return result, figures


def _recorder(target):
    """What opens the run's rerun recording on `target` (checked now, before anything moves); None
    without --rerun."""
    if not target:
        return None
    # rerun logging (handplan.viz, which imports scipy: ~0.6 s) only with --rerun
    from handplan.viz import open_track_recording, parse_target

    parse_target(target)
    return functools.partial(open_track_recording, target)


def _report(args, scenario, result, figures, plan_label: str) -> int:
    figures["plan"] = plan_label
    figures["rerun"] = args.rerun
    if args.out:
        run = result.to_run(figures, scenario.profile().name, str(scenario.hand))
        save_or_keep(args.out, lambda p: write_run(p, run))
    if args.json:
        json.dump(finite(figures), sys.stdout, default=summary_default)
        print()
    else:
        _print(figures, scenario)
    if result.stop == "interrupted":
        return 130
    return 0 if result.reached else 1


def _real_from_its_grasp(args, scenario, controller, gate, planned) -> int:
    """On the real hand without a plan: grasp, plan from the state the grasp left, then track.

    The plan starts where the object really is, not at the sim's grasp. While planning, the hand
    is observed every 0.2 s, which keeps its watchdog (it releases torque after 1 s) fed.
    """
    hand = _real_hand(args, scenario)
    try:
        return _track_from_its_grasp(args, scenario, controller, gate, hand, planned)
    finally:
        _say_unreleased(hand)


def _track_from_its_grasp(args, scenario, controller, gate, hand, planned) -> int:
    from handplan.progress import progress_bar

    with hand:
        with progress_bar(desc="track: grasping", unit="s"):
            grasped, row = start_from_grasp(hand, scenario)
        plan = planned(grasped, keep_alive=hand.observe)
        _warn_coverage(args.controller_model, goal=scenario.goal.position, path=plan.positions)
        if plan.status == "interrupted":
            print("handplan track: interrupted while planning; nothing was run", file=sys.stderr)
            return 130
        result, figures = _tracking(args, grasped, plan, controller, gate, hand=hand, grasp=False,
                                    episode_start=row)
    return _report(args, scenario, result, figures, "planned from the real grasp")


def _say_unreleased(hand) -> None:
    """After a real run: name any servo whose torque release was not confirmed, and what to do."""
    lost = getattr(hand, "unreleased", None)
    if lost:
        print(f"handplan track: torque release NOT confirmed on servo {', '.join(map(str, lost))}: power it off "
              f"or run `handplan hand release --port {hand.bus.port_name}`", file=sys.stderr)


def _parse_options(items) -> dict:
    out = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key.strip():
            raise InputError("--option", None, f"expected KEY=VALUE, got {item!r}")
        try:
            out[key.strip()] = load_yaml(value)
        except yaml.YAMLError:
            raise InputError("--option", key.strip(), f"cannot read the value {value!r}") from None
    return out


def _gate(args, scenario):
    # the failure gate (handplan.failure, which imports scipy: ~0.6 s) only when a run uses one
    from handplan.failure import FailureGate

    if args.no_gate:
        if args.gate or args.threshold is not None:
            raise InputError("--no-gate", None, "does not combine with --gate or --threshold")
        return None
    gate = FailureGate.resolve(args.gate, scenario, args.threshold)
    if gate is None and args.threshold is not None:
        raise InputError("--threshold", None, "no gate to apply it to (the scenario names none; pass --gate)")
    return gate


def _planner(args):
    """`planned(scenario, keep_alive=None)`: the plan to follow, --plan, else planned now (`keep_alive()` is
    called with every progress report, about every 0.2 s: a real hand's watchdog is fed that way)."""
    from handplan.progress import progress_bar

    # planning (handplan.planners: OMPL, and scipy through the failure gate: ~0.7 s) is imported here, when a
    # run starts and before any hand is opened, not by `handplan --help`
    from handplan.planners import load_plan, plan

    def planned(scenario, keep_alive=None):
        if args.plan:
            return load_plan(args.plan)
        budget = scenario.planner.time

        with progress_bar(total=round(budget, 1), unit="s", desc=f"plan {scenario.name}") as bar:
            def progress(t, b):
                bar.update_to(round(min(t, b), 1))
                if keep_alive is not None:
                    keep_alive()

            p = plan(scenario, model=args.model, progress=progress)
            # a plan found before the first report (every 0.2 s) still shows where the search ended
            bar.update_to(round(min(p.solve_time, budget), 1))
            bar.finish(f"{p.status} in {p.solve_time:.1f} s")
        if not p.exact:
            print(f"handplan track: no plan reaches the goal within {budget:g} s; following the closest one "
                  f"({p.predicted_goal_error_mm:.1f} mm short)", file=sys.stderr)
        return p

    return planned


def _real_hand(args, scenario):
    from handplan.progress import progress_bar

    from handplan.hardware.real import open_for_tracking

    cal = args.hand_calibration
    with progress_bar(desc="track: pre-flight checks (camera, markers, servos)", unit="s"):
        return open_for_tracking(port=args.port, baud=args.baud,
                                 camera=real_camera(args.camera, args.port, cal.fingers),
                                 intrinsics=args.intrinsics, calibration=cal, object_name=scenario.profile().name)


def _print(f, scenario) -> None:
    status = {"goal": "goal reached", "dropped": f"dropped ({f['reason']})",
              "hand_stopped": f"the hand stopped ({f['reason']})", "plan_done": "plan finished",
              "step_cap": "step cap reached" + (f" ({f['reason']})" if f["reason"] else ""),
              "lost_tracking": f"lost tracking ({f['reason']})",
              "interrupted": "interrupted (hand released)"}[f["stop"]]
    print(f"track {scenario.name} with {f['controller']}: {status}, {f['steps']} steps")
    print(f"  tracking RMSE {f['rmse_time_mm']:.2f} mm against the plan in time, "
          f"{f['rmse_nearest_mm']:.2f} mm to the nearest point of the path")
    print(f"  goal error {f['goal_error_mm']:.2f} mm (tolerance {scenario.goal.tolerance:g}); "
          f"success {'yes' if f['success'] else 'no'}; obstacle contact in {f['collision_steps']} steps")
    print(f"  compute per step: mean {f['compute_mean_ms']:.2f} ms, max {f['compute_max_ms']:.2f} ms"
          + (f"; {f['fallbacks']} fallbacks to the carrot" if f["fallbacks"] else "")
          + (f"; gate refused {f['refused']} candidate actions" if f["refused"] else "")
          + (f"; {f['recoveries']} stall recoveries" if f.get("recoveries") else ""))
    if f.get("pred_error_mm") is not None:
        drift = ""
        if f.get("drift"):
            drift = (f" ({_mm(f['pred_error_before_drift_mm'])} before the drift {f['drift']}, "
                     f"{_mm(f['pred_error_after_drift_mm'])} after)")
        print(f"  one-step prediction error of the applied actions: {_mm(f['pred_error_mm'])} mm{drift}")
    a = f.get("adaptation")
    if a:
        at = f" (at steps {', '.join(str(s) for s in a['reidentified_at'])})" if a["reidentified_at"] else ""
        print(f"  adaptation: {a['updates']} steps learnt, {a['reidentifications']} re-identifications{at}; "
              f"one-step position error {_mm(a['pred_error_base_mm'])} mm by the model alone, "
              f"{_mm(a['pred_error_corrected_mm'])} mm corrected")
    if f.get("rerun"):
        print(f"  rerun: {f['rerun']}")


def _mm(v) -> str:
    return "n/a" if v is None or not math.isfinite(v) else f"{v:.3f}"
