"""SST (Stable Sparse RRT) as an OMPL planner written in Python.

OMPL 2.0.1's Python bindings expose `ompl.control.SST` but give it no
constructor, so it cannot be built from Python. This is the same algorithm
(Li, Littlefield & Bekris, "Asymptotically optimal sampling-based
kinodynamic planning", IJRR 2016) as an `ompl.base.Planner` subclass: it
runs through `SimpleSetup.solve` and OMPL's `Benchmark` like the built-in
planners, propagates with OMPL's `SpaceInformation.propagateWhileValid`
(hence the same propagator, validity checker and control durations), and
reports its path to the problem definition as a `PathControl`.

Per iteration: sample a target (the goal with probability `goal_bias`);
among the active nodes within `selection_radius` of it take the one with
the lowest cost (else the nearest active node); propagate it under a
random control for a random duration (steering to the goal when the target
is the goal, and to the target in `steer_to_sample` of the other
iterations: unlike OMPL's planners this one knows its target); keep the result only if it is the
cheapest node in its witness's `pruning_radius` neighbourhood, making the
witness's previous representative inactive and removing inactive leaves.
Cost is the plan's duration. By default the planner returns its first
solution, as the others do; `optimize=True` keeps improving it until the
time budget ends.

The radii default to a half and a quarter of the distance one control
typically moves the object (0.1 mm per step times the mean control
duration): in-hand motion is slow, and with larger radii every new node
would fall into its parent's witness region. Nearest-neighbour queries are
brute force over numpy arrays of the node poses (the trees here hold
thousands of nodes, not millions).
"""

from __future__ import annotations

import numpy as np

from ompl import base as ob
from ompl import control as oc

from handplan.planners.space import KEY, LOAD_BOUND


#: the state metric's coordinates kept per node: x, y, scaled angle, scaled loads
METRIC_DIM = 5


class SearchTree:
    """SST's tree: per node its pose in the state metric, the state table key, the cost (duration
    from the start), the parent, the number of live children, whether it is active (may be
    extended) and alive (still in the tree), and the control that led into it.

    Node 0 is the start. Nodes are never reused: a pruned node stays in the arrays, not alive.
    """

    def __init__(self, root_pose, capacity: int = 1024):
        self.pose = np.empty((capacity, METRIC_DIM))
        self.key = np.empty(capacity, dtype=np.int64)
        self.cost = np.empty(capacity)
        self.parent = np.empty(capacity, dtype=np.int64)
        self.children = np.zeros(capacity, dtype=np.int64)
        self.active = np.zeros(capacity, dtype=bool)
        self.alive = np.zeros(capacity, dtype=bool)
        self.edge: list = [None]  # (control values, steps) into each node
        self.pose[0] = root_pose
        self.key[0], self.cost[0], self.parent[0], self.active[0], self.alive[0] = 0, 0.0, -1, True, True
        self.size = 1

    def select(self, target, radius2: float) -> int:
        """The cheapest active node within sqrt(radius2) of `target`, else the nearest active node."""
        n = self.size
        d2 = ((self.pose[:n] - target) ** 2).sum(axis=1)
        d2 = np.where(self.active[:n], d2, np.inf)
        near = d2 <= radius2
        if near.any():
            return int(np.argmin(np.where(near, self.cost[:n], np.inf)))
        return int(np.argmin(d2))

    def is_live(self, v: int) -> bool:
        """`v` is a node (not -1) still in the tree."""
        return v >= 0 and bool(self.alive[v])

    def add(self, pose, key: int, cost: float, parent: int, edge) -> int:
        """A new active leaf under `parent`, reached by `edge` (control values, steps); its index."""
        n = self.size
        if n == len(self.pose):
            self._grow()
        self.pose[n], self.key[n], self.cost[n], self.parent[n] = pose, key, cost, parent
        self.active[n], self.alive[n], self.children[n] = True, True, 0
        self.children[parent] += 1
        self.edge.append(edge)
        self.size = n + 1
        return n

    def deactivate(self, v: int) -> None:
        """Stop extending `v`, and remove it and every ancestor left an inactive leaf."""
        self.active[v] = False
        while v > 0 and not self.active[v] and self.children[v] == 0 and self.alive[v]:
            self.alive[v] = False
            u = int(self.parent[v])
            self.children[u] -= 1
            v = u

    def live_count(self) -> int:
        return int(self.alive[:self.size].sum())

    def branch(self, end: int) -> list[int]:
        """The nodes from the start to `end`."""
        nodes = []
        v = end
        while v >= 0:
            nodes.append(v)
            v = int(self.parent[v])
        nodes.reverse()
        return nodes

    def _grow(self) -> None:
        grow = len(self.pose)
        self.pose = np.concatenate([self.pose, np.empty((grow, METRIC_DIM))])
        self.key = np.concatenate([self.key, np.empty(grow, dtype=np.int64)])
        self.cost = np.concatenate([self.cost, np.empty(grow)])
        self.parent = np.concatenate([self.parent, np.empty(grow, dtype=np.int64)])
        self.children = np.concatenate([self.children, np.zeros(grow, dtype=np.int64)])
        self.active = np.concatenate([self.active, np.zeros(grow, dtype=bool)])
        self.alive = np.concatenate([self.alive, np.zeros(grow, dtype=bool)])


