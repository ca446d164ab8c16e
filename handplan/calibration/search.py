"""Gradient-free searches on the unit box [0, 1]^d, counted in cost evaluations.

The contact simulation is not differentiable and its cost surface has
cliffs (a parameter that lets the object slip out turns a window's error
from millimetres into a drop), so the searches only compare costs:

- `cmaes`: a (mu/mu_w, lambda) CMA-ES (Hansen's update of the mean, the
  step size by cumulative path length and the covariance by rank-one and
  rank-mu updates). A generation is one batch, so its candidates'
  rollouts share the worker pool. Samples leaving the box are reflected
  back into it and the update learns from the reflected points.
- `nelder_mead`: scipy's bounded Nelder-Mead simplex, one candidate at a time.

"auto" (`pick_method`) takes the simplex for up to 4 parameters and CMA-ES
above.

`cost_batch(list of unit vectors) -> list of costs` is the only interface;
both return the best point seen and its cost.
"""

from __future__ import annotations

import math
from typing import Callable, Sequence

import numpy as np

CostBatch = Callable[[Sequence[np.ndarray]], Sequence[float]]

DEFAULT_SIGMA = 0.15  # initial step, in unit coordinates


def reflect(x: np.ndarray) -> np.ndarray:
    """`x` folded back into [0, 1] (mirror at both faces, as often as needed)."""
    y = np.abs(np.asarray(x, float)) % 2.0
    return np.where(y > 1.0, 2.0 - y, y)


def population_size(d: int) -> int:
    """The usual CMA-ES population for d dimensions: 4 + floor(3 ln d)."""
    return 4 + int(3 * math.log(max(d, 1)))


def cmaes(cost_batch: CostBatch, x0: np.ndarray, budget: int, sigma: float = DEFAULT_SIGMA,
          popsize: int | None = None, seed: int = 0, first_cost: float | None = None) -> tuple[np.ndarray, float]:
    """Minimise on [0, 1]^d from `x0` with at most `budget` evaluations, x0's among them
    (`first_cost`: its cost when the caller already has it; otherwise x0 is evaluated first)."""
    x0 = np.asarray(x0, float)
    n = len(x0)
    rng = np.random.default_rng(seed)
    if first_cost is None:
        first_cost = float(cost_batch([x0])[0])
    used = 1  # x0's evaluation counts in the budget
    best_x, best_c = x0.copy(), float(first_cost)
    lam = max(2, popsize or population_size(n))
    mu = lam // 2
    w = np.log(mu + 0.5) - np.log(np.arange(1, mu + 1))
    w /= w.sum()
    mu_eff = 1.0 / np.sum(w ** 2)
    c_sigma = (mu_eff + 2.0) / (n + mu_eff + 5.0)
    d_sigma = 1.0 + 2.0 * max(0.0, math.sqrt((mu_eff - 1.0) / (n + 1.0)) - 1.0) + c_sigma
    c_c = (4.0 + mu_eff / n) / (n + 4.0 + 2.0 * mu_eff / n)
    c_1 = 2.0 / ((n + 1.3) ** 2 + mu_eff)
    c_mu = min(1.0 - c_1, 2.0 * (mu_eff - 2.0 + 1.0 / mu_eff) / ((n + 2.0) ** 2 + mu_eff))
    chi_n = math.sqrt(n) * (1.0 - 1.0 / (4.0 * n) + 1.0 / (21.0 * n * n))
    mean = x0.copy()
    p_sigma, p_c = np.zeros(n), np.zeros(n)
    C = np.eye(n)
    B, D = np.eye(n), np.ones(n)
    generation = 0
    while used < budget:
        k = min(lam, budget - used)
        z = rng.standard_normal((k, n))
        xs = reflect(mean + sigma * (z * D) @ B.T)
        costs = np.asarray(cost_batch(list(xs)), float)
        if len(costs) < k:  # the caller's budget ran out first
            break
        used += k
        costs = np.where(np.isfinite(costs), costs, np.inf)
        order = np.argsort(costs)
        if costs[order[0]] < best_c:
            best_c, best_x = float(costs[order[0]]), xs[order[0]].copy()
        m = min(mu, k)
        wk = w[:m] / w[:m].sum()
        ys = (xs[order[:m]] - mean) / sigma  # the reflected samples' steps
        y_w = wk @ ys
        mean = mean + sigma * y_w
        inv_sqrt = B @ np.diag(1.0 / D) @ B.T
        p_sigma = (1.0 - c_sigma) * p_sigma + math.sqrt(c_sigma * (2.0 - c_sigma) * mu_eff) * (inv_sqrt @ y_w)
        generation += 1
        h_sigma = float(np.linalg.norm(p_sigma) / math.sqrt(1.0 - (1.0 - c_sigma) ** (2 * generation))
                        < (1.4 + 2.0 / (n + 1.0)) * chi_n)
        p_c = (1.0 - c_c) * p_c + h_sigma * math.sqrt(c_c * (2.0 - c_c) * mu_eff) * y_w
        rank_mu = (ys * wk[:, None]).T @ ys
        C = ((1.0 - c_1 - c_mu) * C + c_1 * (np.outer(p_c, p_c) + (1.0 - h_sigma) * c_c * (2.0 - c_c) * C)
             + c_mu * rank_mu)
        sigma *= math.exp((c_sigma / d_sigma) * (np.linalg.norm(p_sigma) / chi_n - 1.0))
        sigma = min(sigma, 0.5)  # the box is the unit cube: a larger step only reflects about
        C = 0.5 * (C + C.T)
        evals, B = np.linalg.eigh(C)
        D = np.sqrt(np.maximum(evals, 1e-20))
    return best_x, best_c


