"""The planning problem in OMPL's terms: spaces, propagator, validity, goal.

OMPL state (a 6-D real vector)::

    [x, y, angle * angle_scale, load1 * load_scale, load2 * load_scale, key * KEY_SCALE]

x, y (mm), the scaled angle (mm of arc at half the object's bounding
radius; 0 for circles or models without an angle) and the scaled actuator
loads are what distances and nearest-neighbour searches see; projections
(KPIECE1, EST) x, y and the grip, the goal x, y and the angle. The loads stand
for the hand's hidden configuration (how far it has closed): the same
object position reached at another closing level moves differently next,
and a little weight on them (LOAD_SCALE mm per load unit) lets RRT-like
planners tell such states apart. The last coordinate is an index into the
`NodeTable`, which holds the model's full state for every propagated step
(the simulator's state vector or the learned model's features), its
parent, the action taken, validity and failure probability. KEY_SCALE keeps
that coordinate's share of any distance below 0.1 mm.

Control (a real vector; OMPL's uniform control sampler draws it)::

    discrete:    [mode, tx, ty]
    continuous:  [mode, g1, g2, tx, ty]

`mode` in [0, 1) picks what the control does for its whole duration:
below `steer` it steers toward the goal, below `steer + explore` toward the
target (tx, ty), otherwise it applies a plain action (one of the eight
discrete actions by sub-interval, or (g1, g2)). The extension that follows a
goal-biased sample (RRT and EST call the goal's `sampleGoal` right before
extending toward it) always steers to the goal: OMPL 2.0.1's bindings do not
let Python replace the directed control sampler, so this is how the goal-biased
expansions get the steering heuristic. Steering is the heuristic
that makes narrow goals reachable: every few steps it predicts, with one
batched model call, where each candidate action (the eight, plus (g1, g2)
for continuous controls) moves the object in a short look-ahead and takes
the one ending closest to the target without hitting an obstacle or
exceeding the failure gate. Because the propagator records the action
actually applied at every step, the plan never needs to re-derive it.
"""

from __future__ import annotations

import math
import time

import numpy as np
from ompl import base as ob
from ompl import control as oc
from ompl import util as ou

from handplan.errors import InputError
from handplan.failure.gate import FailureGate
from handplan.geometry import CollisionChecker
from handplan.layout import ACTION_LIMIT, CONTROL_PERIOD, discrete_actions, hand_layout, wrap_angle
from handplan.planners.belief import BeliefRisk
from handplan.planners.space import KEY, KEY_MAX, KEY_SCALE, LOAD_BOUND, LOAD_SCALE, grip_pair, load_signs
from handplan.planners.sst import SST
from handplan.sim.hand_params import load_hand

GRIP_CELL = 10.0  # load units per projection cell along the grip
TYPICAL_SPEED = 0.1  # mm per 0.1 s step: how fast the fingers roll an object sideways
EST_CELL_FACTOR = 4.0  # EST's density grid: cells this many times KPIECE1's (about one control's motion)
GOAL_LOAD_JITTER = 5.0  # load units around the best node's loads in goal samples
MODE_ACTION, MODE_GOAL, MODE_EXPLORE = 0, 1, 2


_OMPL_SEEDED = [False]


def seed_ompl(seed: int) -> bool:
    """Seed OMPL's random generators; only possible once per process, before OMPL draws any number.

    Returns whether the seed took effect (later calls leave OMPL's generators as they are).
    """
    if _OMPL_SEEDED[0]:
        return False
    ou.RNG.setSeed(int(seed) + 1)  # OMPL treats seed 0 as "pick one"
    _OMPL_SEEDED[0] = True
    return True


