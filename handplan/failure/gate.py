"""The action gate: planners and controllers ask it before risky actions.

    gate = FailureGate.load("models/cyl35_gate.npz")          # or FailureGate(classifier, 0.3)
    gate.p_fail(states, actions)      # (B,) P(fail), states (B, 13) RUM rows, actions (B, 2)
    gate.allows(state, action)        # one query -> bool (also gate(state, action))
    gate.allowed(states, actions)     # (B,) bool

An action is allowed when P(fail) < threshold, so raising the threshold
never allows fewer actions; threshold 1 allows everything but NaN states,
0 allows nothing.

Plugging in:

- planners: `gate.valid_transition(state, action)` as a state/transition
  validity check, `gate.sample(state, sampler, rng)` for control sampling
  (draws candidates until one is allowed);
- controllers: `gate.filter(state, candidates)` keeps the allowed candidate
  actions, `gate.penalty(states, actions, weight)` adds weight·P(fail) (and
  +inf where refused when `hard=True`) to candidate costs.

Queries run on the classifier's numpy form (`handplan.failure.compiled`),
well under 0.1 ms per state-action in batches of 8 for the default choices.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Callable, Mapping

import numpy as np

from handplan.errors import InputError
from handplan.failure.classifier import FailureClassifier
from handplan.scenario import load_scenario

__all__ = ["FailureGate"]


class FailureGate:
    """Refuses actions whose P(fail) reaches `threshold` (default the one
    stored with the classifier, 0.5 unless chosen at training)."""

    def __init__(self, classifier: FailureClassifier, threshold: float | None = None):
        if not isinstance(classifier, FailureClassifier):
            raise TypeError(f"expected a FailureClassifier, got {type(classifier).__name__}")
        self.classifier = classifier
        t = classifier.threshold if threshold is None else threshold
        try:
            t = float(t)
        except (TypeError, ValueError):
            raise InputError("threshold", None, f"expected a probability in [0, 1], got {threshold!r}") from None
        if not 0.0 <= t <= 1.0:
            raise InputError("threshold", None, f"expected a probability in [0, 1], got {t}")
        self.threshold = t

    def __repr__(self) -> str:
        obj = f" for {self.classifier.object}" if self.classifier.object else ""
        return f"FailureGate({self.classifier.name}{obj}, threshold={self.threshold:g})"

    @property
    def features(self) -> list[str]:
        return self.classifier.features

    # ------------------------------------------------------------------ queries

    def p_fail(self, states, actions) -> np.ndarray:
        """(B,) P(fail) of applying actions (B, 2) in RUM-layout states (B, 13+);
        one state or one action is broadcast against the other's batch."""
        return self.classifier.p_fail(states, actions)

    def step_drop(self, p_fail) -> np.ndarray:
        """Per-step P(drop) from P(fail) (`FailureClassifier.step_drop`): what multiplies along a plan."""
        return self.classifier.step_drop(p_fail)

    @property
    def per_step(self) -> bool:
        return self.classifier.per_step

    def allowed(self, states, actions) -> np.ndarray:
        """(B,) bool: P(fail) < threshold."""
        return self.p_fail(states, actions) < self.threshold

    def allows(self, state, action) -> bool:
        return bool(self.allowed(state, action)[0])

    __call__ = allows

    def valid_transition(self, state, action) -> bool:
        """Planner validity check: applying `action` in `state` is allowed."""
        return self.allows(state, action)

    def filter(self, state, candidates) -> np.ndarray:
        """The allowed rows of candidate actions (K, 2) for one state (possibly none)."""
        c = np.asarray(candidates, dtype=float).reshape(-1, 2)
        return c[self.allowed(state, c)]

    def penalty(self, states, actions, weight: float = 1.0, hard: bool = False) -> np.ndarray:
        """(B,) cost to add to candidates: weight·P(fail), +inf where refused if `hard`."""
        p = self.p_fail(states, actions)
        cost = weight * p
        if hard:
            cost = np.where(p < self.threshold, cost, np.inf)
        return cost

    def sample(self, state, sampler: Callable[[np.random.Generator], Any], rng: np.random.Generator,
               tries: int = 20, batch: int = 8):
        """An allowed action drawn from `sampler(rng) -> (2,)`, or None when
        `tries` draws (queried `batch` at a time) were all refused."""
        left = tries
        while left > 0:
            k = min(batch, left)
            c = np.array([sampler(rng) for _ in range(k)], dtype=float).reshape(k, 2)
            ok = np.flatnonzero(self.allowed(state, c))
            if len(ok):
                return c[ok[0]]
            left -= k
        return None

    def with_threshold(self, threshold: float) -> "FailureGate":
        return FailureGate(self.classifier, threshold)

    # ------------------------------------------------------------------ loading

    @classmethod
    def load(cls, path, threshold: float | None = None) -> "FailureGate":
        """A gate from a classifier file (`handplan classify --out`)."""
        return cls(FailureClassifier.load(path), threshold)

    @classmethod
    def resolve(cls, gate=None, scenario=None, threshold: float | None = None):
        """The one way a run gets its gate: `gate` (a gate object, a classifier file, or a scenario's
        `GateSpec`), else the gate `scenario` asks for (`from_scenario`), else None; `threshold`, when
        given, replaces the stored one."""
        if gate is None:
            found = cls.from_scenario(scenario) if scenario is not None else None
        elif hasattr(gate, "p_fail"):
            found = gate
        elif isinstance(gate, (str, Path)):
            found = cls.load(gate)
        else:
            found = cls.from_scenario({"gate": gate})
        if found is None or threshold is None:
            return found
        if not hasattr(found, "with_threshold"):
            raise InputError("threshold", None, f"the gate {type(found).__name__} takes no threshold")
        return found.with_threshold(threshold)

    @classmethod
    def from_scenario(cls, scenario, base_dir=None) -> "FailureGate | None":
        """The gate a scenario asks for, or None when it has none.

        `scenario` is a scenario YAML path (read with
        `handplan.scenario.load_scenario`), a `Scenario` (its `gate` has `file`
        and `threshold`), or a plain mapping holding a `gate` entry: a
        classifier file path or `{file: PATH, threshold: P}`. Relative paths
        in a mapping are resolved against `base_dir`.
        """
        source = "scenario"
        if isinstance(scenario, (str, Path)):
            source = str(scenario)
            scenario = load_scenario(Path(scenario))
        if isinstance(scenario, Mapping):
            entry = scenario.get("gate")
            source = str(scenario.get("source") or source)
        else:
            entry = getattr(scenario, "gate", None)
            source = str(getattr(scenario, "source", None) or source)
        if entry is None:
            return None
        threshold = None
        if isinstance(entry, (str, Path)):
            file = entry
        elif isinstance(entry, Mapping):
            unknown = sorted(set(entry) - {"file", "threshold"})
            if unknown:
                raise InputError(source, f"gate.{unknown[0]}", "unknown key; expected file and threshold")
            if "file" not in entry:
                raise InputError(source, "gate.file", "missing: the classifier file (handplan classify --out)")
            file, threshold = entry["file"], entry.get("threshold")
        elif hasattr(entry, "file"):
            file, threshold = entry.file, getattr(entry, "threshold", None)
        else:
            raise InputError(source, "gate", f"expected a classifier file path or a mapping, got {type(entry).__name__}")
        if threshold is not None and (isinstance(threshold, bool) or not isinstance(threshold, (int, float))):
            raise InputError(source, "gate.threshold", f"expected a probability in [0, 1], got {threshold!r}")
        if not isinstance(file, (str, Path)):
            raise InputError(source, "gate.file", f"expected a classifier file path, got {file!r}")
        file = Path(file)
        if not file.is_absolute() and base_dir is not None:
            file = Path(base_dir) / file
        if not file.exists():
            raise InputError(source, "gate.file", f"classifier file {file} not found")
        return cls.load(file, threshold)