def nelder_mead(cost_batch: CostBatch, x0: np.ndarray, budget: int, step: float = DEFAULT_SIGMA,
                first_cost: float | None = None) -> tuple[np.ndarray, float]:
    """Bounded Nelder-Mead on [0, 1]^d from x0 (scipy), at most `budget` evaluations, x0's among them
    (`first_cost`: its cost when the caller already has it)."""
    from scipy.optimize import minimize

    x0 = np.asarray(x0, float)
    d = len(x0)
    if first_cost is None:
        first_cost = float(cost_batch([x0])[0])
    seen = {"x": x0.copy(), "c": float(first_cost), "n": 1}

    def cost(x):
        if np.array_equal(x, x0):
            return float(first_cost)
        if seen["n"] >= budget:  # scipy may overshoot maxfev inside an iteration
            return seen["c"] + 1.0
        c = float(cost_batch([np.asarray(x, float)])[0])
        seen["n"] += 1
        if c < seen["c"]:
            seen.update(c=c, x=np.array(x, float))
        return c

    # the initial simplex steps into the box from wherever x0 sits
    simplex = [x0]
    for i in range(d):
        v = x0.copy()
        v[i] = v[i] + step if v[i] + step <= 1.0 else v[i] - step
        simplex.append(v)
    if budget > 1:  # maxfev: scipy counts its call at x0 too (answered from first_cost)
        minimize(cost, x0, method="Nelder-Mead", bounds=[(0.0, 1.0)] * d,
                 options={"maxfev": budget, "initial_simplex": np.array(simplex), "adaptive": d > 2,
                          "xatol": 1e-3, "fatol": 1e-4})
    return seen["x"], seen["c"]


METHODS = {"cmaes": cmaes, "nelder-mead": nelder_mead}
#: "auto" searches up to this many parameters with Nelder-Mead, more with CMA-ES
AUTO_SIMPLEX_MAX_DIM = 4


def pick_method(method: str, d: int) -> str:
    """The search "auto" means for d parameters: a simplex converges in a few dozen evaluations in
    a few dimensions, where CMA-ES's generations are still wide; in many dimensions the simplex
    spends a budget of a few hundred on its first moves, and CMA-ES's generations share the pool."""
    if method == "auto":
        return "nelder-mead" if d <= AUTO_SIMPLEX_MAX_DIM else "cmaes"
    return method