class NodeTable:
    """Every propagated step: model state, parent, pose, action, validity, p_fail."""

    def __init__(self, size: int, capacity: int = 16384, action_dim: int = 2):
        self.size = size
        self._cap = capacity
        self.mstate = np.empty((capacity, size))
        self.aux = np.empty((capacity, 5 + action_dim))  # x, y, angle, load1, load2, g1 .. gd
        self.parent: list[int] = []
        self.valid: list[bool] = []
        self.pfail: list[float] = []
        self.seg: list[bool] = []  # first step of a control
        self.mode: list[int] = []
        #: the step started from a restored simulator state (no solver warm start; see SimAdapter)
        self.restored: list[bool] = []
        #: belief-space planning: P(collision) of each state, P(no drop) from the root to it
        self.pcollide: list[float] = []
        self.nodrop: list[float] = []
        self.rows: dict[int, np.ndarray] = {}  # RUM rows, kept only when a gate needs them
        self.n = 0

    def add(self, parent, ms, x, y, a, l1, l2, action, valid, pfail, seg, mode, restored=False, pcollide=0.0,
            nodrop=1.0) -> int:
        n = self.n
        if n == self._cap:
            self._grow()
        self.mstate[n] = ms
        aux = self.aux[n]
        aux[0], aux[1], aux[2], aux[3], aux[4] = x, y, a, l1, l2
        aux[5:] = action
        self.parent.append(parent)
        self.valid.append(valid)
        self.pfail.append(pfail)
        self.seg.append(seg)
        self.mode.append(mode)
        self.restored.append(restored)
        self.pcollide.append(pcollide)
        self.nodrop.append(nodrop)
        self.n = n + 1
        return n

    def _grow(self) -> None:
        if self._cap >= KEY_MAX:
            raise MemoryError("the planner's node table is full")
        cap = self._cap * 2
        for name in ("mstate", "aux"):
            old = getattr(self, name)
            new = np.empty((cap, old.shape[1]))
            new[: self._cap] = old
            setattr(self, name, new)
        self._cap = cap

    def truncate(self, n: int) -> None:
        self.n = n
        for lst in (self.parent, self.valid, self.pfail, self.seg, self.mode, self.restored, self.pcollide,
                    self.nodrop):
            del lst[n:]
        for k in [k for k in self.rows if k >= n]:
            del self.rows[k]

    def chain(self, key: int) -> list[int]:
        """Keys from the root to `key`."""
        out = []
        while key >= 0:
            out.append(key)
            key = self.parent[key]
        out.reverse()
        return out


