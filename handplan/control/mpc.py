"""Model predictive control with CasADi: continuous actions through a differentiable model.

Each step minimises, over the next N actions u_k in [-1.5, 1.5]^2,

    sum_k  w_k ||p_k - r_k||^2  +  effort ||u_k||^2  +  smooth ||u_k - u_{k-1}||^2  +  risk * sigma(s(f_k, u_k))

with f_{k+1} = step(f_k, u_k, context) the model's features, p_k their object
position and r_k the next N points of the reference from where the object
has got to, held to the plan's schedule (`paced`, the default: never from a
point further than the step count; the goal centre past the path's end; the
terminal point weighted `terminal` times). Each step runs `iterations`
Gauss-Newton SQP iterations (real-time iteration, warm-started from the last
solution shifted by one step), each a box-constrained QP solved by CasADi's
`qrqp`, on the horizon's rollout and its Jacobian with respect to all N
actions. With ReLU layers the step is piecewise linear, so the Gauss-Newton
Hessian is the exact one of the tracking terms.

The rollout and its Jacobian come from one of two forms of the same step
(option `jacobian`): "numpy", the model's `step_jacobian` (a ReLU net's
Jacobian is its weight matrices masked by the active units, chained along
the horizon: dp_t/du_s = A_{t-1} ... A_{s+1} B_s), or "casadi", one CasADi
function of the model's `to_casadi("MX")` graph rolling the horizon out and
differentiating it. "auto" (the default) takes numpy where the model
declares it (`Capability.JACOBIAN`, an NN): the same solution in a fraction
of the time (benchmarks/bench_mpc.py).

`spread` (0 by default: no term, today's MPC) penalises the ensemble's
predicted spread along the horizon: every member rolls the same actions out
under its own dynamics (the member rollouts of the model's `rollout_dist`),
and the cost adds

    spread * sum_k  w_k  trace Cov_m[p_k^m]

the members' position variance (mm^2, population) at each step, weighted as
the tracking terms. It is a least-squares term (each member's deviation from
the members' mean), so Gauss-Newton takes it as it takes the tracking: with
`spread` 1 the two together are the expected tracking cost over the members
(the bias of the mean path plus the members' variance about it). A model
without uncertainty (a single net) adds nothing; the term needs members
(an NN ensemble) and the numpy Jacobian.

The failure gate's classifiers are not differentiable, so the risk term uses
a surrogate: a logistic model of the gate's P(fail) in (features, action),
fitted when the controller is reset on states along the reference. The gate
itself has the last word: an action it refuses, or a failed QP, falls back to
the (gated) carrot step, and both are counted.
"""

from __future__ import annotations

import numpy as np

from handplan.control.base import Decision, checked_options
from handplan.control.carrot import CarrotController
from handplan.control.predictor import StepPredictor
from handplan.control.reference import Progress, Reference
from handplan.dynamics.nn import one_blas_thread
from handplan.dynamics.uncertainty import Capability, model_kind
from handplan.errors import InputError
from handplan.layout import ACTION_LIMIT

DEFAULTS = {"paced": True, "effort": 1e-3, "smooth": 1e-2, "terminal": 3.0, "risk": 5.0, "iterations": 1,
            "damping": 1e-4, "spread": 0.0, "jacobian": "auto"}
#: the numbers' ranges: wide, but every solve stays small and finite
RANGES = {"effort": (0.0, 1e6), "smooth": (0.0, 1e6), "terminal": (0.0, 1e6), "risk": (0.0, 1e6),
          "iterations": (1, 100), "damping": (0.0, 1e6), "spread": (0.0, 1e6)}
#: the forms of the step the horizon's Jacobian can come from
JACOBIANS = ("auto", "numpy", "casadi")


