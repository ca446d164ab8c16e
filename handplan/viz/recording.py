"""`Recording`: one rerun recording of a run, and `open_recording`, its only way in.

Per-step values go into numpy buffers; they are sent as columns
(`send_columns`) every FLUSH_STEPS steps or FLUSH_SECONDS of wall time
(FILE_FLUSH_SECONDS for a file), whichever comes first, so a fast loop pays
a few microseconds per step and a live viewer lags by at most half a second. Each recording has its
own `RecordingStream` (never rerun's global one), so several can be open at
once, e.g. one per trial of a comparison.
"""

from __future__ import annotations

import json
import math
import sys
import time
import uuid

import numpy as np

from handplan.sim.hand_params import load_hand
from handplan.errors import DependencyNotInstalled, HandplanError
from handplan.layout import T42_LAYOUT, StateLayout, hand_layout
from handplan.objects import get_object
from handplan.viz import entities as E
from handplan.viz import drawing as G
from handplan.viz.blueprint import KINDS, default_blueprint
from handplan.viz.target import Target, parse_target

_NAN2 = (math.nan, math.nan)


def import_rerun():
    """rerun, imported on first use (the rest of handplan never needs it)."""
    try:
        import rerun
    except ImportError:
        raise DependencyNotInstalled("rerun logging needs rerun-sdk: pip install 'rerun-sdk>=0.41'") from None
    return rerun


def open_recording(target, name: str = "handplan", hand=None, *, kind: str = "track", object=None) -> "Recording":
    """A new recording sent to `target` ("FILE.rrd" | "spawn" | "connect" | "connect=ADDR", or a Target).

    name: the recording's name in the viewer; hand: HandParams, a preset or hand
    file (None: taken from the scenario, else blue), used to draw the fingers;
    kind: the layout it opens with (track, plan, collect, paths, evaluate);
    object: the object's name or profile (None: taken from the scenario or plan).
    A bad target raises InputError. Use it as a context manager, or call close().
    """
    if kind not in KINDS:
        raise ValueError(f"unknown recording kind {kind!r}; expected one of {', '.join(KINDS)}")
    t = target if isinstance(target, Target) else parse_target(target)
    rr = import_rerun()
    stream = rr.RecordingStream(E.APPLICATION_ID, recording_id=uuid.uuid4())
    blueprint = default_blueprint(kind)
    try:
        if t.kind == "file":
            stream.save(t.path, default_blueprint=blueprint)
        elif t.kind == "spawn":
            stream.spawn(default_blueprint=blueprint)
        else:
            stream.connect_grpc(t.url, default_blueprint=blueprint)
    except (RuntimeError, OSError, ValueError) as exc:
        raise HandplanError(f"rerun: cannot open {t.kind} target: {exc}") from None
    stream.send_recording_name(name)
    return Recording(stream, t, name, hand=hand, object=object)


def _strip_array(strips: np.ndarray):
    """(K, P, 2) equal-length strips as rerun's arrow type directly (rerun's own conversion loops in Python)."""
    try:
        import pyarrow as pa
        from rerun.components.line_strip2d import LineStrip2DBatch
        from rerun.encodings import Vec2DBatch

        k, p = strips.shape[:2]
        inner = Vec2DBatch(np.ascontiguousarray(strips, dtype=np.float32).reshape(-1, 2)).as_arrow_array()
        offsets = pa.array(np.arange(0, (k + 1) * p, p, dtype=np.int32))
        return pa.ListArray.from_arrays(offsets, inner, type=LineStrip2DBatch._ARROW_DATATYPE)
    except (ImportError, AttributeError):  # another rerun version: its own (slower) conversion
        return strips


class _StepBuffer:
    """Preallocated columns of the steps not yet sent."""

    def __init__(self, capacity: int, layout: StateLayout = T42_LAYOUT):
        self.capacity = capacity
        self.layout = layout
        width, d = layout.state_dim, layout.action_dim
        self.n = 0
        self.step = np.empty(capacity, dtype=np.int64)
        self.wall = np.empty(capacity)
        self.row = np.empty((capacity, width))
        self.action = np.empty((capacity, d))
        self.reference = np.empty((capacity, 2))
        self.predicted = np.empty((capacity, width))
        self.predicted_std = np.empty((capacity, 2))
        self.p_fail = np.empty(capacity)
        self.compute_ms = np.empty(capacity)
        self.actuators = np.empty((capacity, d))
        self.predicted_path: np.ndarray | None = None  # (capacity, H, 2) once a trajectory is given

    def columns(self) -> dict:
        n = self.n
        out = {k: getattr(self, k)[:n] for k in ("step", "wall", "row", "action", "reference", "predicted",
                                                 "predicted_std", "p_fail", "compute_ms", "actuators")}
        out["predicted_path"] = None if self.predicted_path is None else self.predicted_path[:n]
        return out


