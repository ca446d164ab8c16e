"""Sampling MPC (MPPI): works with any model, the GP, the sim and discrete action sets included.

Each step draws K action sequences of N steps around the last plan (shifted
by one step): Gaussian perturbations clipped to [-1.5, 1.5]^2 for continuous
actions, or, for the discrete set, sequences that keep the previous plan's
action or switch to a random one of the eight. The model rolls them all out
in one batched call per step (`StepPredictor.rollout_positions`); each is
scored like the CasADi MPC (distance to the next N reference points, held to
the plan's schedule like the MPC's, and moving on along it where the object
has stalled behind it, as the carrot's do: `reference.Pace`,
terminal weighted, effort and smoothness) plus the gate's P(fail) of its
first action (refused first actions cost infinity). Continuous actions take
the exponentially weighted mean (temperature `lam`); discrete actions the
best sequence.

Risk from the model's uncertainty (neither in the reference; off by default,
which is exactly the plain MPPI). `members: sample` rolls each sample
through one ensemble member, drawn per sample (each member taking an equal
share of the samples), `members: step` draws a member for every sample and
step, instead of stepping the members' mean: the weighted mean over the
samples is then an average over the model's hypotheses as well as over the
actions, and a sequence that only works under the mean model is not
trusted for it. `spread: W` adds W times the members' disagreement along
each sample, sum_t w_t trace Cov[p_{t+1} | state_t] (mm^2: the variance of
the one-step prediction from each state the sample visits, weighted as the
tracking terms), so of two sequences about as close to the reference the one
through states the members agree on wins. With the sim (deterministic,
no uncertainty declared) both change nothing: the actions are today's. With
`actions: discrete` the best single sequence is taken, and member draws
make its cost one member's: prefer `spread` there.

`clearance` (mm, `base.CLEARANCE` = 1 by default; 0 turns it off): a sample
whose rollout brings the object's profile (at the observed angle) within it
of an obstacle is set aside, only those predicted to touch once the object
is that near already, none when that would set aside every sample
(`ClearanceRule`, as the carrot's; `kept_clear` counts the steps it changed
the best sample): the plan's path may skim an obstacle, and the tracking
error of a perturbed hand takes it onto it.

`load` (a share of the hand's `max_load`, 0.95 by default; 0 turns it off):
once an actuator's observed load reaches it, no sample's first action closes
that actuator further (continuous samples are clipped there, discrete ones
that do are refused; `LoadGuard`), so MPPI backs off before the hand's own
overload stop, which the learned models, with little data near it, do not
predict.

A model without a fast feature step (the pymunk hand as `SimModel`) costs a
full simulator step per sample and horizon step, so there the default is
`SIM_SAMPLES` samples instead of 128; `workers: K` spreads its rollouts
over K local processes (`handplan.executor`), so K times the samples fit in
the same time where there are K free cores. `close()` ends the pool.
"""

from __future__ import annotations

import numpy as np

from handplan.control.base import CLEARANCE, LOAD_GUARD, ClearanceRule, Decision, KeepsRules, LoadGuard, checked_options
from handplan.control.predictor import StepPredictor
from handplan.control.reference import Pace, PacedController, Reference
from handplan.dynamics.uncertainty import model_kind
from handplan.errors import InputError
from handplan.executor import get_executor
from handplan.layout import ACTION_LIMIT, discrete_actions
from handplan.scenario import MAX_SEED

DEFAULTS = {"paced": True, "samples": 128, "sigma": 0.6, "lam": 0.05, "effort": 1e-3, "smooth": 1e-2,
            "terminal": 3.0, "risk": 5.0, "switch": 0.15, "actions": "continuous", "seed": 0, "workers": 1,
            "spread": 0.0, "members": "mean", "load": LOAD_GUARD, "clearance": CLEARANCE}
#: what steps each sample: the members' mean, a member drawn per sample, or one drawn per step
MEMBER_DRAWS = ("mean", "sample", "step")
#: default samples with a model that steps a simulator (StepPredictor.is_fast false)
SIM_SAMPLES = 8
#: the numbers' ranges: wide, but every step's sampling stays small and finite
RANGES = {"samples": (1, 10_000), "sigma": (0.0, 10.0), "lam": (1e-9, 1e6), "effort": (0.0, 1e6),
          "smooth": (0.0, 1e6), "terminal": (0.0, 1e6), "risk": (0.0, 1e6), "switch": (0.0, 1.0),
          "seed": (0, MAX_SEED), "workers": (1, 64), "spread": (0.0, 1e6), "load": (0.0, 1.0),
          "clearance": (0.0, 50.0)}