class MPCController:
    name = "mpc"

    def __init__(self, model, reference: Reference, horizon: int = 10, gate=None, goal=None, lookahead: int = 10,
                 **options):
        self.opts = checked_options("MPC", options, DEFAULTS, RANGES)
        self.model = model
        self.reference = reference
        self.N = int(horizon)
        self.gate = gate
        self.goal_centre = None if goal is None else np.asarray(goal.position, dtype=float)
        self.predictor = StepPredictor(model)
        self.fallback = CarrotController(self.predictor, reference, lookahead=lookahead, gate=gate, goal=goal,
                                         paced=bool(self.opts["paced"]))
        if Capability.CASADI not in model.capabilities:
            raise InputError("controller", "mpc", f"the CasADi MPC needs a differentiable model (an NN); "
                                                  f"this is a {model_kind(model)} model: "
                                                  "use --controller mppi or carrot")
        self.numpy = self._numpy_jacobian(model, self.opts["jacobian"])
        self.members = self._spread_members(model, self.opts["spread"], self.numpy)
        feats = list(model.features)
        self.k, self.c = len(feats), len(getattr(model, "context", []) or [])
        self.ix, self.iy = feats.index("x"), feats.index("y")
        self.fidx = np.array([self.predictor._index[f] for f in feats])
        #: actions per step: the hand's actuators (2 on the T42)
        self.m = self.predictor.action_dim
        self._risk_w = None  # surrogate (weights, bias, mean, std) once fitted
        self._build()
        self.progress = Progress(reference)
        self.u_guess = np.zeros((self.N, self.m))
        self.solves = self.failures = 0

    @staticmethod
    def _numpy_jacobian(model, choice) -> bool:
        """Whether the horizon's Jacobian comes from the model's numpy `step_jacobian` (else CasADi)."""
        if choice not in JACOBIANS:
            raise InputError("controller.options", "jacobian", f"expected one of {', '.join(JACOBIANS)}, got {choice!r}")
        has = Capability.JACOBIAN in model.capabilities
        if choice == "numpy" and not has:
            raise InputError("controller.options", "jacobian", f"a {model_kind(model)} model has no numpy Jacobian "
                                                               "of its step: use jacobian: casadi (or auto)")
        return has if choice == "auto" else choice == "numpy"

    @staticmethod
    def _spread_members(model, weight: float, numpy: bool) -> int:
        """The ensemble members the spread term rolls out (0: no term)."""
        caps = model.capabilities
        if not weight or Capability.STEP_UNCERTAINTY not in caps:
            return 0  # nothing asked, or a model sure of everything (a single net): no term
        if Capability.ROLLOUT_UNCERTAINTY not in caps or model.regressor.propagation != "members" or not numpy:
            raise InputError("controller.options", "spread", f"the MPC's spread term rolls out an NN ensemble's "
                                                             f"members through their numpy Jacobians; this is a "
                                                             f"{model_kind(model)} model"
                                                             + ("" if numpy else " with jacobian: casadi"))
        return int(model.regressor.ensemble)

    # ---- the horizon's rollout and Jacobian, and the QP, built once

    def _build(self) -> None:
        import casadi as ca

        N, k, c, m = self.N, self.k, self.c, self.m
        n = m * N
        self.qp = ca.conic("mpc_qp", "qrqp", {"h": ca.Sparsity.dense(n, n)},
                           {"print_iter": False, "print_header": False, "print_info": False, "error_on_fail": False})
        # the smoothness residuals u_k - u_{k-1} as a matrix on vec(U) (u_{-1} enters as a constant)
        D = np.eye(n)
        D[m:, :-m] -= np.eye(n - m)
        self._D = D
        self.rollout_fn = None
        if self.numpy:
            return
        step = self.predictor.casadi_step("MX")  # the model's step plus the online correction theta (zero without)
        theta = ca.MX.sym("theta", step.size1_in(step.n_in() - 1))
        U = ca.MX.sym("U", m, N)
        f0 = ca.MX.sym("f0", k)
        ctx = ca.MX.sym("ctx", c) if c else None
        f, traj = f0, []
        for t in range(N):
            f = step(f, U[:, t], ctx, theta) if c else step(f, U[:, t], theta)
            traj.append(f)
        T = ca.horzcat(*traj)  # (k, N): the features after each step
        ins = [f0, U] + ([ctx] if c else []) + [theta]
        self.rollout_fn = ca.Function("horizon", ins, [T, ca.jacobian(ca.vec(T), ca.vec(U))])

    def horizon(self, f0: np.ndarray, U: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The features after each of the N steps of actions U (N, 2) from f0, (k, N), and their
        Jacobian (k N, 2 N): rows vec of those (feature-major per step), columns vec(U) (u_0x,
        u_0y, u_1x, ...)."""
        N, k, m = self.N, self.k, self.m
        if not self.numpy:
            args = [f0, U.T] + ([self.ctx.ravel()] if self.c else []) + [self.predictor.casadi_theta()]
            T, J = self.rollout_fn(*args)
            return np.asarray(T).reshape(k, N, order="F"), np.asarray(J)
        T, J = np.empty((k, N)), np.empty((k * N, m * N))
        G = np.zeros((k, m * N))  # d features / d vec(U) after the steps so far
        f = f0
        with one_blas_thread():  # set once for the N steps, not at each
            for t in range(N):
                f, A, B = self.predictor.step_jacobian(f, U[t])
                G = A @ G
                G[:, m * t:m * t + m] += B
                T[:, t], J[t * k:(t + 1) * k] = f, G
        return T, J

    def member_positions(self, f0: np.ndarray, U: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Every member's object positions (M, N, 2) along its own rollout of U from f0, and their
        Jacobians (M, N, 2, 2 N) on vec(U)."""
        M, N, k, m = self.members, self.N, self.k, self.m
        f = np.repeat(np.asarray(f0, dtype=float)[None], M, axis=0)
        G = np.zeros((M, k, m * N))
        pos, jac = np.empty((M, N, 2)), np.empty((M, N, 2, m * N))
        xy = [self.ix, self.iy]
        with one_blas_thread():
            for t in range(N):
                f, A, B = self.predictor.step_jacobian(f, U[t], members=True)
                G = A @ G
                G[:, :, m * t:m * t + m] += B
                pos[:, t], jac[:, t] = f[:, xy], G[:, xy]
        return pos, jac

    # ---- the risk surrogate

    def _fit_risk(self, row: np.ndarray) -> None:
        """Logistic fit of the gate's P(fail) on states along the reference (start row with its
        position moved along the path, loads jittered) and random actions."""
        rng = np.random.default_rng(0)
        pts = self.reference.positions
        n = 400
        rows = np.repeat(np.asarray(row, dtype=float)[None, :], n, axis=0)
        pick = rng.integers(0, len(pts), n)
        rows[:, 0] = pts[pick, 0] + rng.normal(0, 1.0, n)
        rows[:, 1] = pts[pick, 1] + rng.normal(0, 1.0, n)
        loads = self.predictor.layout.loads
        for j in range(loads.start, loads.stop):
            if np.isfinite(rows[0, j]):
                rows[:, j] = rows[:, j] + rng.normal(0, 0.2 * abs(rows[0, j]) + 5.0, n)
        acts = rng.uniform(-ACTION_LIMIT, ACTION_LIMIT, (n, self.m))
        p = np.clip(np.asarray(self.gate.p_fail(rows, acts), dtype=float), 1e-4, 1 - 1e-4)
        Z = np.column_stack([rows[:, self.fidx], acts])
        mu, sd = Z.mean(axis=0), Z.std(axis=0)
        sd = np.where(sd > 0, sd, 1.0)
        A = np.column_stack([(Z - mu) / sd, np.ones(n)])
        logit = np.log(p / (1 - p))
        coef = np.linalg.solve(A.T @ A + 1e-2 * np.eye(A.shape[1]), A.T @ logit)
        self._risk_w = (coef[:-1], float(coef[-1]), mu, sd)

    # ---- control

    def reset(self, row, episode_start=None) -> None:
        es = episode_start if episode_start is not None else row
        self.predictor.set_episode_start(es)
        self.fallback.reset(row, es)
        self.ctx = self.predictor.ctx
        self.progress = Progress(self.reference)
        self.u_guess = np.zeros((self.N, self.m))
        if self.gate is not None:
            self._fit_risk(row)

    def _refs(self, i: int) -> np.ndarray:
        return self.reference.window(i, self.N, beyond=self.goal_centre)

    def act(self, row, step: int) -> Decision:
        row = np.asarray(row, dtype=float)
        i = self.progress.update(row[:2])
        if self.opts["paced"]:
            i = min(i, step)  # the references follow the plan's schedule, never run ahead of it
        refs = self._refs(i)
        f0 = row[self.fidx]
        if not np.all(np.isfinite(f0)):
            return self.fallback.act(row, step)
        u_prev = self.u_guess[0] if step else np.zeros(self.m)
        U = np.vstack([self.u_guess[1:], self.u_guess[-1:]])
        self.solves += 1
        ok = True
        for _ in range(int(self.opts["iterations"])):
            dU = self._gauss_newton_step(f0, U, refs, u_prev)
            if dU is None:
                ok = False
                break
            U = np.clip(U + dU, -ACTION_LIMIT, ACTION_LIMIT)
        if not ok or not np.all(np.isfinite(U)):
            self.failures += 1
            self.u_guess = np.zeros((self.N, self.m))
            d = self.fallback.act(row, step)
            d.fallback = True
            return d
        action = U[0].copy()
        pf = None
        if self.gate is not None:
            pf = float(self.gate.p_fail(row[None, :], action[None, :])[0])
            if not pf < self.gate.threshold:
                self.failures += 1
                d = self.fallback.act(row, step)
                d.fallback = True
                return d
        self.u_guess = U
        pos, std = self.predictor.next_positions(row, action[None, :], with_std=True)
        return Decision(action, target=refs[0], predicted=pos[0], predicted_std=None if std is None else std[0],
                        p_fail=pf)

    def _gauss_newton_step(self, f0, U, refs, u_prev) -> np.ndarray | None:
        """One Gauss-Newton SQP step dU (N, m) from U (m actions a step, 2 on the T42), or None when the
        QP fails."""
        N, k, o, m = self.N, self.k, self.opts, self.m
        T, J = self.horizon(f0, U)  # column t of T = features after step t
        rows_x = np.arange(N) * k + self.ix
        rows_y = np.arange(N) * k + self.iy
        w = np.ones(N)
        w[-1] = o["terminal"]
        sw = np.sqrt(w)
        u = U.ravel()  # vec of (2, N) column-major == row-major (N, 2)
        r_track = np.concatenate([sw * (T[self.ix] - refs[:, 0]), sw * (T[self.iy] - refs[:, 1])])
        J_track = np.vstack([sw[:, None] * J[rows_x], sw[:, None] * J[rows_y]])
        se, ss = np.sqrt(o["effort"]), np.sqrt(o["smooth"])
        prev = np.zeros(m * N)
        prev[:m] = u_prev
        r = [r_track, se * u, ss * (self._D @ u - prev)]
        Jr = [J_track, se * np.eye(m * N), ss * self._D]
        if self.members:
            r_spread, J_spread = self._spread_residuals(f0, U, w)
            r.append(r_spread)
            Jr.append(J_spread)
        r, Jr = np.concatenate(r), np.vstack(Jr)
        H = Jr.T @ Jr + o["damping"] * np.eye(m * N)
        g = Jr.T @ r
        if self._risk_w is not None and o["risk"] > 0:
            gr, Hr = self._risk_terms(f0, T, J, U)
            g, H = g + gr, H + Hr
        sol = self.qp(h=H, g=g, lbx=-ACTION_LIMIT - u, ubx=ACTION_LIMIT - u)
        if not self.qp.stats().get("success", False):
            return None
        return np.asarray(sol["x"]).reshape(N, m)

    def _spread_residuals(self, f0, U, w) -> tuple[np.ndarray, np.ndarray]:
        """Residuals whose sum of squares is spread * sum_k w_k trace Cov_m[p_k^m], and their Jacobian."""
        pos, jac = self.member_positions(f0, U)
        scale = np.sqrt(self.opts["spread"] * w / self.members)[None, :, None]  # (1, N, 1)
        r = scale * (pos - pos.mean(axis=0))
        Jm = scale[..., None] * (jac - jac.mean(axis=0))
        return r.ravel(), Jm.reshape(-1, self.m * self.N)

    def _risk_terms(self, f0, T, J, U):
        """Gradient and Gauss-Newton Hessian of risk * sum_k sigma(s_k) on vec(U)."""
        N, k, m = self.N, self.k, self.m
        a, b, mu, sd = self._risk_w
        af, au = a[:k] / sd[:k], a[k:] / sd[k:]
        # the features before step t: f0, then the trajectory's columns 0..N-2
        F_before = np.column_stack([f0, T[:, :-1]])
        s = af @ (F_before - mu[:k, None]) + au @ ((U.T - mu[k:, None])) + b
        sig = 1.0 / (1.0 + np.exp(-s))
        ds = sig * (1.0 - sig) * self.opts["risk"]
        grads = np.zeros((N, m * N))
        for t in range(N):
            grads[t, m * t:m * t + m] = au
            if t:
                grads[t] += af @ J[(t - 1) * k:t * k]
        g = grads.T @ ds
        Hm = (grads * ds[:, None]).T @ grads
        return g, Hm

