"""The plan: what `handplan plan` writes and `handplan track` reads.

A plan file is JSON::

    {"format": "handplan-plan", "version": 1,
     "scenario": "cyl35_slot_left", "scenario_file": "scenarios/cyl35_slot_left.yaml",
     "object": "cyl35", "hand": "blue", "model": "sim", "model_kind": "sim",
     "planner": "rrt", "controls": "discrete", "seed": 0, "time_budget": 10.0,
     "status": "exact" | "approximate" | "interrupted",
     "exact": true, "solve_time": 1.23,
     "goal": {"position": [x, y], "tolerance": t, ...},
     "states":  [[13 RUM columns], ...],   # N + 1 rows, the start first; null where the model
                                           # does not predict a column (learned models)
     "actions": [[g1, g2], ...],           # N, one per 0.1 s step
     "durations": [0.1, ...],              # N, seconds per step
     "segments": [{"first": i, "steps": k, "mode": "action" | "goal" | "explore"}, ...],
     "predicted_goal_error_mm": e, "predicted_goal_angle_error": a | null,
     "p_fail": [p, ...] | null,            # N, the gate's failure probability of each step
     "p_fail_total": P | null,             # 1 - prod(1 - p)
     "p_drop": [p, ...] | null,            # N, the gate's per-step P(drop) (FailureGate.step_drop)
     "p_drop_total": P | null,             # 1 - prod(1 - p_drop): P(a drop along the plan)
     "path_length_mm": L,
     "stats": {...},                       # tree size, propagations, timings
     "restored": [i, ...]}                 # sim plans: steps propagated from a restored state

`states[i]` is the model's prediction after `actions[:i]`; track replays
`actions` and follows the (x, y) of `states`. A plan fresh from the planner
also carries its search tree (`Plan.tree`, for the viewer); plan files do not.
"""

from __future__ import annotations

import json
import math
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from handplan.outputs import atomic_write
from handplan.errors import InputError, short_repr
from handplan.argtypes import MAX_SEED
from handplan.files import read_text
from handplan.jsonable import json_default
from handplan.layout import CONTROL_PERIOD, MAX_FINGERS, hand_layout

PLAN_FORMAT = "handplan-plan"
PLAN_VERSION = 1
#: the largest plan file read (a plan of thousands of steps is a few MB of JSON)
MAX_PLAN_BYTES = 64 << 20


@dataclass
class PlanTree:
    """The planner's tree: every step it propagated (kept in memory only, never in plan files)."""

    positions: np.ndarray  # (n, 2) object centre after the step, mm; row 0 is the start
    parent: np.ndarray  # (n,) int, the step it continued from; -1 for the start
    valid: np.ndarray  # (n,) bool, whether the step was valid (in the workspace, clear, allowed by the gate)

    def __len__(self) -> int:
        return int(len(self.parent))