class PlanningProblem:
    """Scenario + model adapter + gate, wired as OMPL callbacks."""

    def __init__(self, scenario, adapter, *, gate=None, threshold: float | None = None, spec=None,
                 lookahead: int | None = None, steer_every: int | None = None, cell_size: float | None = None,
                 load_scale: float = LOAD_SCALE):
        self.scenario = scenario
        self.spec = spec or scenario.planner
        self.adapter = adapter
        self.profile = scenario.profile()
        self.checker = CollisionChecker(self.profile, scenario.obstacles, clearance=self.spec.clearance)
        self.goal = scenario.goal
        self.gate = gate
        #: P(fail) -> P(drop on this step), what P(no drop) multiplies: the gate's calibrated
        #: conversion, or P(fail) itself for a gate that has none (an overestimate)
        self.step_drop = gate.step_drop if isinstance(gate, FailureGate) else (lambda p: np.asarray(p, dtype=float))
        #: whether `step_drop` is the gate's calibrated per-step P(drop) (what a plan file records as p_drop)
        self.drop_per_step = isinstance(gate, FailureGate) and gate.per_step
        self.threshold = (threshold if threshold is not None else getattr(gate, "threshold", 0.5)) if gate else 1.0
        self.oriented = (not self.profile.circular) and adapter.has_angle
        self.angle_scale = 0.5 * self.profile.bounding_radius if self.oriented else 0.0
        self.load_scale = float(load_scale) if adapter.has_hidden else 0.0
        ws = scenario.workspace
        self.wx, self.wy = ws.x, ws.y
        self.continuous = self.spec.controls == "continuous"
        self.steer_goal = float(self.spec.steer)
        self.steer_all = float(self.spec.steer + self.spec.explore)
        sim = adapter.kind == "sim"
        # steering looks 5 steps ahead and decides every 5 steps with a learned model (one batched
        # call per look-ahead step); the simulator pays a full step per candidate and look-ahead
        # step, so it looks 2 steps ahead and decides every 8
        self.lookahead = lookahead or (2 if sim else 5)
        self.steer_every = steer_every or (8 if sim else 5)
        # KPIECE1/EST grid cells: a quarter of what one control typically moves the object, so that
        # most expansions leave their cell (in-hand motion is slow: ~0.1 mm per step)
        lo, hi = self.spec.steps
        self.typical_motion = TYPICAL_SPEED * 0.5 * (lo + hi)
        self.cell_size = float(cell_size) if cell_size is not None else 0.25 * self.typical_motion
        hand = load_hand(scenario.hand)
        #: the hand's rows and actions (d actuators), and each actuator's load sign (`grip_pair`)
        self.layout, self.signs = hand_layout(hand.n_fingers), load_signs(hand)
        self.action_dim = self.layout.action_dim
        actions = discrete_actions(hand.n_fingers)
        self._actions = [np.array(a, dtype=float) for a in actions]
        self._cands = np.array(actions, dtype=float)
        self._n_plain = len(actions)
        self._inv_plain = float(self._n_plain) / (1.0 - self.steer_all) if self.steer_all < 1.0 else 0.0
        self.table = NodeTable(adapter.size, action_dim=self.action_dim)
        #: belief-space planning (`handplan.planners.belief`): the bounds, and their probabilities
        self.robust = self.spec.robust
        self.risk = BeliefRisk(self.robust, self.checker, self.goal) if self.robust is not None else None
        self.rng = np.random.default_rng(self.spec.seed)
        self.interrupted = False
        self.propagations = 0
        self.propagate_seconds = 0.0
        self._reset_cache()

    # ------------------------------------------------------------------ start

    def set_start(self, hand, episode_row, start_row) -> None:
        sc = self.scenario
        ms = self.adapter.initial(hand, episode_row, start_row)
        x, y, a = self.adapter.pose(ms)
        l1, l2 = grip_pair(np.asarray(start_row, dtype=float)[self.layout.loads], self.signs)
        if not sc.workspace.contains(x, y):
            raise InputError(sc.source, "start", f"the start ({x:.1f}, {y:.1f}) mm lies outside the workspace "
                                                 f"x {list(sc.workspace.x)}, y {list(sc.workspace.y)}")
        hit = self.checker.first_hit(x, y, a)
        if hit is not None:
            raise InputError(sc.source, "start", f"the object's profile at the start ({x:.1f}, {y:.1f}) overlaps "
                                                 f"obstacle {sc.obstacles[hit].name!r}")
        self.table.truncate(0)
        self.table.add(-1, ms, x, y, a, l1, l2, np.zeros(self.action_dim), True, 0.0, True, MODE_ACTION)
        if self.gate is not None:
            self.table.rows[0] = np.asarray(start_row, dtype=float)
        self.start_row = np.asarray(start_row, dtype=float)

    def reset(self) -> None:
        """Forget everything but the start (between benchmark runs)."""
        self.table.truncate(1)
        self.adapter.held = None
        self.interrupted = False
        self._reset_cache()

    def _reset_cache(self) -> None:
        self._gx, self._gy = self.goal.position
        self._p_goal: dict[int, float] = {}  # P(goal) of the table entries asked about, by key
        self.best_key = 0  # the valid entry closest to the goal centre so far (position only)
        self.best_distance = math.inf
        self._last_key = -1
        self._last_c0 = -1.0
        self._last_mode = MODE_ACTION
        self.goal_sampled = False  # set by the goal when a planner samples it
        self._last_action = self._actions[0]
        self._since = 0

    # ------------------------------------------------------------------ geometry and goal

    def goal_distance(self, x: float, y: float, a: float) -> float:
        """Goal distance in mm: position error, or the angle error scaled to the position tolerance."""
        g = self.goal
        d = math.hypot(x - g.position[0], y - g.position[1])
        if g.angle is not None and self.oriented:
            e = abs(wrap_angle(a - g.angle))
            d = max(d, e * g.tolerance / g.angle_tolerance)
        return d

    def goal_score(self, x: float, y: float, a: float, key: int) -> float:
        """`goal_distance`, but in belief space a state whose mean is inside the goal counts as
        reached only when P(inside the goal) is high enough: short of it, it scores just outside
        the tolerance (the less probable, the farther)."""
        d = self.goal_distance(x, y, a)
        if self.risk is None or d >= self.goal.tolerance or not 0 <= key < self.table.n:
            return d
        p = self.goal_probability(key)
        if p >= self.robust.goal:
            return d
        return self.goal.tolerance * (1.0 + (self.robust.goal - p))

    def goal_probability(self, key: int) -> float:
        """P(the object is inside the goal region) at table entry `key` (1 or 0 with no belief)."""
        if key not in self._p_goal:
            x, y, a = (float(v) for v in self.table.aux[key, :3])
            cov = self.adapter.position_cov(self.table.mstate[key]) if self.risk is not None else None
            angle = a if self.oriented else None
            self._p_goal[key] = (self.risk.goal_probability(x, y, angle, cov) if self.risk is not None
                                 else float(self.goal.satisfied(x, y, angle)))
        return self._p_goal[key]

    def belief_summary(self, keys: list[int]) -> dict:
        """What the belief says of a plan (the table entries `keys`, root first)."""
        end = keys[-1]
        cov = self.adapter.position_cov(self.table.mstate[end])
        cal = getattr(self.adapter, "calibration", None)  # a learned belief's; the sim has none
        return {"p_goal": self.goal_probability(end),
                "p_collision_max": float(max(self.table.pcollide[k] for k in keys)),
                "p_no_drop": float(self.table.nodrop[end]) if self.gate is not None else None,
                "final_position_std_mm": self.risk.max_std(cov), "bounds": self.robust.to_dict(),
                "model": self.adapter.kind, "variance_scale": None if cal is None else cal.scale,
                "variance_exponent": None if cal is None else cal.exponent}

    def pose_valid(self, x: float, y: float, a: float) -> bool:
        return (self.wx[0] <= x <= self.wx[1] and self.wy[0] <= y <= self.wy[1]
                and (self.checker.empty or not self.checker.collides(x, y, a)))

    # ------------------------------------------------------------------ OMPL callbacks

    def propagate(self, start, control, duration, result) -> None:
        """OMPL's state propagator: one 0.1 s model step under `control`."""
        t0 = time.perf_counter()
        key = int(start[KEY] * 1e9 + 0.5)
        c0 = control[0]
        tab = self.table
        ms = tab.mstate[key]
        cont = key == self._last_key and c0 == self._last_c0
        if cont:
            mode = self._last_mode
        else:
            mode = MODE_ACTION if c0 >= self.steer_all else (MODE_GOAL if c0 < self.steer_goal else MODE_EXPLORE)
            if self.goal_sampled:
                # the planner just drew the goal as its target (goal bias) and extends toward it:
                # steer there, whatever control it drew
                self.goal_sampled = False
                if self.steer_goal > 0:
                    mode = MODE_GOAL
        if mode != MODE_ACTION:
            if cont and self._since + 1 < self.steer_every:
                self._since += 1
                action = self._last_action
            else:
                self._since = 0
                if mode == MODE_GOAL:
                    target = self.goal.position
                else:
                    k = 1 + self.action_dim if self.continuous else 1
                    target = (control[k], control[k + 1])
                extra = [control[i] for i in range(1, 1 + self.action_dim)] if self.continuous else None
                action = self._steer(key, ms, target, mode == MODE_GOAL, extra)
        else:
            if self.continuous:
                action = self._last_action if cont else np.array(
                    [control[i] for i in range(1, 1 + self.action_dim)])
            else:
                i = int((c0 - self.steer_all) * self._inv_plain)
                last = self._n_plain - 1
                action = self._actions[i if i < last + 1 else last]
        pf = 0.0
        if self.gate is not None:
            row = tab.rows.get(key)
            if row is None:
                row = self.adapter.row(ms, key)
            pf = float(self.gate.p_fail(row[None, :], action[None, :])[0])
        nxt, ok = self.adapter.step(ms, action, key)
        x, y, a = self.adapter.pose(nxt)
        l1, l2 = self.adapter.hidden(nxt)
        # the gate allows an action when P(fail) < threshold (threshold 1: anything but NaN)
        valid = ok and (self.gate is None or pf < self.threshold) and self.pose_valid(x, y, a)
        pc, nodrop = 0.0, 1.0
        if self.risk is not None:
            nodrop = tab.nodrop[key] * (1.0 - float(self.step_drop(pf)))
            if valid:
                pc = self.risk.collision(x, y, a, self.adapter.position_cov(nxt))
                drop = self.robust.drop
                valid = pc <= self.robust.collision and (drop is None or 1.0 - nodrop <= drop)
        new = tab.add(key, nxt, x, y, a, l1, l2, action, valid, pf, not cont, mode, self.adapter.restored_last,
                      pc, nodrop)
        self.adapter.held = new
        if valid:
            d = math.hypot(x - self._gx, y - self._gy)
            if d < self.best_distance:
                self.best_distance, self.best_key = d, new
        if self.gate is not None and valid:
            tab.rows[new] = self.adapter.row(nxt, new)
        result[0] = x
        result[1] = y
        result[2] = a * self.angle_scale
        result[3] = l1 * self.load_scale
        result[4] = l2 * self.load_scale
        result[5] = new * KEY_SCALE
        self._last_key = new
        self._last_c0 = c0
        self._last_action = action
        self._last_mode = mode
        self.propagations += 1
        self.propagate_seconds += time.perf_counter() - t0

    def _steer(self, key, ms, target, to_goal: bool, extra) -> np.ndarray:
        cands = self._cands
        if extra is not None:
            cands = np.vstack([cands, np.clip(np.array(extra, dtype=float), -ACTION_LIMIT, ACTION_LIMIT)])
        pos, ok = self.adapter.lookahead(ms, cands, self.lookahead)
        d = (pos[:, 0] - target[0]) ** 2 + (pos[:, 1] - target[1]) ** 2
        a0 = self.table.aux[key, 2]
        for i in range(len(cands)):
            if not ok[i] or not self.pose_valid(pos[i, 0], pos[i, 1], a0):
                d[i] = np.inf
        if self.gate is not None:
            row = self.table.rows.get(key)
            if row is None:
                row = self.adapter.row(ms, key)
            pf = np.asarray(self.gate.p_fail(np.repeat(row[None, :], len(cands), axis=0), cands), dtype=float)
            d[~(pf < self.threshold)] = np.inf
        i = int(np.argmin(d))
        return cands[i].copy() if extra is not None else self._actions[i]

    def is_valid(self, state) -> bool:
        key = int(state[KEY] * 1e9 + 0.5)
        if 0 <= key < self.table.n:
            return self.table.valid[key]
        a = state[2] / self.angle_scale if self.angle_scale else 0.0
        return self.pose_valid(state[0], state[1], a)

    def should_stop(self) -> bool:
        return self.interrupted

    def goal_sample_loads(self, rng) -> tuple[float, float]:
        """Scaled loads for a goal sample: half the time near the best node's, else anywhere.

        A goal sample only says where the object should be; its loads decide which node a
        nearest-neighbour planner extends toward it. Near the best node's loads, goal bias keeps
        working on the node that got closest; random loads keep other closing levels in play.
        """
        lb = LOAD_BOUND * self.load_scale
        if rng.random() < 0.5:
            l1, l2 = self.table.aux[self.best_key, 3:5]
            j = GOAL_LOAD_JITTER * self.load_scale
            return float(l1) * self.load_scale + rng.uniform(-j, j), float(l2) * self.load_scale + rng.uniform(-j, j)
        return rng.uniform(0.0, lb), rng.uniform(-lb, 0.0)

    def state_values(self, key: int) -> tuple[float, ...]:
        """The OMPL state coordinates of table entry `key`."""
        x, y, a, l1, l2 = self.table.aux[key, :5]
        return (float(x), float(y), float(a) * self.angle_scale, float(l1) * self.load_scale,
                float(l2) * self.load_scale, key * KEY_SCALE)

    # ------------------------------------------------------------------ control sampling (own planners)

    def sample_control(self, control) -> None:
        rng = self.rng
        control[0] = rng.random()
        k = 1
        if self.continuous:
            for i in range(1, 1 + self.action_dim):
                control[i] = rng.uniform(-ACTION_LIMIT, ACTION_LIMIT)
            k = 1 + self.action_dim
        control[k] = rng.uniform(*self.wx)
        control[k + 1] = rng.uniform(*self.wy)

    def control_dim(self) -> int:
        return 3 + self.action_dim if self.continuous else 3

    # ------------------------------------------------------------------ best nodes

    def best_valid(self) -> tuple[int, float]:
        """The valid table entry closest to the goal: (key, goal distance)."""
        n = self.table.n
        aux = self.table.aux[:n]
        g = self.goal
        d = np.hypot(aux[:, 0] - g.position[0], aux[:, 1] - g.position[1])
        if g.angle is not None and self.oriented:
            e = np.abs(wrap_angle(aux[:, 2] - g.angle))
            d = np.maximum(d, e * g.tolerance / g.angle_tolerance)
        valid = np.fromiter(self.table.valid, dtype=bool, count=n)
        d = np.where(valid, d, np.inf)
        k = int(np.argmin(d))
        return k, float(d[k])


