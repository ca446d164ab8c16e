"""`plan(scenario, ...)`: kinodynamic planning with OMPL on any transition model.

The planners are OMPL's control-based RRT, KPIECE1 and EST (built and run
by the OMPL library; handplan gives them the propagator, validity checker,
goal and projection), and SST, which OMPL 2.0.1's Python bindings cannot
construct, as handplan's own `ompl.base.Planner` (see `handplan.planners.sst`).
"""

from __future__ import annotations

import dataclasses
import gc
import math
import signal
import threading
import time

import numpy as np
from ompl import base as ob

from handplan import stopping
from handplan.errors import InputError
from handplan.failure import FailureGate
from handplan.geometry import CollisionChecker
from handplan.layout import CONTROL_PERIOD, wrap_angle
from handplan.planners.belief import belief_adapter
from handplan.planners.models import resolve_model
from handplan.planners.plan_file import Plan, PlanTree
from handplan.planners.problem import OmplSetup, PlanningProblem, seed_ompl
from handplan.planners.space import KEY
from handplan.scenario import MAX_PLAN_TIME, MAX_SEED, RobustSpec, Scenario, load_scenario
from handplan.scenario_start import scenario_start

PLANNERS = {"rrt": "RRT", "kpiece": "KPIECE1", "est": "EST", "sst": "SST"}
_MODES = ("action", "goal", "explore")


def _resolve(scenario):
    if isinstance(scenario, Scenario):
        return scenario
    return load_scenario(scenario)


class _Interrupt:
    """Turns Ctrl-C into a flag the termination condition reads (main thread only)."""

    def __init__(self, problem, enabled: bool):
        self.problem = problem
        self.enabled = enabled and threading.current_thread() is threading.main_thread()
        self._old = None

    def __enter__(self):
        if self.enabled:
            self._old = signal.getsignal(signal.SIGINT)

            def handler(signum, frame):
                if self.problem.interrupted:  # a second Ctrl-C: give up at once
                    raise KeyboardInterrupt
                self.problem.interrupted = True

            signal.signal(signal.SIGINT, handler)
        return self

    def __exit__(self, *exc):
        if self.enabled:
            signal.signal(signal.SIGINT, self._old)
        return False


def build_problem(scenario, model=None, *, planner_spec=None, gate="scenario", threshold=None, options=None):
    """(problem, model label): the scenario's start computed and the model wrapped, ready for OMPL."""
    sc = _resolve(scenario)
    adapter, label = resolve_model(model, sc)
    if (planner_spec or sc.planner).robust is not None and adapter.kind == "learned":
        # the sim, deterministic, keeps its own
        adapter = belief_adapter(adapter.model, feedback=(planner_spec or sc.planner).robust.feedback,
                                 max_load=adapter.max_load)
    if gate == "scenario":
        gate_obj = FailureGate.resolve(sc.gate)
        if threshold is None and sc.gate is not None:
            threshold = sc.gate.threshold
    else:
        gate_obj = FailureGate.resolve(gate)
    problem = PlanningProblem(sc, adapter, gate=gate_obj, threshold=threshold, spec=planner_spec or sc.planner,
                              **(options or {}))
    hand, first, start_row = scenario_start(sc)
    problem.set_start(hand, first, start_row)
    if problem.goal_distance(*problem.table.aux[0, :3]) < sc.goal.tolerance:
        raise InputError(sc.source, "goal", "the start already satisfies the goal")
    return problem, label