class MPPIController(PacedController, KeepsRules):
    name = "mppi"

    def __init__(self, model, reference: Reference, horizon: int = 10, gate=None, goal=None,
                 max_load: float | None = None, profile=None, obstacles=(), **options):
        self.opts = checked_options("MPPI", options, DEFAULTS, RANGES)
        if "samples" not in options and not StepPredictor.is_fast(model):
            self.opts["samples"] = SIM_SAMPLES
        if self.opts["actions"] not in ("continuous", "discrete"):
            raise InputError("controller.options", "actions",
                             f"expected continuous or discrete, got {self.opts['actions']!r}")
        self.discrete = self.opts["actions"] == "discrete"
        if self.opts["members"] not in MEMBER_DRAWS:
            raise InputError("controller.options", "members",
                             f"expected {', '.join(MEMBER_DRAWS)}, got {self.opts['members']!r}")
        workers = self.opts["workers"]
        if not isinstance(workers, int) or isinstance(workers, bool) or workers < 1:
            raise InputError("controller.options", "workers", f"expected a positive count, got {workers!r}")
        self._pool = None
        if workers > 1 and StepPredictor.pools(model):
            self._pool = get_executor("local", workers)
        self.predictor = StepPredictor(model, executor=self._pool)
        #: the hand's actions: d per step, the discrete set of d actuators (the RUM's eight on the T42)
        self.action_dim = self.predictor.action_dim
        self.actions = discrete_actions(self.predictor.layout.fingers)
        self.load_guard = LoadGuard(self.predictor.layout, max_load, self.opts["load"])
        self.clearance_rule = ClearanceRule(profile, obstacles, self.opts["clearance"])
        self.n_members = self.predictor.members()
        if self.opts["members"] != "mean" and self.predictor.has_std and self.n_members < 2:
            raise InputError("controller.options", "members", f"member draws need an NN ensemble; this is a "
                                                              f"{model_kind(model)} model (use spread alone)")
        # a deterministic model is its own only member: draws and spread leave today's MPPI
        self.draw = self.opts["members"] if self.n_members > 1 else "mean"
        self.uncertain = self.predictor.has_std and (self.opts["spread"] > 0 or self.draw != "mean")
        self.reference = reference
        self.N = int(horizon)
        self.gate = gate
        self.goal_centre = None if goal is None else np.asarray(goal.position, dtype=float)
        self.rng = np.random.default_rng(int(self.opts["seed"]))
        # the member draws have their own stream: the action samples stay those of the plain MPPI
        self.member_rng = np.random.default_rng([int(self.opts["seed"]), 1])
        self.reset(None)

    def close(self) -> None:
        """End the rollout pool, if any."""
        if self._pool is not None:
            self._pool.close()
            self._pool = None
            self.predictor.executor = None

    def reset(self, row, episode_start=None) -> None:
        self.pace = Pace(self.reference, self.opts["paced"])
        self.predictor.set_episode_start(episode_start if episode_start is not None else row)
        self.plan = np.zeros((self.N, self.action_dim), dtype=float) if not self.discrete else np.repeat(
            self.actions[:1], self.N, axis=0)
        self._plan_idx = np.zeros(self.N, dtype=int)
        self.u_prev = np.zeros(self.action_dim)
        self.reset_rules()

    def _refs(self, i: int) -> np.ndarray:
        return self.reference.window(i, self.N, beyond=self.goal_centre)

    def _samples(self) -> tuple[np.ndarray, np.ndarray | None]:
        K, N, o = int(self.opts["samples"]), self.N, self.opts
        if not self.discrete:
            base = np.vstack([self.plan[1:], self.plan[-1:]])
            seq = base[None] + self.rng.normal(0.0, o["sigma"], (K, N, self.action_dim))
            seq[0] = base  # the shifted previous plan is always a candidate
            return np.clip(seq, -ACTION_LIMIT, ACTION_LIMIT), None
        base = np.concatenate([self._plan_idx[1:], self._plan_idx[-1:]])
        idx = np.repeat(base[None], K, axis=0)
        switch = self.rng.random((K, N)) < o["switch"]
        switch[1:, 0] = True  # every sample but the first tries another first action...
        first = np.arange(K - 1) % len(self.actions)  # ...spread over all of them (the T42's eight)
        idx[1:, 0] = first
        rand = self.rng.integers(0, len(self.actions), (K, N))
        idx[:, 1:] = np.where(switch[:, 1:], rand[:, 1:], idx[:, 1:])
        # a switch holds: later steps follow the previous one unless they switch again
        for t in range(1, N):
            keep = ~switch[:, t]
            idx[keep, t] = idx[keep, t - 1]
        idx[0] = base
        return self.actions[idx], idx

    def _draws(self, K: int) -> np.ndarray | None:
        """(K, N) the member stepping each sample at each step (None: the members' mean)."""
        M, N = self.n_members, self.N
        if self.draw == "sample":
            per_sample = self.member_rng.permutation(np.arange(K) % M)  # every member an equal share
            return np.repeat(per_sample[:, None], N, axis=1)
        if self.draw == "step":
            return self.member_rng.integers(0, M, (K, N))
        return None

    def act(self, row, step: int) -> Decision:
        row = np.asarray(row, dtype=float)
        o = self.opts
        # the references follow the plan's schedule, never run ahead of it, and move on along it where
        # the object stalled behind it (`Pace`)
        i = self.pace.update(row[:2], step)
        refs = self._refs(i)
        seq, idx = self._samples()
        over = self.load_guard.over(row)
        closing = None
        if over is not None:
            closing = LoadGuard.closes(seq[:, 0], over)
            if not self.discrete:  # clipped: the sample opens or holds that actuator instead
                self.load_guard.guarded += int(closing[0])
                seq[:, 0] = np.where(over, np.minimum(seq[:, 0], 0.0), seq[:, 0])
                closing = None
        w = np.ones(self.N)
        w[-1] = o["terminal"]
        if self.uncertain:
            pos, var = self.predictor.rollout_spread(row, seq, self._draws(len(seq)))
        else:
            pos, var = self.predictor.rollout_positions(row, seq), None  # (K, N, 2)
        err = np.sum((pos - refs[None]) ** 2, axis=2)
        cost = err @ w
        if var is not None and o["spread"]:
            cost += o["spread"] * (var @ w)
        cost += o["effort"] * np.sum(seq ** 2, axis=(1, 2))
        du = np.diff(np.concatenate([np.repeat(self.u_prev[None, None], len(seq), axis=0), seq], axis=1), axis=1)
        cost += o["smooth"] * np.sum(du ** 2, axis=(1, 2))
        cost = np.where(np.isfinite(cost), cost, np.inf)
        cost = self.clearance_rule.apply(row, pos, cost)
        if closing is not None and not closing.all():
            self.load_guard.guarded += int(closing[int(np.argmin(cost))])
            cost = np.where(closing, np.inf, cost)
        pf_first = None
        if self.gate is not None:
            pf_first = np.asarray(self.gate.p_fail(np.repeat(row[None, :], len(seq), axis=0), seq[:, 0]),
                                  dtype=float)
            cost = cost + o["risk"] * pf_first
            cost = np.where(pf_first < self.gate.threshold, cost, np.inf)
        refused = 0 if pf_first is None else int(np.sum(~(pf_first < self.gate.threshold)))
        if not np.isfinite(cost).any():
            # every sample refused or diverged: the least risky first action that closes nothing guarded, held
            risk = np.zeros(len(seq)) if pf_first is None else pf_first
            if closing is not None and not closing.all():
                risk = np.where(closing, np.inf, risk)
            k = int(np.argmin(risk))
            action = seq[k, 0].copy()
            self.plan = np.repeat(action[None], self.N, axis=0)
        elif self.discrete:
            k = int(np.argmin(cost))
            self.plan, self._plan_idx = seq[k], idx[k]
            action = seq[k, 0].copy()
        else:
            c = cost - cost.min()
            wts = np.exp(-c / max(o["lam"], 1e-9))
            wts /= wts.sum()
            self.plan = np.clip(np.tensordot(wts, seq, axes=1), -ACTION_LIMIT, ACTION_LIMIT)
            action = self.plan[0].copy()
        self.u_prev = action
        pf = None
        if self.gate is not None:
            pf = float(self.gate.p_fail(row[None, :], action[None, :])[0])
        nxt, std = self.predictor.next_positions(row, action[None, :], with_std=True)
        return Decision(action, target=refs[0], predicted=nxt[0], predicted_std=None if std is None else std[0],
                        p_fail=pf, refused=refused)