# ---------------------------------------------------------------------------- OMPL objects

def _goal_class():
    class ScenarioGoal(ob.GoalSampleableRegion):
        """The scenario's goal region; samples its centre (for goal bias)."""

        def __init__(self, si, problem):
            super().__init__(si)
            self.problem = problem
            self.setThreshold(problem.goal.tolerance)
            g = problem.goal
            self._sample = (g.position[0], g.position[1], (g.angle or 0.0) * problem.angle_scale)
            self._rng = problem.rng

        def distanceGoal(self, state):
            p = self.problem
            a = state[2] / p.angle_scale if p.angle_scale else 0.0
            return p.goal_score(state[0], state[1], a, int(state[KEY] * 1e9 + 0.5))

        def sampleGoal(self, state):
            # RRT and EST sample the goal right before extending toward it: the propagator
            # sees the flag on that extension's first step and steers to the goal
            self.problem.goal_sampled = True
            state[0], state[1], state[2] = self._sample
            state[3], state[4] = self.problem.goal_sample_loads(self._rng)
            state[5] = 0.0

        def maxSampleCount(self):
            return 1

    return ScenarioGoal


class OmplSetup:
    """The SimpleSetup of one problem, with everything it references kept alive."""

    def __init__(self, problem: PlanningProblem):
        ou.setLogLevel(ou.LOG_NONE)  # OMPL's console messages would only clutter the command's output
        self.problem = p = problem
        space = ob.RealVectorStateSpace(6)
        b = ob.RealVectorBounds(6)
        amax = math.pi * p.angle_scale + 1e-6 if p.angle_scale else 1.0
        lb = LOAD_BOUND * p.load_scale if p.load_scale else 1.0
        # load1 pulls positive, load2 negative (the real servos' signs)
        self.state_bounds = (p.wx, p.wy, (-amax, amax), (-0.1 * lb, lb), (-lb, 0.1 * lb), (0.0, KEY_MAX * KEY_SCALE))
        for i, (lo, hi) in enumerate(self.state_bounds):
            b.setLow(i, float(lo))
            b.setHigh(i, float(hi))
        space.setBounds(b)
        if p.load_scale:
            # KPIECE1's and EST's grid: x, y and the grip (load1 - load2, how hard the hand squeezes)
            mat = np.zeros((3, 6), order="F")
            mat[0, 0] = mat[1, 1] = 1.0
            mat[2, 3], mat[2, 4] = 0.5, -0.5
            self.projection = ob.RealVectorLinearProjectionEvaluator(space, self.cell_sizes("kpiece"), mat)
        else:
            self.projection = ob.RealVectorOrthogonalProjectionEvaluator(space, self.cell_sizes("kpiece"), [0, 1])
        space.registerDefaultProjection(self.projection)
        cdim = p.control_dim()
        cspace = oc.RealVectorControlSpace(space, cdim)
        cb = ob.RealVectorBounds(cdim)
        cb.setLow(0, 0.0)
        cb.setHigh(0, 1.0 - 1e-12)
        k = 1
        if p.continuous:
            for i in range(1, 1 + p.action_dim):
                cb.setLow(i, -ACTION_LIMIT)
                cb.setHigh(i, ACTION_LIMIT)
            k = 1 + p.action_dim
        cb.setLow(k, p.wx[0])
        cb.setHigh(k, p.wx[1])
        cb.setLow(k + 1, p.wy[0])
        cb.setHigh(k + 1, p.wy[1])
        cspace.setBounds(cb)
        ss = oc.SimpleSetup(cspace)
        si = ss.getSpaceInformation()
        ss.setStatePropagator(p.propagate)
        ss.setStateValidityChecker(p.is_valid)
        si.setPropagationStepSize(CONTROL_PERIOD)
        lo, hi = p.spec.steps
        si.setMinMaxControlDuration(int(lo), int(hi))
        start = space.allocState()
        for i, v in enumerate(p.state_values(0)):
            lo, hi = self.state_bounds[i]
            start[i] = min(max(v, lo), hi)
        ss.setStartState(start)
        self.goal = _goal_class()(si, p)
        ss.setGoal(self.goal)
        self.space, self.cspace, self.ss, self.si, self.start = space, cspace, ss, si, start
        self.bounds, self.cbounds = b, cb

    def cell_sizes(self, planner: str) -> list[float]:
        """Projection cells for a planner: KPIECE1 wants small ones, EST (density) large ones."""
        p = self.problem
        f = EST_CELL_FACTOR if planner == "est" else 1.0
        cells = [f * p.cell_size, f * p.cell_size]
        if p.load_scale:
            cells.append(f ** 0.5 * GRIP_CELL * p.load_scale)
        return cells

    def configure_for(self, planner: str) -> None:
        """Set the shared projection's cells for `planner` (read by KPIECE1/EST while they solve)."""
        for i, c in enumerate(self.cell_sizes(planner)):
            self.projection.setCellSizes(i, c)

    def make_planner(self, name: str, **options):
        """An OMPL planner (RRT, KPIECE1, EST) or handplan's own SST, configured."""
        si, p = self.si, self.problem
        if name == "rrt":
            planner = oc.RRT(si)
            planner.setGoalBias(float(p.spec.goal_bias))
        elif name == "kpiece":
            planner = oc.KPIECE1(si)
        elif name == "est":
            planner = oc.EST(si)
        elif name == "sst":
            planner = SST(si, p, **options)
        else:
            raise InputError("planner", None, f"unknown planner {name!r}; expected one of rrt, kpiece, est, sst")
        return planner

    def close(self) -> None:
        """Drop the OMPL objects (before interpreter shutdown, so nothing is left to leak)."""
        for name in ("goal", "ss", "si", "start", "space", "cspace", "projection", "bounds", "cbounds"):
            if hasattr(self, name):
                delattr(self, name)