def plan(scenario, model=None, planner: str | None = None, time: float | None = None, seed: int | None = None, *,
         gate="scenario", threshold: float | None = None, controls: str | None = None, progress=None,
         handle_interrupt: bool = True, sst_options: dict | None = None, options: dict | None = None,
         robust=None) -> Plan:
    """Plan the scenario; returns the best plan found (`plan.exact` says whether it reaches the goal).

    scenario: a Scenario or a scenario file; model: None (the scenario's model), "sim", a model file or a
    TransitionModel; planner: rrt | kpiece | est | sst (default: the scenario's); time: budget (s); seed;
    gate: "scenario" (the scenario's gate, if any), None, or an object with p_fail(states, actions);
    progress(elapsed, budget) is called while planning. Ctrl-C stops planning and returns the best plan
    so far (status "interrupted"). `options` tunes the problem (lookahead, steer_every, cell_size,
    load_scale: see PlanningProblem); `sst_options` the SST planner (selection_radius, pruning_radius,
    optimize). `robust`: True (the scenario's bounds, else the defaults) or a RobustSpec plans in belief
    space (`handplan.planners.belief`); None as the scenario says.
    """
    sc = _resolve(scenario)
    spec = sc.planner
    changes = {}
    if planner is not None:
        if planner not in PLANNERS:
            raise InputError("planner", None, f"unknown planner {planner!r}; expected one of {', '.join(PLANNERS)}")
        changes["name"] = planner
    if time is not None:
        if not 0 < time <= MAX_PLAN_TIME:
            raise InputError("time", None, f"expected a number of seconds in (0, {MAX_PLAN_TIME:g}], got {time}")
        changes["time"] = float(time)
    if seed is not None:
        if not 0 <= seed <= MAX_SEED:
            raise InputError("seed", None, f"expected an integer in [0, {MAX_SEED}], got {seed}")
        changes["seed"] = int(seed)
    if controls is not None:
        changes["controls"] = controls
    if robust is not None:
        changes["robust"] = (spec.robust or RobustSpec()) if robust is True else robust
    spec = dataclasses.replace(spec, **changes)
    problem, label = build_problem(sc, model, planner_spec=spec, gate=gate, threshold=threshold, options=options)
    seeded = seed_ompl(spec.seed)
    setup = OmplSetup(problem)
    try:
        planner_obj = setup.make_planner(spec.name, **(sst_options or {}))
        setup.configure_for(spec.name)
        setup.ss.setPlanner(planner_obj)
        setup.ss.setup()
        budget = float(spec.time)
        t0 = _now()
        deadline = t0 + budget
        last = [t0]

        def stop() -> bool:
            now = _now()
            if progress is not None and now - last[0] > 0.2:
                last[0] = now
                progress(now - t0, budget)
            return problem.interrupted or stopping.stop_requested() or now >= deadline

        ptc = ob.PlannerTerminationCondition(stop)
        # SIGTERM and SIGHUP, recorded (handplan.stopping), end the search as Ctrl-C does: never an
        # exception raised into OMPL's callback
        with _Interrupt(problem, handle_interrupt), stopping.protected():
            status = setup.ss.solve(ptc)
        solve_time = _now() - t0
        exact = bool(setup.ss.haveExactSolutionPath())
        end_key = None
        if setup.ss.haveSolutionPath():
            path = setup.ss.getSolutionPath()
            last_state = path.getState(path.getStateCount() - 1)
            end_key = int(last_state[KEY] * 1e9 + 0.5)
            del path, last_state
        stats = {"ompl_status": status.asString(), "propagations": problem.propagations,
                 "model_calls": problem.adapter.calls, "lookahead_steps": problem.adapter.lookahead_steps,
                 "restores": problem.adapter.restores,
                 "propagate_seconds": round(problem.propagate_seconds, 4),
                 "table_entries": problem.table.n, "ompl_seeded": seeded}
        if spec.name == "sst":
            stats["tree_nodes"] = planner_obj.nodes
        del planner_obj, ptc, status
    finally:
        setup.close()
        del setup
        gc.collect()
    return _make_plan(problem, sc, label, spec, end_key, exact, solve_time, stats)


def _now() -> float:
    return time.perf_counter()


def _make_plan(problem, sc, label, spec, end_key, exact, solve_time, stats) -> Plan:
    tab = problem.table
    best_key, best_d = problem.best_valid()
    if end_key is None or not (0 <= end_key < tab.n) or not tab.valid[end_key]:
        end_key = best_key
        exact = best_d < sc.goal.tolerance
    elif not exact:
        d_end = problem.goal_distance(*tab.aux[end_key, :3])
        if best_d < d_end:
            end_key = best_key
    keys = tab.chain(end_key)
    ms = tab.mstate[keys]
    states = problem.adapter.rows(ms)
    actions = tab.aux[keys[1:], 5:].copy()
    restored = [i for i, k in enumerate(keys[1:]) if tab.restored[k]] if problem.adapter.kind == "sim" else []
    aux = tab.aux[keys]
    seg = []
    for i, k in enumerate(keys[1:]):
        if tab.seg[k] or not seg:
            seg.append({"first": i, "steps": 1, "mode": _MODES[tab.mode[k]]})
        else:
            seg[-1]["steps"] += 1
    x, y, a = aux[-1, :3]
    err = math.hypot(x - sc.goal.position[0], y - sc.goal.position[1])
    ang_err = None
    if sc.goal.angle is not None and problem.oriented:
        ang_err = abs(wrap_angle(a - sc.goal.angle))
    if exact and not sc.goal.satisfied(x, y, a if problem.oriented else None):
        exact = False
    pf = pd = None
    if problem.gate is not None:
        pf = np.array([tab.pfail[k] for k in keys[1:]])
        if problem.drop_per_step:
            pd = problem.step_drop(pf)
    length = float(np.sum(np.hypot(np.diff(aux[:, 0]), np.diff(aux[:, 1])))) if len(aux) > 1 else 0.0
    stats = dict(stats, start=[float(v) for v in aux[0, :3]])
    if problem.risk is not None:
        stats["belief"] = problem.belief_summary(keys)
        if exact and stats["belief"]["p_goal"] < problem.robust.goal:
            exact = False  # inside on the mean, not probably enough
    interrupted = problem.interrupted or stopping.stop_requested()
    status = "exact" if exact else ("interrupted" if interrupted else "approximate")
    return Plan(
        scenario=sc.name, object=problem.profile.name, hand=sc.hand, model=label, planner=spec.name,
        states=states, actions=actions, durations=np.full(len(actions), CONTROL_PERIOD), exact=exact,
        solve_time=float(solve_time), predicted_goal_error_mm=float(err), path_length_mm=length, p_fail=pf,
        p_drop=pd, status=status, scenario_file=sc.source, model_kind=problem.adapter.kind, controls=spec.controls,
        seed=int(spec.seed), time_budget=float(spec.time), goal=sc.goal.to_dict(), segments=seg,
        predicted_goal_angle_error=ang_err, stats=stats, restored=restored,
        tree=PlanTree(tab.aux[: tab.n, :2].copy(), np.asarray(tab.parent, dtype=np.int64),
                      np.asarray(tab.valid, dtype=bool)),
    )