class Witnesses:
    """SST's witness set: sparse points of the state metric, each with the tree node that
    represents its `pruning_radius` neighbourhood (-1 while none does)."""

    def __init__(self, root_pose, capacity: int = 1024):
        self.pose = np.empty((capacity, METRIC_DIM))
        self.representative = np.empty(capacity, dtype=np.int64)
        self.pose[0], self.representative[0] = root_pose, 0  # the start represents itself
        self.size = 1

    def witness_of(self, pose, radius2: float) -> int:
        """The witness nearest to `pose`, or a new one at `pose` when none is within sqrt(radius2)."""
        m = self.size
        d2 = ((self.pose[:m] - pose) ** 2).sum(axis=1)
        w = int(np.argmin(d2))
        if d2[w] > radius2:
            if m == len(self.pose):
                self.pose = np.concatenate([self.pose, np.empty_like(self.pose)])
                self.representative = np.concatenate([self.representative, np.empty_like(self.representative)])
            self.pose[m], self.representative[m] = pose, -1
            w, self.size = m, m + 1
        return w

    def represent(self, w: int, node: int) -> None:
        """Make `node` the representative of witness `w`."""
        self.representative[w] = node


class SST(ob.Planner):
    def __init__(self, si, problem, selection_radius: float | None = None, pruning_radius: float | None = None,
                 goal_bias: float | None = None, optimize: bool = False, steer_to_sample: float = 0.5):
        super().__init__(si, "SST")
        self._si = si
        self.problem = problem
        # the radii must stay below what one control moves the object, or every new node falls
        # into its parent's witness region and is pruned: scale them with the control duration
        motion = problem.typical_motion
        self.selection_radius = float(selection_radius if selection_radius is not None else 0.5 * motion)
        self.pruning_radius = float(pruning_radius if pruning_radius is not None else 0.25 * motion)
        self.goal_bias = float(problem.spec.goal_bias if goal_bias is None else goal_bias)
        self.optimize = bool(optimize)
        self.steer_to_sample = float(steer_to_sample)
        self.nodes = 0

    def clear(self):
        self.nodes = 0

    def solve(self, ptc):
        p = self.problem
        si = self._si
        rng = p.rng
        lo, hi = p.spec.steps
        step = si.getPropagationStepSize()
        s_in, s_out = si.allocState(), si.allocState()
        ctrl = si.allocControl()
        cdim = p.control_dim()
        r_sel2 = self.selection_radius ** 2
        r_prune2 = self.pruning_radius ** 2

        tree = SearchTree(p.state_values(0)[:METRIC_DIM])
        witnesses = Witnesses(tree.pose[0])
        x0, y0, a0 = p.table.aux[0, :3]
        best_goal, best_d = -1, p.goal_distance(x0, y0, a0)
        best_near = 0

        while not ptc.eval():
            if best_goal >= 0 and not self.optimize:
                break
            to_goal = rng.random() < self.goal_bias
            target = self._target(to_goal)
            sel = tree.select(target, r_sel2)
            for i, v in enumerate(p.state_values(int(tree.key[sel]))):
                s_in[i] = v
            self._control(ctrl, to_goal, target)
            steps = int(rng.integers(lo, hi + 1))
            done = si.propagateWhileValid(s_in, ctrl, steps, s_out)
            if done < lo:
                continue
            k_new = int(s_out[KEY] * 1e9 + 0.5)
            xn, yn, an = p.table.aux[k_new, :3]
            pose = np.array(p.state_values(k_new)[:METRIC_DIM])
            c_new = tree.cost[sel] + done * step
            # keep the new node only if it is the cheapest in its witness's neighbourhood
            w = witnesses.witness_of(pose, r_prune2)
            old = int(witnesses.representative[w])
            if tree.is_live(old) and tree.cost[old] <= c_new:
                continue
            new = tree.add(pose, k_new, c_new, sel, (tuple(ctrl[i] for i in range(cdim)), done))
            witnesses.represent(w, new)
            if tree.is_live(old):
                tree.deactivate(old)
            dg = p.goal_distance(xn, yn, an)
            if dg < p.goal.tolerance:
                if best_goal < 0 or c_new < tree.cost[best_goal]:
                    best_goal = new
            elif best_goal < 0 and dg < best_d:
                best_d, best_near = dg, new
        self.nodes = tree.live_count()
        end = best_goal if best_goal >= 0 else best_near
        approximate = best_goal < 0
        if end == 0 and approximate:
            return ob.PlannerStatus(ob.PlannerStatus.TIMEOUT)
        path = self._path(tree, end, s_in)
        d = 0.0 if not approximate else best_d
        self.getProblemDefinition().addSolutionPath(path, approximate, d, self.getName())
        return ob.PlannerStatus(True, approximate)

    def _target(self, to_goal: bool) -> np.ndarray:
        """The point to grow towards: the goal (with sampled loads), else uniform over the workspace."""
        p, rng = self.problem, self.problem.rng
        scale = p.angle_scale
        if to_goal:
            gx, gy = p.goal.position
            ga = (p.goal.angle or 0.0) * scale
            return np.array((gx, gy, ga, *p.goal_sample_loads(rng)))
        sa = np.pi * scale
        lb = LOAD_BOUND * p.load_scale
        return np.array((rng.uniform(*p.wx), rng.uniform(*p.wy), rng.uniform(-sa, sa) if scale else 0.0,
                         rng.uniform(0.0, lb), rng.uniform(-lb, 0.0)))

    def _control(self, ctrl, to_goal: bool, target) -> None:
        """A random control into `ctrl`; this planner knows its target: goal-biased iterations steer
        to the goal, and `steer_to_sample` of the others steer to the target (when the scenario
        allows steering at all)."""
        p, rng = self.problem, self.problem.rng
        p.sample_control(ctrl)
        if to_goal and p.steer_goal > 0:
            ctrl[0] = 0.5 * p.steer_goal
        elif not to_goal and p.steer_all > p.steer_goal and rng.random() < self.steer_to_sample:
            tk = 3 if p.continuous else 1  # where the target (tx, ty) sits in the control
            ctrl[0] = 0.5 * (p.steer_goal + p.steer_all)
            ctrl[tk], ctrl[tk + 1] = float(target[0]), float(target[1])

    def _path(self, tree: SearchTree, end: int, scratch):
        si = self._si
        path = oc.PathControl(si)
        ctrl = si.allocControl()
        step = si.getPropagationStepSize()
        for j, v in enumerate(tree.branch(end)):
            for i, c in enumerate(self.problem.state_values(int(tree.key[v]))):
                scratch[i] = c
            if j == 0:
                path.append(scratch)
            else:
                values, steps = tree.edge[v]
                for i, c in enumerate(values):
                    ctrl[i] = c
                path.append(scratch, ctrl, steps * step)
        return path
