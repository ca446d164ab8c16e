"""Belief-space planning: plans that keep their bounds under the model's predictive distribution.

`planner: {robust: {collision: 0.05, goal: 0.9, drop: 0.1}}` (or `plan --robust`)
plans on the belief instead of the mean:

- **The belief** of a planner state is, for an NN ensemble, its particles:
  one state per member, each member stepping its own particle (per-member
  rollouts, the spread that compounds along a path, as the model's
  `rollout_dist` gives it); for a GP kind, the Gaussian of the features,
  its covariance propagated by exact moment matching through the GP (the
  reference group's uncertainty propagation) along the mean path. Its
  position is a Gaussian: the particles' mean and covariance, or the
  moments' position block, times the model's calibrated variance scale
  (fitted on real paths, stored in the model file; 1 when none was fitted).
  The planner's own state (the mean pose and loads) is what OMPL's
  distances and projections see.
- **Chance constraints on the position Gaussian**: a step is valid only when
  P(the object's profile, placed at a position drawn from the Gaussian,
  touches an obstacle) is at most `collision`; the goal is reached only when
  P(the position lies inside the goal region) is at least `goal`. Both are
  estimated with a fixed set of `samples` standard-normal draws, so a plan is
  reproducible, and a state far from every obstacle (4 standard deviations
  beyond the broad phase's boxes) skips them.
- **Feedback** (`feedback: L`): a plan is tracked in closed loop, and the
  tracker sees the object again; with `feedback` set, the belief collapses
  to its mean every L steps, so a state's spread is what the model can get
  wrong in L steps (the tracking error), not what it gets wrong over the
  whole plan open loop (the default, None: the plan's promise holds without
  feedback).
- **Drops**: the failure gate's per-step P(drop) (`FailureGate.step_drop`:
  its balanced P(fail) moved to the fail fraction before balancing and
  spread over its label window) accumulates into P(no drop over the plan) =
  prod(1 - p_t); with `drop` set, a step that takes the whole plan's P(drop)
  above it is invalid.

Why these choices: a per-state chance constraint keeps every state's test a
cheap, local one that OMPL's validity checker can make (a bound on the whole
path's collision probability would couple every state of a branch, and the
union over the highly correlated states of one path is far too
conservative); the Gaussian and the samples need no distance field of the
obstacles (concave objects, any polygon); and the drop probability, unlike
the position, is a per-step event, so it multiplies along the path.

With a deterministic model (the sim: no uncertainty declared) every
probability is 0 or 1 and the test is today's; with no `drop` bound the plan
is exactly today's plan.
"""

from __future__ import annotations

import math

import numpy as np

from handplan.dynamics.uncertainty import Capability, CapabilityError, model_kind, require
from handplan.planners.models import LearnedAdapter

#: a position standard deviation (mm) below this is treated as none (the sample test is skipped)
NEGLIGIBLE_STD = 1e-6
#: states farther than this many standard deviations beyond every obstacle's box need no samples
FAR_STDS = 4.0
#: the draws the probabilities are estimated with (fixed: the same plan for the same seed)
SAMPLE_SEED = 20201