@dataclass
class Plan:
    scenario: str
    object: str
    hand: str | dict
    model: str
    planner: str
    states: np.ndarray  # (N + 1, 13) RUM rows, NaN where not modelled (a hand of d fingers: its layout's rows)
    actions: np.ndarray  # (N, 2), one per 0.1 s step (a hand of d fingers: (N, d))
    durations: np.ndarray  # (N,) seconds
    exact: bool
    solve_time: float
    predicted_goal_error_mm: float
    path_length_mm: float
    p_fail: np.ndarray | None = None  # (N,) or None without a gate
    #: (N,) the gate's per-step P(drop) (`FailureGate.step_drop`), None without a gate calibrated for it
    p_drop: np.ndarray | None = None
    status: str = "exact"
    scenario_file: str | None = None
    model_kind: str | None = None
    controls: str = "discrete"
    seed: int = 0
    time_budget: float | None = None
    goal: dict = field(default_factory=dict)
    segments: list = field(default_factory=list)
    predicted_goal_angle_error: float | None = None
    stats: dict = field(default_factory=dict)
    #: steps the planner propagated from a restored simulator state (a sim plan; see verify_plan)
    restored: list = field(default_factory=list)
    tree: PlanTree | None = field(default=None, repr=False, compare=False)

    # ---- derived

    @property
    def steps(self) -> int:
        return int(len(self.actions))

    @property
    def fingers(self) -> int:
        """The hand's finger count: its actions' size."""
        return int(self.actions.shape[1])

    @property
    def positions(self) -> np.ndarray:
        """(N + 1, 2) object centre along the plan, mm."""
        return self.states[:, :2]

    @property
    def duration(self) -> float:
        return float(np.sum(self.durations))

    @property
    def p_fail_total(self) -> float | None:
        if self.p_fail is None:
            return None
        return float(1.0 - np.prod(1.0 - np.clip(self.p_fail, 0.0, 1.0)))

    @property
    def p_drop_total(self) -> float | None:
        """P(the object drops somewhere along the plan): 1 - prod(1 - p_drop) over its steps."""
        if self.p_drop is None:
            return None
        return float(1.0 - np.prod(1.0 - np.clip(self.p_drop, 0.0, 1.0)))

    def summary(self) -> dict:
        return {
            "scenario": self.scenario, "planner": self.planner, "model": self.model, "status": self.status,
            "exact": self.exact, "solve_time": round(self.solve_time, 4), "steps": self.steps,
            "duration_s": round(self.duration, 3), "path_length_mm": round(self.path_length_mm, 3),
            "predicted_goal_error_mm": round(self.predicted_goal_error_mm, 4),
            "predicted_goal_angle_error": self.predicted_goal_angle_error,
            "p_fail_total": None if self.p_fail is None else round(self.p_fail_total, 6),
            "p_fail_max": None if self.p_fail is None or not len(self.p_fail) else float(np.max(self.p_fail)),
            "p_fail_mean": None if self.p_fail is None or not len(self.p_fail) else float(np.mean(self.p_fail)),
            "p_drop_total": None if self.p_drop is None else round(self.p_drop_total, 6),
        }

    # ---- files

    def to_dict(self) -> dict:
        return {
            "format": PLAN_FORMAT, "version": PLAN_VERSION,
            "scenario": self.scenario, "scenario_file": self.scenario_file, "object": self.object,
            "hand": self.hand, **({"fingers": self.fingers} if self.fingers != 2 else {}), "model": self.model, "model_kind": self.model_kind, "planner": self.planner,
            "controls": self.controls, "seed": self.seed, "time_budget": self.time_budget,
            "status": self.status, "exact": bool(self.exact), "solve_time": float(self.solve_time),
            "goal": self.goal,
            "states": _nan_to_none(self.states), "actions": _nan_to_none(self.actions),
            "durations": [float(d) for d in self.durations], "segments": self.segments,
            "predicted_goal_error_mm": float(self.predicted_goal_error_mm),
            "predicted_goal_angle_error": self.predicted_goal_angle_error,
            "p_fail": None if self.p_fail is None else [float(p) for p in self.p_fail],
            "p_fail_total": self.p_fail_total,
            "p_drop": None if self.p_drop is None else [float(p) for p in self.p_drop],
            "p_drop_total": self.p_drop_total,
            "path_length_mm": float(self.path_length_mm),
            "stats": self.stats,
            "restored": [int(i) for i in self.restored],
        }

    def save(self, path) -> None:
        path = Path(path)
        if path.parent and not path.parent.exists():
            try:
                path.parent.mkdir(parents=True, exist_ok=True)
            except OSError as exc:
                raise InputError(str(path), None, f"cannot create folder {path.parent}: {exc.strerror}") from None
        text = json.dumps(self.to_dict(), indent=1, default=json_default, allow_nan=False)
        atomic_write(path, lambda f: f.write(text.encode("utf-8")))

    @classmethod
    def from_dict(cls, d: dict, source: str = "<plan>") -> "Plan":
        def need(key, kind=None):
            if key not in d:
                raise InputError(source, key, "missing")
            v = d[key]
            if kind is not None and not isinstance(v, kind):
                raise InputError(source, key, f"expected {kind.__name__ if isinstance(kind, type) else 'a value'}, "
                                              f"got {type(v).__name__}")
            return v

        fingers = d.get("fingers", 2)
        if isinstance(fingers, bool) or not isinstance(fingers, int) or not 2 <= fingers <= MAX_FINGERS:
            raise InputError(source, "fingers", f"expected a finger count in [2, {MAX_FINGERS}], got {fingers!r}")
        layout = hand_layout(fingers)
        states = _array(need("states", list), source, "states", layout.state_dim, allow_nan=True)
        actions = _array(need("actions", list), source, "actions", layout.action_dim)
        if len(states) != len(actions) + 1:
            raise InputError(source, "states", f"expected one more state than actions ({len(actions) + 1}), "
                                               f"got {len(states)}")
        n = len(actions)
        durations = d.get("durations")
        durations = np.full(n, CONTROL_PERIOD) if durations is None else \
            _vector(durations, n, source, "durations", "positive seconds", above=0.0)
        pf, pd = d.get("p_fail"), d.get("p_drop")
        if pf is not None:
            pf = _vector(pf, n, source, "p_fail", "probabilities in 0..1", lo=0.0, hi=1.0)
        if pd is not None:
            pd = _vector(pd, n, source, "p_drop", "probabilities in 0..1", lo=0.0, hi=1.0)
        return cls(
            scenario=str(need("scenario")), object=str(need("object")), hand=d.get("hand", "blue"),
            model=str(need("model")), planner=str(need("planner")), states=states, actions=actions,
            durations=durations, exact=need("exact", bool), solve_time=_number(d, "solve_time", source, 0.0, lo=0.0),
            predicted_goal_error_mm=_number(d, "predicted_goal_error_mm", source, math.nan, lo=0.0),
            path_length_mm=_number(d, "path_length_mm", source, math.nan, lo=0.0), p_fail=pf, p_drop=pd,
            status=str(d.get("status", "exact" if d.get("exact") else "approximate")),
            scenario_file=d.get("scenario_file"), model_kind=d.get("model_kind"),
            controls=str(d.get("controls", "discrete")), seed=_seed(d.get("seed", 0), source),
            time_budget=_number(d, "time_budget", source, None, lo=0.0), goal=_goal(d.get("goal"), source),
            segments=_segments(d.get("segments"), n, source),
            predicted_goal_angle_error=_number(d, "predicted_goal_angle_error", source, None, lo=0.0),
            stats=_mapping(d.get("stats"), source, "stats"), restored=_steps(d.get("restored"), n, source),
        )


