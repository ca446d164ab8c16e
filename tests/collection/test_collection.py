"""Autonomous collection: valid datasets, determinism, strategies, interrupted runs."""

import json
import shutil
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from handplan.cli import main
from handplan.collection.sim import CollectionConfig, collect, run_episode
from handplan.data.dataset import Dataset
from handplan.layout import DISCRETE_ACTIONS


def small(**kw):
    base = dict(object="cyl35", transitions=600, seed=7, max_episode_steps=150)
    base.update(kw)
    return CollectionConfig(**base)


def test_collection_writes_a_valid_dataset(tmp_path):
    out = tmp_path / "d" / "cyl35.npz"
    data = collect(small(), out)
    loaded = Dataset.load(out)
    assert len(loaded.states) == 600 and loaded.states.shape == (600, 13)
    np.testing.assert_array_equal(loaded.next_states, data.next_states)
    assert loaded.metadata["object"] == "cyl35" and loaded.metadata["strategy"] == "naive"
    assert loaded.metadata["hand"]["name"] == "blue"
    # consecutive rows of an episode chain: next state of k is the state of k+1
    same = loaded.episode[1:] == loaded.episode[:-1]
    np.testing.assert_allclose(loaded.next_states[:-1][same], loaded.states[1:][same])
    assert set(map(tuple, loaded.actions)) <= set(map(tuple, DISCRETE_ACTIONS))
    assert not (out.parent / "cyl35.npz.partial").exists()


def test_same_seed_same_data_whatever_the_workers(tmp_path):
    a = collect(small(), tmp_path / "a.npz")
    b = collect(small(), tmp_path / "b.npz", workers=2)
    c = collect(small(seed=8), tmp_path / "c.npz")
    np.testing.assert_array_equal(a.states, b.states)
    np.testing.assert_array_equal(a.actions, b.actions)
    assert not np.array_equal(a.actions[:50], c.actions[:50])


def test_continuous_actions_and_shooting():
    cont = run_episode(small(actions="continuous"), 0)
    assert np.all(np.abs(cont.actions) <= 1.5) and len(np.unique(cont.actions, axis=0)) > 5
    config = small(strategy="shoot", max_episode_steps=600)
    pushes = 0
    for index in range(6):
        ep = run_episode(config, index)
        first = ep.actions[0]
        held = np.argmax(np.any(ep.actions != first, axis=1)) or len(ep)
        if tuple(first) in {(-1.0, 1.0), (1.0, -1.0)} and held >= min(100, len(ep)):
            pushes += 1
            assert abs(ep.next_states[min(held, len(ep)) - 1, 0] - ep.states[0, 0]) > 5  # it went far
    assert 1 <= pushes <= 5  # about half the episodes start with a push


def test_episodes_end_on_failure_and_are_labelled(tmp_path):
    data = collect(small(transitions=3000, max_episode_steps=1500), tmp_path / "f.npz")
    assert data.failed.sum() >= 1
    for e in np.unique(data.episode):
        rows = np.flatnonzero(data.episode == e)
        assert not data.failed[rows[:-1]].any()  # only the last transition of an episode fails


def _cli(args):
    return subprocess.run([sys.executable, "-m", "handplan.cli", *args], capture_output=True, text=True)


def test_resume_after_a_killed_run_gives_the_uninterrupted_data(tmp_path):
    args = ["collect", "--object", "cyl35", "--transitions", "4000", "--seed", "3",
            "--max-episode-steps", "200", "--chunk", "400"]
    whole = tmp_path / "whole.npz"
    assert main(args + ["--out", str(whole)]) == 0

    out = tmp_path / "cut.npz"
    proc = subprocess.Popen([sys.executable, "-m", "handplan.cli", *args, "--out", str(out)])
    partial = tmp_path / "cut.npz.partial"
    deadline = time.time() + 60
    while time.time() < deadline and len(list(partial.glob("chunk_*.npz"))) < 2:
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert not out.exists()
    assert len(list(partial.glob("chunk_*.npz"))) >= 2

    refused = _cli(args + ["--out", str(out)])
    assert refused.returncode == 2 and "--resume" in refused.stderr
    assert main(args + ["--out", str(out), "--resume"]) == 0
    a, b = Dataset.load(whole), Dataset.load(out)
    np.testing.assert_array_equal(a.states, b.states)
    np.testing.assert_array_equal(a.episode, b.episode)
    assert not partial.exists()