class Recording:
    """One recording: static scene, plan and tree, per-step hand state, and the end result.

    The entity paths and timelines are documented in `handplan.viz`.
    """

    FLUSH_STEPS = 2048
    FLUSH_SECONDS = 0.5  # a viewer watching live
    FILE_FLUSH_SECONDS = 2.0  # nobody watches a file live: fewer, larger batches

    def __init__(self, stream, target: Target, name: str, hand=None, object=None):
        self.stream = stream
        self.target = target
        self.name = name
        self._rr = import_rerun()
        self._hand = None
        self._layout = T42_LAYOUT  # the hand's rows and actions (a hand of d fingers: `hand_layout(d)`)
        self._profile = None
        self._outline = None
        self.set_hand(hand)
        self.set_object(object)
        self._buf = _StepBuffer(self.FLUSH_STEPS, self._layout)
        self._flush_seconds = self.FILE_FLUSH_SECONDS if target.kind == "file" else self.FLUSH_SECONDS
        self._last_flush = time.time()
        self._carry_pred = np.full(self._layout.state_dim, np.nan)  # the prediction made at the last sent step
        self._styled: set[str] = set()
        self.steps_logged = 0
        self.closed = False

    # ------------------------------------------------------------------ setup

    def set_hand(self, hand) -> None:
        """Hand parameters to draw the fingers with (HandParams, preset, file; None keeps the current)."""
        if hand is None:
            return
        if isinstance(hand, dict):
            hand = json.loads(json.dumps(hand))  # tuples (as HandParams.to_dict gives them) -> lists
        self._hand = load_hand(hand)
        layout = hand_layout(self._hand.n_fingers)
        if layout != self._layout:
            self._layout = layout
            buf = getattr(self, "_buf", None)
            if buf is not None:  # rows of another width from now on: what is buffered goes first
                self.flush()
                self._buf = _StepBuffer(self.FLUSH_STEPS, layout)
                self._carry_pred = np.full(layout.state_dim, np.nan)

    def set_object(self, obj) -> None:
        """The object's profile (name, file or ObjectProfile) to draw its outline with."""
        if obj is None:
            return
        self._profile = get_object(obj)
        self._outline = G.drawing_outline(self._profile).astype(np.float32)

    @property
    def hand(self):
        if self._hand is None:
            self.set_hand("blue")
        return self._hand

    # ------------------------------------------------------------------ static content

    def log_scenario(self, scenario) -> None:
        """Static: obstacles, goal region and workspace; the scenario's object and hand unless set."""
        rr = self._rr
        if self._profile is None:
            self.set_object(scenario.profile())
        if self._hand is None:
            self.set_hand(scenario.hand)
        if scenario.obstacles:
            self._static(E.OBSTACLES, rr.LineStrips2D(
                [G.closed(o.polygon) for o in scenario.obstacles], labels=[o.name for o in scenario.obstacles],
                colors=E.COLOURS[E.OBSTACLES], radii=E.RADII[E.OBSTACLES]))
        g = scenario.goal
        strips = [G.circle(g.position, g.tolerance)]
        if g.angle is not None:
            r = max(3.0 * g.tolerance, 5.0)
            strips.append(np.array([g.position, (g.position[0] + r * math.cos(g.angle),
                                                 g.position[1] + r * math.sin(g.angle))]))
        self._static(E.GOAL, rr.LineStrips2D(strips, colors=E.COLOURS[E.GOAL], radii=E.RADII[E.GOAL],
                                             labels=[f"goal ±{g.tolerance:g} mm"] + [""] * (len(strips) - 1)))
        ws = scenario.workspace
        self._static(E.WORKSPACE, rr.LineStrips2D([G.rectangle(ws.x, ws.y)], colors=E.COLOURS[E.WORKSPACE],
                                                  radii=E.RADII[E.WORKSPACE]))
        self._log_palm()

    def log_plan(self, plan, tree: bool = True, replay: bool = False, tree_limit: int = 200_000) -> None:
        """Static: the planned path (and the planner's tree when the plan carries one).

        replay=True also plays the plan's predicted states on the step
        timeline as the hand and object (for `handplan plan`; a tracker
        logs the real states there instead).
        """
        rr = self._rr
        if self._profile is None:
            try:
                self.set_object(plan.object)
            except HandplanError:
                pass  # an object file that moved: the plan is still drawn, without outlines
        if self._hand is None and isinstance(plan.hand, (str, dict)):
            try:
                self.set_hand(plan.hand)
            except HandplanError:
                pass
        xy = np.asarray(plan.states, dtype=float)[:, :2]
        xy = xy[np.all(np.isfinite(xy), axis=1)]
        if len(xy):
            self._static(E.PLAN_PATH, rr.LineStrips2D([xy], colors=E.COLOURS[E.PLAN_PATH],
                                                      radii=E.RADII[E.PLAN_PATH],
                                                      labels=[f"plan ({plan.planner}, {plan.status})"]))
        if tree and getattr(plan, "tree", None) is not None:
            self.log_tree(plan.tree.positions, plan.tree.parent, plan.tree.valid, limit=tree_limit)
        if replay:
            n = len(plan.states)
            actions = np.full((n, 2), np.nan)
            actions[: len(plan.actions)] = plan.actions
            p_fail = None
            if plan.p_fail is not None:
                p_fail = np.full(n, np.nan)
                p_fail[: len(plan.p_fail)] = plan.p_fail
            self._log_palm()
            self.send_steps(np.arange(n), np.asarray(plan.states, dtype=float), actions=actions, p_fail=p_fail)

    def log_tree(self, positions, parent, valid, limit: int = 200_000) -> None:
        """Static: a planner tree, one segment per propagated step (invalid ones in red)."""
        rr = self._rr
        seg, ok = G.tree_edges(np.asarray(positions, dtype=float), parent, valid, limit)
        for entity, sel in ((E.PLAN_TREE, ok), (E.PLAN_TREE_INVALID, ~ok)):
            if sel.any():
                self._static(entity, rr.LineStrips2D(seg[sel].astype(np.float32), colors=E.COLOURS[entity],
                                                     radii=E.RADII[entity]))

    def log_tracked_path(self, rows) -> None:
        """Static, at the end: the path the object took (x, y of the observed rows)."""
        self.flush()
        xy = np.asarray(rows, dtype=float).reshape(-1, np.shape(rows)[-1])[:, :2]
        xy = xy[np.all(np.isfinite(xy), axis=1)]
        if len(xy):
            self._static(E.TRACKED, self._rr.LineStrips2D([xy], colors=E.COLOURS[E.TRACKED],
                                                          radii=E.RADII[E.TRACKED], labels=["tracked"]))

    def log_event(self, step: int, text: str, level: str = "INFO") -> None:
        """A text event on the step timeline (goal reached, drop, controller fallback...)."""
        self.log_events([step], [text], level=level)

    def log_events(self, steps, texts, episode=None, level: str = "INFO") -> None:
        """Text events at the given steps (and episodes)."""
        rr = self._rr
        if not len(texts):
            return
        indexes = [rr.TimeColumn(E.STEP, sequence=np.asarray(steps, dtype=np.int64))]
        if episode is not None:
            indexes.append(rr.TimeColumn(E.EPISODE, sequence=np.asarray(episode, dtype=np.int64)))
        self.stream.send_columns(E.EVENTS, indexes=indexes,
                                 columns=rr.TextLog.columns(text=[str(t) for t in texts], level=[level] * len(texts)))

    def log_static_strips(self, entity: str, strips, labels=None) -> None:
        """Static line strips in the hand frame, in the entity's colour."""
        self._static(entity, self._rr.LineStrips2D(strips, colors=E.COLOURS[entity], radii=E.RADII[entity],
                                                   labels=labels))

    def log_static_points(self, entity: str, points, colours=None) -> None:
        """Static points in the hand frame (in the entity's colour unless given per point)."""
        self._static(entity, self._rr.Points2D(np.asarray(points, dtype=np.float32), radii=E.RADII[entity],
                                               colors=E.COLOURS[entity] if colours is None else colours))

    def send_scalars(self, entity: str, steps, values, episode=None) -> None:
        """One time series at the given steps (NaN values are left out)."""
        rr = self._rr
        values = np.asarray(values, dtype=float)
        sel = np.isfinite(values)
        if not sel.any():
            return
        self._series_style(entity)
        indexes = [rr.TimeColumn(E.STEP, sequence=np.asarray(steps, dtype=np.int64)[sel])]
        if episode is not None:
            indexes.append(rr.TimeColumn(E.EPISODE, sequence=np.asarray(episode, dtype=np.int64)[sel]))
        self.stream.send_columns(entity, indexes=indexes, columns=rr.Scalars.columns(scalars=values[sel]))

    # ------------------------------------------------------------------ per step

    def log_step(self, step, row, action=None, reference=None, predicted=None, predicted_std=None,
                 p_fail=None, compute_ms=None, actuators=None) -> None:
        """One control step on the `step` timeline (and `wall_time`, now).

        row: the observed (13,) RUM row; action: (γ1, γ2) applied at this step;
        reference: the (x, y) reference/carrot point; predicted: the model's
        prediction of the next state, a (13,) row or (x, y), or a trajectory
        (H, 13|2) whose first row is the next state; predicted_std: its
        standard deviation, (13,) or (2,) (or per trajectory row: the first is
        drawn); p_fail: failure probability of the chosen action;
        compute_ms: controller time; actuators: actuator angles when the hand
        reports them. Buffered: sent in batches (see FLUSH_STEPS).
        """
        b = self._buf
        i = b.n
        now = time.time()
        b.step[i] = step
        b.wall[i] = now
        width = b.layout.state_dim
        b.row[i] = row[:width]
        b.action[i] = math.nan if action is None else action
        b.reference[i] = _NAN2 if reference is None else reference[:2]
        if predicted is None:
            b.predicted[i] = np.nan
            if b.predicted_path is not None:
                b.predicted_path[i] = np.nan
        elif b.predicted_path is None and len(predicted) == width and np.ndim(predicted) == 1:
            b.predicted[i] = predicted  # the common case: one predicted row
        else:
            self._put_prediction(i, predicted)
        if predicted_std is None:
            b.predicted_std[i] = _NAN2
        elif np.ndim(predicted_std) == 1:
            b.predicted_std[i] = predicted_std[:2]
        else:
            b.predicted_std[i] = np.asarray(predicted_std, dtype=float)[0, :2]
        b.p_fail[i] = math.nan if p_fail is None else p_fail
        b.compute_ms[i] = math.nan if compute_ms is None else compute_ms
        b.actuators[i] = math.nan if actuators is None else actuators
        b.n = i + 1
        if b.n == b.capacity or now - self._last_flush >= self._flush_seconds:
            self.flush()

    def _put_prediction(self, i: int, predicted) -> None:
        b = self._buf
        p = np.asarray(predicted, dtype=float)
        first = p if p.ndim == 1 else p[0]
        b.predicted[i] = np.nan
        width = b.layout.state_dim
        b.predicted[i, : min(len(first), width)] = first[:width]
        if p.ndim == 2:
            if b.predicted_path is None:
                b.predicted_path = np.full((b.capacity, len(p), 2), np.nan)
            h = b.predicted_path.shape[1]
            path = p[:h, :2]
            b.predicted_path[i, : len(path)] = path
            b.predicted_path[i, len(path):] = path[-1]  # pad a shorter trajectory with its end
        elif b.predicted_path is not None:
            b.predicted_path[i] = np.nan

    def flush(self) -> None:
        """Send the buffered steps now."""
        b = self._buf
        self._last_flush = time.time()
        if b.n == 0:
            return
        c = b.columns()
        self.send_steps(c["step"], c["row"], wall=c["wall"], actions=c["action"], reference=c["reference"],
                        predicted=c["predicted"], predicted_path=c["predicted_path"],
                        predicted_std=c["predicted_std"], p_fail=c["p_fail"], compute_ms=c["compute_ms"],
                        actuators=c["actuators"])
        b.n = 0

    # ------------------------------------------------------------------ batches

    def send_steps(self, steps, rows, *, wall=None, episode=None, actions=None, reference=None, predicted=None,
                   predicted_path=None, predicted_std=None, p_fail=None, compute_ms=None, actuators=None,
                   draw_every: int = 1) -> None:
        """Many steps at once (arrays with one entry per step; NaN where a value is missing).

        Scalars are sent for every step; the hand and object drawings for
        every `draw_every`-th step only (long data recordings stay small).
        `predicted[k]` is the prediction made at step k for the next step.
        """
        rr = self._rr
        steps = np.asarray(steps, dtype=np.int64)
        layout = self._layout
        d, load0 = layout.fingers, layout.loads.start
        rows = np.asarray(rows, dtype=float)[:, :layout.state_dim]
        n = len(steps)
        if n == 0:
            return
        self._log_palm()

        every_step = []  # the index of all n steps, built once (most entities have every step)

        def index(sel):
            full = bool(sel.all())
            if full and every_step:
                return every_step
            cols = [rr.TimeColumn(E.STEP, sequence=steps[sel])]
            if wall is not None:
                cols.append(rr.TimeColumn(E.WALL_TIME, timestamp=np.asarray(wall)[sel]))
            if episode is not None:
                cols.append(rr.TimeColumn(E.EPISODE, sequence=np.asarray(episode, dtype=np.int64)[sel]))
            if full:
                every_step.extend(cols)
            return cols

        def scalars(entity, values):
            values = np.asarray(values, dtype=float)
            sel = np.isfinite(values)
            if sel.any():
                self._series_style(entity)
                self.stream.send_columns(entity, indexes=index(sel), columns=rr.Scalars.columns(scalars=values[sel]))

        drawn = np.zeros(n, dtype=bool)
        drawn[:: max(1, int(draw_every))] = True
        pose_ok = drawn & np.all(np.isfinite(rows[:, :2]), axis=1)
        if pose_ok.any():
            poses = rows[pose_ok, :3]
            self._points(E.CENTRE, index(pose_ok), poses[:, :2])
            if self._outline is not None:
                self._strips(E.OUTLINE, index(pose_ok), G.outlines_at(self._outline, poses).astype(np.float32))
                turn = pose_ok & np.isfinite(rows[:, 2])
                if turn.any():
                    radius = 0.8 * self._profile.bounding_radius
                    self._strips(E.HEADING, index(turn), G.headings_at(radius, rows[turn, :3]).astype(np.float32))
        fingers_ok = drawn & np.all(np.isfinite(rows[:, layout.markers]), axis=1)
        if fingers_ok.any():
            k = int(fingers_ok.sum())
            poly = G.finger_polylines(rows[fingers_ok], self.hand).astype(np.float32)
            self._strips(E.FINGERS, index(fingers_ok), poly.reshape(d * k, 3, 2), per_step=d)
            self._points(E.MARKERS, index(fingers_ok),
                         G.marker_points(rows[fingers_ok], d).reshape(2 * d * k, 2), per_step=2 * d)
        for j in range(2):
            scalars(E.POSITION[j], rows[:, j])
        for j in range(d):
            scalars(E.load_series(j), rows[:, load0 + j])
        if actions is not None:
            actions = np.asarray(actions, dtype=float)
            for j in range(min(d, actions.shape[1])):
                scalars(E.command_series(j), actions[:, j])
        if actuators is not None:
            actuators = np.asarray(actuators, dtype=float)
            for j in range(min(d, actuators.shape[1])):
                scalars(E.actuator_angle_series(j), actuators[:, j])
        if p_fail is not None:
            scalars(E.P_FAIL, p_fail)
        if compute_ms is not None:
            scalars(E.COMPUTE_MS, compute_ms)
        if reference is not None:
            reference = np.asarray(reference, dtype=float)
            ok = np.all(np.isfinite(reference), axis=1)
            if ok.any():
                self._points(E.REFERENCE, index(ok), reference[ok])
                for j in range(2):
                    scalars(E.POSITION_REFERENCE[j], reference[:, j])
                scalars(E.TRACKING_ERROR, np.hypot(*(rows[:, :2] - reference).T))
        if predicted is not None:
            predicted = np.asarray(predicted, dtype=float)
            ok = np.all(np.isfinite(predicted[:, :2]), axis=1)
            if ok.any():
                self._points(E.PREDICTED, index(ok), predicted[ok, :2])
            # the prediction made one step earlier, aligned with the state it predicted
            earlier = np.vstack([self._carry_pred[None], predicted[:-1]])
            self._carry_pred = predicted[-1].copy()
            if np.isfinite(earlier[:, :2]).any():
                for j in range(2):
                    scalars(E.POSITION_PREDICTED[j], earlier[:, j])
                scalars(E.PREDICTION_ERROR, np.hypot(*(rows[:, :2] - earlier[:, :2]).T))
                for j in range(d):
                    scalars(E.load_predicted_series(j), earlier[:, load0 + j])
            if predicted_std is not None:
                std = np.asarray(predicted_std, dtype=float)
                ok_std = ok & np.all(np.isfinite(std), axis=1)
                if ok_std.any():
                    self._ellipses(E.UNCERTAINTY, index(ok_std), predicted[ok_std, :2], std[ok_std])
        if predicted_path is not None:
            ok = np.all(np.isfinite(predicted_path), axis=(1, 2))
            if ok.any():
                self._strips(E.PREDICTED_PATH, index(ok), predicted_path[ok].astype(np.float32))
        self.steps_logged += n

    # ------------------------------------------------------------------ rerun calls

    def _static(self, entity: str, archetype) -> None:
        self.stream.log(entity, archetype, static=True)

    def _log_palm(self) -> None:
        if E.PALM in self._styled:
            return
        self._styled.add(E.PALM)
        rr = self._rr
        self._static(E.PALM, rr.LineStrips2D([G.palm_strip(self.hand)], colors=E.COLOURS[E.PALM],
                                             radii=E.RADII[E.PALM], labels=[f"palm ({self.hand.name} hand)"]))

    def _style(self, entity: str, archetype) -> None:
        if entity not in self._styled:
            self._styled.add(entity)
            self._static(entity, archetype)

    def _series_style(self, entity: str) -> None:
        if entity not in self._styled:
            self._style(entity, self._rr.SeriesLines(colors=E.COLOURS.get(entity, (200, 200, 200)),
                                                     names=E.SERIES_NAMES.get(entity, entity)))

    def _strips(self, entity, indexes, strips, per_step: int = 1) -> None:
        rr = self._rr
        self._style(entity, rr.LineStrips2D.from_fields(colors=E.COLOURS[entity], radii=E.RADII[entity]))
        cols = rr.LineStrips2D.columns(strips=_strip_array(strips))
        if per_step != 1:
            cols = cols.partition(np.full(len(strips) // per_step, per_step))
        self.stream.send_columns(entity, indexes=indexes, columns=cols)

    def _points(self, entity, indexes, positions, per_step: int = 1) -> None:
        rr = self._rr
        self._style(entity, rr.Points2D.from_fields(colors=E.COLOURS[entity], radii=E.RADII[entity]))
        cols = rr.Points2D.columns(positions=np.asarray(positions, dtype=np.float32))
        if per_step != 1:
            cols = cols.partition(np.full(len(positions) // per_step, per_step))
        self.stream.send_columns(entity, indexes=indexes, columns=cols)

    def _ellipses(self, entity, indexes, centres, half_sizes) -> None:
        rr = self._rr
        self._style(entity, rr.Ellipses2D.from_fields(colors=E.COLOURS[entity], line_radii=E.RADII[entity]))
        self.stream.send_columns(entity, indexes=indexes, columns=rr.Ellipses2D.columns(
            centers=np.asarray(centres, dtype=np.float32), half_sizes=np.asarray(half_sizes, dtype=np.float32)))

    # ------------------------------------------------------------------ end

    def summary(self) -> dict:
        out = {"target": self.target.kind, "name": self.name, "steps": self.steps_logged + self._buf.n}
        if self.target.path is not None:
            out["file"] = str(self.target.path)
        if self.target.url is not None:
            out["url"] = self.target.url
        return out

    def describe(self) -> str:
        return self.target.describe()

    def close(self) -> None:
        """Send what is buffered and close the file or connection (idempotent)."""
        if self.closed:
            return
        self.closed = True
        try:
            self.flush()
            self.stream.flush(timeout_sec=1e38 if self.target.kind == "file" else 10.0)
            if self.target.kind == "file":
                self.stream.disconnect()  # writes the file's footer
        except RuntimeError as exc:  # a viewer that went away: the run itself is not lost
            print(f"handplan: rerun: the recording could not be finished ({' '.join(str(exc).split())})",
                  file=sys.stderr)

    def __enter__(self) -> "Recording":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
