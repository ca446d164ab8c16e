"""rerun logging: drawing geometry, targets, recordings read back through rerun's own reader."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest

from handplan.errors import InputError
from handplan.viz import entities as E
from handplan.viz import geometry as G
from handplan.viz import open_recording, parse_target, trial_target
from handplan.viz.reading import read_summary
from handplan.viz.target import connect_url

PER_STEP = (E.FINGERS, E.MARKERS, E.OUTLINE, E.HEADING, E.CENTRE, E.REFERENCE, E.PREDICTED, E.UNCERTAINTY,
            *E.LOAD, *E.POSITION, *E.COMMAND, *E.POSITION_REFERENCE, E.TRACKING_ERROR, E.P_FAIL, E.COMPUTE_MS,
            *E.ACTUATOR_ANGLE)
#: values predicted one step earlier exist from the second step on
FROM_SECOND_STEP = (E.PREDICTION_ERROR, *E.POSITION_PREDICTED, *E.LOAD_PREDICTED)


@pytest.fixture(autouse=True)
def no_display(monkeypatch):
    """Tests run as on a headless machine, whatever the developer's session has."""
    monkeypatch.setattr("sys.platform", "linux")
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)


@pytest.fixture(scope="module")
def sim_rows():
    from handplan.hardware.sim_hand import SimHand

    hand = SimHand("cyl35", "blue", seed=0)
    assert hand.grasp()
    rows, phis = [], []
    for k in range(60):
        rows.append(hand.observe())
        phis.append(hand.sim.phi.copy())
        hand.apply((-1, 1) if k < 30 else (1, -1))
    return np.array(rows), np.array(phis), hand


# ---------------------------------------------------------------------------- geometry

def test_fingers_drawn_from_markers_match_the_simulated_links(sim_rows):
    _, _, hand = sim_rows
    row = hand.observe()[None]
    poly = G.finger_polylines(row, hand.params)[0]
    for i, (prox, dist) in enumerate(hand.sim.links):
        fp = hand.params.fingers[i]
        assert np.allclose(poly[i, 1], prox.local_to_world((0.0, fp.proximal_length)), atol=1e-3)
        assert np.allclose(poly[i, 2], dist.local_to_world((0.0, fp.distal_length)), atol=1e-3)
    assert np.allclose(G.marker_points(row)[0], hand.sim.markers() * 1000.0)


def test_outline_placed_at_pose_and_missing_markers_give_nan():
    from handplan.sim.hand_params import load_hand
    from handplan.objects import get_object

    sq = G.drawing_outline(get_object("sqr30"))
    assert np.allclose(sq[0], sq[-1])  # closed
    placed = G.outlines_at(sq, np.array([[10.0, 90.0, math.pi / 2]]))[0]
    assert np.allclose(placed[:-1].mean(axis=0), (10, 90))
    assert np.allclose(np.ptp(placed, axis=0), [30, 30])
    turned = G.outlines_at(np.array([[1.0, 0.0]]), np.array([[0.0, 0.0, math.pi / 2]]))[0, 0]
    assert np.allclose(turned, [0.0, 1.0])
    circle = G.drawing_outline(get_object("cyl35"))
    assert len(circle) == G.OUTLINE_VERTICES + 1
    assert np.allclose(np.hypot(*circle.T), 17.5)
    row = np.full((1, 13), np.nan)
    assert np.isnan(G.finger_polylines(row, load_hand("blue"))[0, 0, 1]).all()


def test_tree_edges_and_coverage():
    pos = np.array([[0, 0], [1, 0], [2, 0], [1, 1]], float)
    seg, ok = G.tree_edges(pos, np.array([-1, 0, 1, 0]), np.array([True, True, False, True]))
    assert seg.shape == (3, 2, 2) and ok.tolist() == [True, False, True]
    assert np.allclose(seg[1], [[1, 0], [2, 0]])
    assert len(G.tree_edges(pos, np.array([-1, 0, 1, 0]), np.ones(4, bool), limit=2)[0]) == 2
    cells, counts = G.coverage(np.array([[0.1, 0.1], [0.5, 0.4], [3.0, 0.1], [np.nan, 1.0]]), cell=2.0)
    assert sorted(counts.tolist()) == [1, 2] and np.allclose(cells[np.argmax(counts)], [1.0, 1.0])