def load_plan(path) -> Plan:
    """Read a plan file; one-line InputErrors for anything that is not a version-1 handplan plan."""
    p = Path(path)
    src = str(path)
    if not p.is_file():
        raise InputError(src, None, "plan file not found")
    try:
        d = json.loads(read_text(p, max_bytes=MAX_PLAN_BYTES, what="plan file"))
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(src, None, f"cannot read the plan: {exc}") from None
    except json.JSONDecodeError as exc:
        raise InputError(src, None, f"not a JSON file (line {exc.lineno}: {exc.msg})") from None
    except RecursionError:
        raise InputError(src, None, "not a handplan plan (JSON nested too deeply)") from None
    except ValueError:  # the only other failure: an integer of more digits than Python converts
        raise InputError(src, None, f"not a handplan plan (an integer of more than {sys.get_int_max_str_digits()} "
                                    "digits)") from None
    if not isinstance(d, dict) or d.get("format") != PLAN_FORMAT:
        got = d.get("format") if isinstance(d, dict) else type(d).__name__
        raise InputError(src, "format", f"not a handplan plan: expected format {PLAN_FORMAT!r}, got {got!r}")
    if d.get("version") != PLAN_VERSION:
        raise InputError(src, "version", f"this handplan reads plan version {PLAN_VERSION}, the file has "
                                         f"{d.get('version')!r}")
    return Plan.from_dict(d, src)


def _steps(value, n: int, source: str) -> list[int]:
    if value is None:
        return []
    if not isinstance(value, list) or not all(isinstance(i, int) and 0 <= i < max(n, 1) for i in value):
        raise InputError(source, "restored", f"expected a list of step indices in [0, {n})")
    return list(value)