class _Belief(LearnedAdapter):
    """A belief as the planner's model state: what OMPL sees (pose, loads, rows, the steering
    look-ahead) is its mean; `position_cov` its position covariance (mm^2), scaled by the model's
    calibration at the steps since the belief was last collapsed to its mean (`feedback`; with
    none, since the start: `rollout_dist`'s covariance of that step). Those steps are the last
    entry of the state."""

    kind = "belief"

    def __init__(self, model, feedback: int | None = None, max_load: float | None = None):
        super().__init__(model, max_load=max_load)
        self.k = self.size
        self.calibration = model.variance_calibration
        self.feedback = None if feedback is None else int(feedback)

    def mean(self, ms: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def _collapse(self, age: float) -> bool:
        """Whether the tracker has seen the object again (the belief restarts from its mean)."""
        return self.feedback is not None and age >= self.feedback

    def pose(self, ms) -> tuple[float, float, float]:
        return super().pose(self.mean(ms))

    def hidden(self, ms: np.ndarray) -> tuple[float, float]:
        return super().hidden(self.mean(ms))

    def lookahead(self, ms: np.ndarray, actions: np.ndarray, steps: int) -> tuple[np.ndarray, np.ndarray]:
        # the steering heuristic looks ahead from the mean (it only ranks candidate actions)
        return super().lookahead(self.mean(ms), actions, steps)

    def row(self, ms: np.ndarray, key: int | None = None) -> np.ndarray:
        return super().row(self.mean(ms), key)

    def rows(self, mstates: np.ndarray) -> np.ndarray:
        return super().rows(np.array([self.mean(ms) for ms in mstates]).reshape(len(mstates), self.k))


class BeliefAdapter(_Belief):
    """An NN ensemble's belief: the model state is the M members' particles, (M * k,) flat, then the
    steps since the last collapse."""

    def __init__(self, model, feedback: int | None = None, max_load: float | None = None):
        super().__init__(model, feedback, max_load)
        self.members = int(model.regressor.ensemble)
        self.size = self.members * self.k + 1

    def particles(self, ms: np.ndarray) -> np.ndarray:
        return ms[:-1].reshape(self.members, self.k)

    def mean(self, ms: np.ndarray) -> np.ndarray:
        return self.particles(ms).mean(axis=0)

    def initial(self, hand, episode_row, start_row) -> np.ndarray:
        return np.append(np.tile(super().initial(hand, episode_row, start_row), self.members), 0.0)

    def step(self, ms: np.ndarray, action: np.ndarray, key: int | None = None) -> tuple[np.ndarray, bool]:
        self.calls += self.members
        parts, age = self.particles(ms), ms[-1]
        if self._collapse(age):
            parts, age = np.repeat(parts.mean(axis=0)[None], self.members, axis=0), 0.0
        nxt = self.model.step_members(parts[:, None, :], action[None, :], self.ctx)[:, 0]
        # valid only while no member predicts an overload
        return np.append(nxt.reshape(-1), age + 1.0), self.within_load(nxt)

    def position_cov(self, ms: np.ndarray) -> np.ndarray:
        """(2, 2) covariance of the object position (mm^2): the particles' spread (population), scaled."""
        p = self.particles(ms)[:, [self.ix, self.iy]]
        dev = p - p.mean(axis=0)
        return self.calibration.factor(ms[-1]) * (dev.T @ dev) / self.members


class MomentBeliefAdapter(_Belief):
    """A GP kind's belief: the model state is the Gaussian of the features, its mean (k,) and
    covariance (k * k,) flat, then the steps since the last collapse. The mean steps as the model's
    mean does (the mean plan is today's); the covariance by exact moment matching through the GP
    (`LearnedModel.step_covariance`), as the GP kinds' rollouts propagate it."""

    def __init__(self, model, feedback: int | None = None, max_load: float | None = None):
        super().__init__(model, feedback, max_load)
        self.size = self.k + self.k * self.k + 1

    def mean(self, ms: np.ndarray) -> np.ndarray:
        return ms[:self.k]

    def covariance(self, ms: np.ndarray) -> np.ndarray:
        return ms[self.k:-1].reshape(self.k, self.k)

    def initial(self, hand, episode_row, start_row) -> np.ndarray:
        f = super().initial(hand, episode_row, start_row)
        return np.concatenate([f, np.zeros(self.k * self.k), [0.0]])  # the start is known

    def step(self, ms: np.ndarray, action: np.ndarray, key: int | None = None) -> tuple[np.ndarray, bool]:
        f, cov, age = self.mean(ms), self.covariance(ms), ms[-1]
        if self._collapse(age):
            cov, age = np.zeros_like(cov), 0.0
        nxt, ok = super().step(f, action)
        cov_next = self.model.step_covariance(f[None], action[None], cov[None], self.ctx)[0]
        return np.concatenate([nxt, cov_next.reshape(-1), [age + 1.0]]), ok

    def position_cov(self, ms: np.ndarray) -> np.ndarray:
        """(2, 2) covariance of the object position (mm^2), scaled."""
        xy = [self.ix, self.iy]
        return self.calibration.factor(ms[-1]) * self.covariance(ms)[np.ix_(xy, xy)]


#: the belief each way a model propagates its uncertainty
BELIEFS = {"members": BeliefAdapter, "moments": MomentBeliefAdapter}


def belief_adapter(model, feedback: int | None = None, max_load: float | None = None) -> _Belief:
    """The belief of `model`: an NN ensemble's members, or a GP kind's moments (`max_load`: the
    hand's, above which a predicted load is an invalid step)."""
    require(model, Capability.ROLLOUT_UNCERTAINTY, "belief-space planning needs a model that knows its "
                                                   "uncertainty: an NN ensemble (train with --ensemble 3) or a GP kind")
    kind = BELIEFS.get(model.regressor.propagation)
    if kind is None:
        raise CapabilityError("model", None, f"a {model_kind(model)} model propagates its uncertainty by "
                                             f"{model.regressor.propagation}: belief-space planning steps an "
                                             "NN ensemble's members or a GP's moments")
    return kind(model, feedback, max_load)


class BeliefRisk:
    """P(collision) and P(goal) of a position Gaussian, from fixed standard-normal draws."""

    def __init__(self, spec, checker, goal):
        self.checker = checker
        self.goal = goal
        self.z = np.random.default_rng(SAMPLE_SEED).standard_normal((int(spec.samples), 2))

    @staticmethod
    def _spread(cov) -> tuple[float, np.ndarray | None]:
        """(the largest standard deviation, a square root of `cov`); (0, None) for no or a non-finite one."""
        if cov is None or not np.all(np.isfinite(cov)):
            return 0.0, None
        w, v = np.linalg.eigh(0.5 * (cov + cov.T))
        w = np.clip(w, 0.0, None)
        return float(math.sqrt(w[-1])), v * np.sqrt(w)

    def max_std(self, cov) -> float:
        return self._spread(cov)[0]

    def _points(self, x: float, y: float, root: np.ndarray) -> np.ndarray:
        """The draws placed on the Gaussian of mean (x, y) and covariance root root^T."""
        return np.array([x, y]) + self.z @ root.T

    def collision(self, x: float, y: float, a: float, cov) -> float:
        """P(the profile at a position drawn from N((x, y), cov), angle a, touches an obstacle)."""
        chk = self.checker
        if chk.empty:
            return 0.0
        sd, root = self._spread(cov)
        if sd <= NEGLIGIBLE_STD:
            return float(chk.collides(x, y, a))
        if not chk.near(x, y, FAR_STDS * sd):
            return 0.0
        pts = self._points(x, y, root)
        return float(np.mean(chk.collides_at(pts[:, 0], pts[:, 1], a)))

    def goal_probability(self, x: float, y: float, a: float | None, cov) -> float:
        """P(a position drawn from N((x, y), cov), angle a, satisfies the goal)."""
        sd, root = self._spread(cov)
        if sd <= NEGLIGIBLE_STD:
            return float(self.goal.satisfied(x, y, a))
        return float(np.mean([self.goal.satisfied(px, py, a) for px, py in self._points(x, y, root)]))