# ---------------------------------------------------------------------------- targets

def test_targets(tmp_path):
    t = parse_target(str(tmp_path / "sub" / "run.rrd"))
    assert t.kind == "file" and t.path.parent.is_dir()
    assert connect_url(None) == "rerun+http://127.0.0.1:9876/proxy"
    assert connect_url("10.0.0.2:9000") == "rerun+http://10.0.0.2:9000/proxy"
    assert connect_url("9100") == "rerun+http://127.0.0.1:9100/proxy"
    assert connect_url("rerun+http://host:1/proxy") == "rerun+http://host:1/proxy"
    assert connect_url("rerun+https://host:1") == "rerun+https://host:1/proxy"
    for bad in ("run.txt", "", "connect=no such", "connect=host:99999", str(tmp_path)):
        with pytest.raises(InputError):
            parse_target(bad)
    with pytest.raises(InputError, match="no display"):
        parse_target("spawn")
    assert trial_target("out/runs.rrd", "carrot 3") == "out/runs_carrot_3.rrd"
    assert trial_target("spawn", 3) == "spawn" and trial_target("connect=9100", 1) == "connect=9100"
    with pytest.raises(InputError):
        open_recording("nope.png")


# ---------------------------------------------------------------------------- a tracked run

def _scenario():
    from handplan.scenario import load_scenario

    return load_scenario("cyl35_pocket")


def _track(path, rows, phis, n=None, **kw):
    """Log rows as a tracker would; returns the recording's summary."""
    n = len(rows) if n is None else n
    with open_recording(str(path), name="track test", hand="blue", **kw) as rec:
        rec.log_scenario(_scenario())
        for k in range(n):
            r = rows[k % len(rows)]
            rec.log_step(k, r, action=(-1.0, 1.0), reference=(r[0] + 1.0, r[1]), predicted=r + 0.01,
                         predicted_std=np.full(13, 0.2), p_fail=0.02, compute_ms=0.8, actuators=phis[k % len(rows)])
        rec.log_event(n - 1, "goal reached")
        rec.log_tracked_path(rows[:n])
        return rec.summary()


def test_tracked_run_holds_the_documented_entities_with_one_entry_per_step(tmp_path, sim_rows):
    rows, phis, _ = sim_rows
    path = tmp_path / "track.rrd"
    summary = _track(path, rows, phis)
    assert summary["steps"] == 60 and summary["file"] == str(path)
    s = read_summary(path)
    assert s.has_blueprint and s.name == "track test" and s.application_id == "handplan"
    assert {E.STEP, E.WALL_TIME} <= s.timelines
    for entity in PER_STEP:
        assert s.steps(entity) == 60, entity
    for entity in FROM_SECOND_STEP:
        assert s.steps(entity) == 59, entity
    for entity in (E.PALM, E.OBSTACLES, E.GOAL, E.WORKSPACE, E.TRACKED):
        assert s.entities[entity].static and s.entities[entity].rows == 0, entity
    assert s.steps(E.EVENTS) == 1


def test_buffered_flushes_lose_no_step_and_keep_predictions_aligned(tmp_path, sim_rows, monkeypatch):
    from handplan.viz.recording import Recording

    rows, phis, _ = sim_rows
    monkeypatch.setattr(Recording, "FLUSH_STEPS", 7)  # many flushes, one ending mid-way
    path = tmp_path / "flushes.rrd"
    _track(path, rows, phis, n=100)
    s = read_summary(path)
    assert s.steps(E.CENTRE) == 100 and s.steps(E.PREDICTION_ERROR) == 99
    assert s.entities[E.CENTRE].rows == 100