@pytest.mark.parametrize(
    "args, needle",
    [
        (["--object", "cyl99"], "unknown object 'cyl99'"),
        (["--transitions", "-5"], "--transitions"),
        (["--hand", "green"], "unknown hand 'green'"),
        (["--workers", "0"], "--workers"),
        (["--workers", "100000"], "at most"),
        (["--max-episode-steps", "1000000000"], "[1, 100000]"),
    ],
)
def test_bad_collect_input_exits_2_with_one_line(tmp_path, capsys, args, needle):
    base = {"--object": "cyl35", "--transitions": "100", "--out": str(tmp_path / "x.npz")}
    for flag, value in zip(args[::2], args[1::2]):
        base[flag] = value
    argv = ["collect"] + [t for kv in base.items() for t in kv]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert needle in err and len(err.splitlines()) == 1
    assert not (tmp_path / "x.npz").exists()


def test_malformed_hand_file_exits_2(tmp_path, capsys):
    hand = tmp_path / "hand.yaml"
    hand.write_text("finger: {stiffness: soft}\n")
    assert main(["collect", "--object", "cyl35", "--hand", str(hand), "--transitions", "10",
                 "--out", str(tmp_path / "x.npz")]) == 2
    err = capsys.readouterr().err
    assert str(hand) in err and "finger.stiffness" in err