def _is_number(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _number(d: dict, key: str, source: str, default, *, lo: float | None = None):
    """A finite number (at least `lo`) of the plan, `default` when absent or null."""
    value = d.get(key)
    if value is None:
        return default
    if not _is_number(value) or not math.isfinite(value) or (lo is not None and value < lo):
        bound = "" if lo is None else f" >= {lo:g}"
        raise InputError(source, key, f"expected a finite number{bound} or null, got {short_repr(value)}")
    return float(value)


def _seed(value, source: str) -> int:
    if not isinstance(value, int) or isinstance(value, bool) or not 0 <= value <= MAX_SEED:
        raise InputError(source, "seed", f"expected a seed, a whole number 0..{MAX_SEED}, got {short_repr(value)}")
    return value


def _mapping(value, source: str, key: str) -> dict:
    if value is None:
        return {}
    if not isinstance(value, dict):
        raise InputError(source, key, f"expected a mapping or null, got {type(value).__name__}")
    return dict(value)


def _vector(value, n: int, source: str, key: str, what: str, *, lo=None, hi=None, above=None) -> np.ndarray:
    """`n` finite numbers in the given range, as a float array."""
    ok = isinstance(value, list) and len(value) == n and all(_is_number(v) for v in value)
    a = np.array(value, dtype=float) if ok else np.empty(0)
    ok = ok and bool(np.all(np.isfinite(a))) and (lo is None or bool(np.all(a >= lo))) \
        and (hi is None or bool(np.all(a <= hi))) and (above is None or bool(np.all(a > above)))
    if not ok:
        got = f"a list of {len(value)}" if isinstance(value, list) else type(value).__name__
        raise InputError(source, key, f"expected {n} {what} (one per action), got {got}")
    return a


def _goal(value, source: str) -> dict:
    goal = _mapping(value, source, "goal")
    position = goal.get("position")
    if position is not None and not (isinstance(position, list) and len(position) == 2
                                     and all(_is_number(v) and math.isfinite(v) for v in position)):
        raise InputError(source, "goal.position", f"expected [x, y] in mm, got {short_repr(position)}")
    for key in ("tolerance", "angle", "angle_tolerance"):
        if goal.get(key) is not None:
            _number(goal, key, f"{source}: goal", None)
    return goal


def _segments(value, n: int, source: str) -> list[dict]:
    if value is None:
        return []
    if not isinstance(value, list):
        raise InputError(source, "segments", f"expected a list, got {type(value).__name__}")
    for i, seg in enumerate(value):
        ok = isinstance(seg, dict) and all(isinstance(seg.get(k), int) and not isinstance(seg.get(k), bool)
                                           for k in ("first", "steps"))
        if not ok or not (0 <= seg["first"] and 0 <= seg["steps"] and seg["first"] + seg["steps"] <= n) \
                or not isinstance(seg.get("mode", ""), str):
            raise InputError(source, f"segments[{i}]", f"expected {{\"first\": i, \"steps\": k, \"mode\": ...}} "
                                                      f"within the {n} steps, got {short_repr(seg)}")
    return list(value)


def _nan_to_none(a: np.ndarray) -> list:
    return [[None if not math.isfinite(v) else float(v) for v in row] for row in np.asarray(a, dtype=float)]


def _array(rows, source, key, width, allow_nan=False) -> np.ndarray:
    try:
        a = np.array([[np.nan if v is None else float(v) for v in r] for r in rows], dtype=float)
    except (TypeError, ValueError):
        raise InputError(source, key, f"expected a list of rows of {width} numbers") from None
    if len(rows) == 0:
        a = np.empty((0, width))
    if a.ndim != 2 or a.shape[1] != width:
        raise InputError(source, key, f"expected rows of {width} numbers, got shape {a.shape}")
    if np.any(np.isinf(a)) or (not allow_nan and np.any(np.isnan(a))):
        raise InputError(source, key, "expected finite numbers" + (" or null" if allow_nan else ""))
    return a