def test_rerun_reader_sees_the_values_logged(tmp_path, sim_rows):
    """Read back with rerun's chunk reader directly, not through handplan."""
    from rerun.chunk import RrdReader

    rows, phis, _ = sim_rows
    path = tmp_path / "values.rrd"
    _track(path, rows, phis, n=20)
    got = {}
    for chunk in RrdReader(path).stream():
        if chunk.entity_path == "/" + E.LOAD[0] and not chunk.is_static:
            batch = chunk.to_record_batch()
            steps = batch.column(batch.schema.get_field_index(E.STEP)).to_pylist()
            scalar = [c for c in batch.schema.names if c.endswith("scalars")][0]
            values = batch.column(batch.schema.get_field_index(scalar)).to_pylist()
            got.update({k: v[0] for k, v in zip(steps, values)})
    assert sorted(got) == list(range(20))
    assert np.allclose([got[k] for k in range(20)], rows[:20, 11])


def test_predicted_trajectory_missing_values_and_two_recordings_at_once(tmp_path, sim_rows):
    rows, _, _ = sim_rows
    a, b = tmp_path / "a.rrd", tmp_path / "b.rrd"
    ra = open_recording(str(a), name="trial a", object="cyl35")
    rb = open_recording(str(b), name="trial b", object="cyl35")
    for k in range(10):
        horizon = np.repeat(rows[k][None, :2], 5, axis=0) + np.arange(5)[:, None]
        ra.log_step(k, rows[k], predicted=horizon)
        nan_row = rows[k].copy()
        nan_row[3:11] = np.nan  # no finger markers (a model that does not predict them)
        rb.log_step(k, nan_row if k % 2 else rows[k], action=None if k < 5 else (1, 1))
    ra.close()
    rb.close()
    rb.close()  # idempotent
    sa, sb = read_summary(a), read_summary(b)
    assert sa.name == "trial a" and sb.name == "trial b"
    assert sa.steps(E.PREDICTED_PATH) == 10 and sa.steps(E.PREDICTED) == 10 and sa.steps(E.PREDICTION_ERROR) == 9
    assert E.PREDICTED_PATH not in sb.entities
    assert sb.steps(E.FINGERS) == 5 and sb.steps(E.CENTRE) == 10 and sb.steps(E.COMMAND[0]) == 5


def test_plan_with_tree_and_replay(tmp_path):
    from handplan.planners import plan

    sc = _scenario()
    result = plan(sc, time=1.0, seed=0, handle_interrupt=False)
    assert result.tree is not None and len(result.tree) >= result.steps + 1
    assert np.all(result.tree.parent[1:] < np.arange(1, len(result.tree)))
    path = tmp_path / "plan.rrd"
    with open_recording(str(path), name="plan", kind="plan") as rec:
        rec.log_scenario(sc)
        rec.log_plan(result, replay=True)
    s = read_summary(path)
    assert s.entities[E.PLAN_PATH].static and s.entities[E.PLAN_TREE].static
    assert s.steps(E.OUTLINE) == result.steps + 1 and s.steps(E.COMMAND[0]) == result.steps


def test_connect_streams_to_a_listening_server_and_refuses_a_silent_port(sim_rows):
    import socket
    import uuid

    import rerun as rr

    rows, _, _ = sim_rows
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    with pytest.raises(InputError, match="no rerun viewer is listening"):
        parse_target(f"connect=127.0.0.1:{port}")
    with socket.socket() as silent:  # accepts connections, never answers: refused before the work
        silent.bind(("127.0.0.1", 0))
        silent.listen()
        start = time.perf_counter()
        with pytest.raises(InputError, match="does not answer as a rerun viewer"):
            parse_target(f"connect=127.0.0.1:{silent.getsockname()[1]}")
        assert time.perf_counter() - start < 10
    server = rr.RecordingStream("test server", recording_id=uuid.uuid4())
    server.serve_grpc(grpc_port=port)  # a rerun gRPC proxy, as a viewer runs one
    try:
        with open_recording(f"connect={port}", name="live", object="cyl35") as rec:
            for k in range(30):
                rec.log_step(k, rows[k])
            assert rec.summary()["url"] == f"rerun+http://127.0.0.1:{port}/proxy"
        assert rec.closed and rec.steps_logged == 30
    finally:
        server.disconnect()