def test_collect_json_summary(tmp_path, capsys):
    assert main(["collect", "--object", "tri50", "--transitions", "200", "--json",
                 "--out", str(tmp_path / "t.npz")]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["transitions"] == 200 and summary["object"] == "tri50"


def test_a_hand_that_cannot_hold_stops_the_run_and_names_the_hand(tmp_path, capsys):
    """Grasps that keep failing end the run (not an endless retry) with the hand file and fields named."""
    hand = tmp_path / "wide.yaml"
    hand.write_text("name: wide\nbase_separation: 300\n")  # the fingers cannot reach the object
    out = tmp_path / "x.npz"
    assert main(["collect", "--object", "cyl35", "--hand", str(hand), "--transitions", "100",
                 "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1
    assert str(hand) in err and "cannot hold cyl35" in err and "base_separation" in err
    assert "start.grasp.seed" not in err
    assert not out.exists() and not (tmp_path / "x.npz.partial").exists()


# --- resume trusts nothing in the chunk folder ----------------------------------------------------


@pytest.fixture(scope="module")
def interrupted_run(tmp_path_factory):
    """The chunk folder of a run stopped (as by Ctrl-C) once 350 of its 600 transitions were in."""
    out = tmp_path_factory.mktemp("interrupted") / "cut.npz"

    def stop(done, total):
        if done >= 350:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        collect(small(max_episode_steps=60), out, chunk_transitions=100, progress=stop)
    partial = out.with_name(out.name + ".partial")
    assert len(list(partial.glob("chunk_*.npz"))) >= 3
    return partial


def _interrupted(tmp_path, partial):
    """A copy of the interrupted run in `tmp_path`: its out path and chunk folder."""
    out = tmp_path / "cut.npz"
    shutil.copytree(partial, out.with_name(out.name + ".partial"))
    return out, out.with_name(out.name + ".partial")


def _rewrite_metadata(chunk, **changes):
    """The chunk with its metadata JSON text edited (values given as JSON text)."""
    with np.load(chunk) as z:
        arrays = {k: z[k] for k in z.files}
    meta = json.loads(str(arrays["metadata"]))
    text = json.dumps(meta)
    for key, value in changes.items():
        text = text.replace(f'"{key}": {json.dumps(meta[key])}', f'"{key}": {value}')
    arrays["metadata"] = np.array(text)
    np.savez(chunk, **arrays)


def _resume_error(out, capsys) -> str:
    assert main(["collect", "--object", "cyl35", "--transitions", "600", "--seed", "7", "--max-episode-steps", "60",
                 "--chunk", "100", "--out", str(out), "--resume"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "Traceback" not in err, err
    assert not out.exists()
    return err


def test_a_resume_continues_the_interrupted_run_with_nothing_repeated(tmp_path, interrupted_run):
    out, partial = _interrupted(tmp_path, interrupted_run)
    whole = collect(small(max_episode_steps=60), tmp_path / "whole.npz")
    resumed = collect(small(max_episode_steps=60), out, resume=True, chunk_transitions=100)
    np.testing.assert_array_equal(resumed.states, whole.states)
    np.testing.assert_array_equal(resumed.episode, whole.episode)
    assert not partial.exists()


@pytest.mark.parametrize("tamper, field", [
    ("copy", "chunk"),  # a chunk copied in as the next one
    ("sim_dataset", "run_id"),  # another collection's dataset dropped in as a chunk
    ("negative_next", "next_index"),
    ("next_abc", "next_index"), ("next_null", "next_index"), ("next_1e400", "next_index"),
    ("gap", None),  # chunk 1 missing
    ("other_run", "run_id"),
])
def test_resume_refuses_a_chunk_that_is_not_the_next_of_this_run_naming_it(tmp_path, capsys, interrupted_run,
                                                                           tamper, field):
    out, partial = _interrupted(tmp_path, interrupted_run)
    chunks = sorted(partial.glob("chunk_*.npz"))
    bad = partial / f"chunk_{len(chunks):05d}.npz"
    if tamper == "copy":
        shutil.copy(chunks[-1], bad)
    elif tamper == "sim_dataset":
        collect(small(transitions=50, seed=1), tmp_path / "other.npz")
        shutil.copy(tmp_path / "other.npz", bad)
    elif tamper == "negative_next":
        bad = chunks[0]
        _rewrite_metadata(bad, next_index="-3")
    elif tamper.startswith("next_"):
        bad = chunks[-1]
        _rewrite_metadata(bad, next_index={"abc": '"abc"', "null": "null", "1e400": "1e400"}[tamper[5:]])
    elif tamper == "gap":
        chunks[1].unlink()
        bad = chunks[2]
    elif tamper == "other_run":
        bad = chunks[-1]
        _rewrite_metadata(bad, run_id='"' + "0" * 32 + '"')
    err = _resume_error(out, capsys)
    assert bad.name in err and (field is None or field in err), err
    assert bad.exists() and len(list(partial.glob("chunk_*.npz"))) >= 1  # nothing on disk was touched


@pytest.mark.parametrize("damage", ["garbage", "binary", "folder", "long_integer", "deep", "next_index", "empty",
                                    "no_run_id"])
def test_a_damaged_run_file_is_a_one_line_error(tmp_path, capsys, interrupted_run, damage):
    out, partial = _interrupted(tmp_path, interrupted_run)
    run_file = partial / "run.json"
    saved = json.loads(run_file.read_text())
    if damage == "folder":
        run_file.unlink()
        run_file.mkdir()
    else:
        run_file.write_bytes({
            "garbage": b"{not json at all", "binary": b"\xff\xfe\x00\x81" * 10, "long_integer": b"1" * 5000,
            "deep": b"[" * 100_000 + b"]" * 100_000, "empty": b"",
            "next_index": json.dumps(dict(saved, next_index="abc")).encode(),
            "no_run_id": json.dumps({k: v for k, v in saved.items() if k != "run_id"}).encode(),
        }[damage])
    err = _resume_error(out, capsys)
    assert "run.json" in err, err