# ---------------------------------------------------------------------------- open-loop replay in the sim

def verify_plan(plan: Plan, scenario) -> dict:
    """Replay the plan's actions open-loop on the simulated hand from the scenario's start.

    Reports the predicted-vs-simulated position error (max and final, mm), whether the simulated
    object reached the goal, dropped, or touched an obstacle: how far the planning model can be trusted.
    The replay restores the simulator's state (`set_state(get_state())`, which leaves the solver
    cold) before the steps the planner propagated from a restored state (`plan.restored`), so a
    plan made on the sim replays exactly; `continuous_max_error_mm` is the replay without them,
    as a tracking run steps the sim (the difference is the solver's warm start, which no restored
    state carries).
    """
    sc = _resolve(scenario)
    checker = CollisionChecker(sc.profile(), sc.obstacles)
    sim, failure = _replay(plan, sc, set(plan.restored))
    n = len(sim)
    pred = plan.states[:n, :2]
    err = np.hypot(sim[:, 0] - pred[:, 0], sim[:, 1] - pred[:, 1])
    continuous = err
    if plan.restored:
        free, _ = _replay(plan, sc, set())
        m = min(len(free), len(plan.states))
        continuous = np.hypot(*(free[:m, :2] - plan.states[:m, :2]).T)
    collisions = int(checker.collides_many(sim).sum()) if not checker.empty else 0
    outside = int(sum(not sc.workspace.contains(x, y) for x, y in sim[:, :2]))
    x, y, a = sim[-1]
    reached = failure is None and sc.goal.satisfied(x, y, a)
    return {
        "steps_replayed": n - 1, "steps_planned": plan.steps,
        "max_error_mm": float(np.nanmax(err)) if n else math.nan,
        "final_error_mm": float(err[-1]) if n else math.nan,
        "mean_error_mm": float(np.nanmean(err)) if n else math.nan,
        "continuous_max_error_mm": float(np.nanmax(continuous)) if len(continuous) else math.nan,
        "sim_final": [float(x), float(y), float(a)],
        "sim_goal_error_mm": float(math.hypot(x - sc.goal.position[0], y - sc.goal.position[1])),
        "sim_reached_goal": bool(reached), "sim_failure": failure,
        "sim_collision_steps": collisions, "sim_outside_steps": outside,
    }


def _replay(plan: Plan, scenario, restore_at: set) -> tuple[np.ndarray, str | None]:
    """(poses (n, 3) from the start, failure or None) of the plan's actions on the simulated hand,
    its state restored before the steps in `restore_at`."""
    hand, _, row = scenario_start(scenario)
    poses = [row[:3].copy()]
    for i, a in enumerate(plan.actions):
        if i in restore_at:
            hand.set_state(hand.get_state())
        r = hand.step(a)
        if not r.ok:
            return np.array(poses), r.reason
        poses.append(hand.observe()[:3])
    return np.array(poses), None


def check_plan_states(plan: Plan, scenario) -> dict:
    """Validity of every state of a plan: in the workspace and collision-free, keeping the planner's
    clearance (for tests and reports)."""
    sc = _resolve(scenario)
    checker = CollisionChecker(sc.profile(), sc.obstacles, clearance=sc.planner.clearance)
    poses = plan.states[:, :3].copy()
    poses[~np.isfinite(poses[:, 2]), 2] = 0.0
    inside = np.array([sc.workspace.contains(x, y) for x, y in poses[:, :2]])
    hits = checker.collides_many(poses)
    return {"states": len(poses), "outside": int((~inside).sum()), "collisions": int(hits.sum()),
            "all_valid": bool(inside.all() and not hits.any())}
