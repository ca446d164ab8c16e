"""RUM file formats: restricted unpickling, validation paths, raw episodes, classifier files."""

from __future__ import annotations

import builtins
import json
import os
import pickle
import pickletools
import re

import numpy as np
import pytest

from handplan.data.dataset import load_any
from handplan.data.rum import (
    RUM_DIR_ENV,
    RumName,
    load_pickle,
    parse_classifier_data,
    parse_raw_episodes,
    parse_rum_name,
    read_classifier_file,
    read_raw_episodes,
    read_validation_paths,
    resolve_rum_path,
    rum_search_dirs,
    split_hand,
    write_raw_episodes,
)
from handplan.data.transitions import Episode
from handplan.errors import InputError, UnsafePickleError

N_VALIDATION_FILES = 9


def _write_pickle(path, obj, protocol=2):
    with open(path, "wb") as f:
        pickle.dump(obj, f, protocol=protocol)
    return path


# ---------------------------------------------------------------------- real validation files

def test_every_shared_validation_file_reads(rum_dir):
    files = sorted(rum_dir.glob("testpaths_*_d_v0.pkl"))
    assert len(files) == N_VALIDATION_FILES
    for f in files:
        vp = read_validation_paths(f)
        assert len(vp) == 6 and len(vp.action_seqs) == 6
        for actions, states in zip(vp.action_seqs, vp.state_paths):
            assert actions.ndim == 2 and actions.shape[1] == 2
            assert states.ndim == 2 and states.shape[1] == 13
            assert 0 < len(states) <= len(actions)
        assert vp.object_name == re.match(r"testpaths_(.+)_d_v0\.pkl", f.name).group(1)
        assert len(vp.success) == 6 and all(type(s) is bool for s in vp.success)
        assert vp.source == str(f)


def test_red_hand_file(rum_dir):
    vp = read_validation_paths(rum_dir / "testpaths_cyl35_red_d_v0.pkl")
    assert vp.object_name == "cyl35_red"
    assert (vp.object, vp.hand) == ("cyl35", "red")
    assert read_validation_paths(rum_dir / "testpaths_cyl35_d_v0.pkl").hand == "blue"


def test_validation_paths_to_episodes(rum_dir):
    vp = read_validation_paths(rum_dir / "testpaths_cyl35_d_v0.pkl")
    episodes = vp.to_episodes()
    assert [ep.episode_number for ep in episodes] == list(range(6))
    for ep, states, actions, ok in zip(episodes, vp.state_paths, vp.action_seqs, vp.success):
        assert len(ep) == len(states) - 1
        np.testing.assert_array_equal(ep.next_states[:-1], ep.states[1:])
        np.testing.assert_array_equal(ep.actions, actions[: len(ep)])
        assert ep.failed is (not ok)


# ---------------------------------------------------------------------- file names

@pytest.mark.parametrize("name, expected", [
    ("testpaths_cyl35_d_v0.pkl", RumName("cyl35", "d", "blue", "testpaths", 0)),
    ("testpaths_cyl35_red_d_v0.pkl", RumName("cyl35", "d", "red", "testpaths", 0)),
    ("raw_t42_sqr30_c.obj", RumName("sqr30", "c", "blue", "raw", None)),
    ("classifier_data_t42_poly10_d.obj", RumName("poly10", "d", "blue", "classifier", None)),
    ("cyl35.npz", None),
])
def test_parse_rum_name(name, expected):
    got = parse_rum_name(f"/some/dir/{name}")
    assert got == expected
    if got:
        obj, mode, *_ = got
        assert (obj, mode) == (expected.object, expected.mode)


def test_parse_rum_name_action_mode():
    assert parse_rum_name("testpaths_cyl35_d_v0.pkl").action_mode == "discrete"
    assert parse_rum_name("raw_t42_cyl35_c.obj").action_mode == "continuous"


def test_split_hand():
    assert split_hand("cyl35_red") == ("cyl35", "red")
    assert split_hand("cyl35") == ("cyl35", "blue")
    assert split_hand("my_peg") == ("my_peg", "blue")


# ---------------------------------------------------------------------- restricted unpickler

class _SystemCall:
    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


class _EvalCall:
    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return (builtins.eval, (f"open({str(self.marker)!r}, 'w').write('ran')",))


@pytest.mark.parametrize("payload", [_SystemCall, _EvalCall])
@pytest.mark.parametrize("protocol", [0, 2, 5])
def test_malicious_pickle_is_refused_and_not_run(tmp_path, payload, protocol):
    marker = tmp_path / "was_run"
    # hidden among plain data, as a real attack would be
    path = _write_pickle(tmp_path / "evil.pkl", [np.zeros(3), {"x": payload(marker)}], protocol)
    with pytest.raises(UnsafePickleError) as exc:
        load_pickle(path)
    assert not marker.exists()
    msg = str(exc.value)
    assert str(path) in msg and "refused to load" in msg
    assert "RUM files may contain only arrays" in msg
    assert ("system" in msg) if payload is _SystemCall else ("eval" in msg)


def test_array_subclass_rebuild_is_refused(tmp_path):
    # numpy's _reconstruct (allowed) asked to build a dtype instead of an ndarray
    path = tmp_path / "sub.pkl"
    path.write_bytes(b"cnumpy.core.multiarray\n_reconstruct\n(cnumpy\ndtype\n(I0\ntS'b'\ntR.")
    with pytest.raises(UnsafePickleError, match="refused to rebuild"):
        load_pickle(path)


def test_masked_array_is_refused(tmp_path):
    path = _write_pickle(tmp_path / "ma.pkl", np.ma.masked_array([1.0, 2.0], mask=[0, 1]))
    with pytest.raises(UnsafePickleError, match="numpy.ma"):
        load_pickle(path)


@pytest.mark.parametrize("protocol", [0, 2, 4, 5])
def test_plain_data_loads(tmp_path, protocol):
    obj = {"a": np.arange(6.0).reshape(2, 3), "b": [np.float64(1.5), np.int64(2), 3, "s", b"raw", (1, 2)],
           "c": {1, 2}, "d": complex(1, 2), "e": np.array([True, False])}
    got = load_pickle(_write_pickle(tmp_path / "ok.pkl", obj, protocol))
    np.testing.assert_array_equal(got["a"], obj["a"])
    assert got["b"] == obj["b"] and got["c"] == {1, 2} and got["d"] == complex(1, 2)
    assert got["e"].dtype == bool


def test_truncated_pickle(tmp_path):
    data = pickle.dumps([np.zeros((50, 13)), np.ones((50, 2))], protocol=2)
    path = tmp_path / "cut.pkl"
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(InputError, match="not a RUM pickle") as exc:
        load_pickle(path)
    assert "cut.pkl" in str(exc.value)


def test_random_bytes(tmp_path):
    path = tmp_path / "noise.obj"
    path.write_bytes(np.random.default_rng(0).bytes(2000))
    with pytest.raises(InputError) as exc:
        load_pickle(path)
    assert "noise.obj" in str(exc.value)


def test_empty_and_missing_files(tmp_path):
    (tmp_path / "empty.pkl").write_bytes(b"")
    with pytest.raises(InputError, match="empty"):
        load_pickle(tmp_path / "empty.pkl")
    with pytest.raises(InputError, match="no such file") as exc:
        read_validation_paths(tmp_path / "missing.pkl")
    assert "missing.pkl" in str(exc.value)
    with pytest.raises(InputError, match="directory"):
        load_pickle(tmp_path)


# ---------------------------------------------------------------------- validation structure

def _paths(n_actions=(10, 8), n_states=(9, 5), cols=13):
    rng = np.random.default_rng(1)
    return [
        [rng.normal(size=(n, 2)) for n in n_actions],
        [rng.normal(size=(m, cols)) for m in n_states],
        "sqr30",
        [True, False],
    ]


def test_validation_structure_ok_with_trailing_columns(tmp_path):
    vp = read_validation_paths(_write_pickle(tmp_path / "v.pkl", _paths(cols=15)))
    assert vp.state_paths[0].shape == (9, 15)
    assert vp.success == [True, False]


@pytest.mark.parametrize("mutate, field, text", [
    (lambda p: p[:3], None, "got a list of length 3"),
    (lambda p: [p[0], p[1], 7, p[3]], "object_name", "expected a string"),
    (lambda p: [p[0], p[1][:1], p[2], p[3]], "state_paths", "expected 2 entries"),
    (lambda p: [[np.zeros((10, 3)), p[0][1]], p[1], p[2], p[3]], "action_seqs[0]", "expected shape (N, 2)"),
    (lambda p: [p[0], [np.zeros((9, 12)), p[1][1]], p[2], p[3]], "state_paths[0]", "expected shape (N, 13+)"),
    (lambda p: [p[0], [np.zeros((12, 13)), p[1][1]], p[2], p[3]], "state_paths[0]", "at most 11"),
    (lambda p: [p[0], p[1], p[2], [True, "yes"]], "success_flags[1]", "expected a bool"),
])
def test_validation_structure_errors(tmp_path, mutate, field, text):
    path = _write_pickle(tmp_path / "bad.pkl", mutate(_paths()))
    with pytest.raises(InputError) as exc:
        read_validation_paths(path)
    assert exc.value.source == str(path)
    assert exc.value.field == field
    assert text in str(exc.value)


# ---------------------------------------------------------------------- raw episodes

def _episode(n, cols, number, failed, seed=0):
    rng = np.random.default_rng(seed)
    states = rng.normal(size=(n + 1, cols))
    return Episode(states=states[:-1], actions=rng.choice([-1.0, 1.0], size=(n, 2)), next_states=states[1:],
                   time_stamps=np.arange(n) * 0.1 + 100.0, episode_number=number, failed=failed)


def test_raw_episodes_round_trip_14_columns(tmp_path):
    eps = [_episode(20, 14, 3, True, 1), _episode(7, 14, 5, False, 2)]
    eps[0].states[4, 13] = np.nan  # NaNs are kept as stored
    path = tmp_path / "raw_t42_cyl35_d.obj"
    write_raw_episodes(path, eps)
    got = read_raw_episodes(path)
    assert len(got) == 2
    for a, b in zip(eps, got):
        for name in ("states", "actions", "next_states", "time_stamps"):
            np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
        assert (a.episode_number, a.failed) == (b.episode_number, b.failed)
    assert got[0].states.shape == (20, 14)
    # numpy >= 2 names rewritten to the spelling Python 2 / numpy 1.x tools know
    names = {arg for op, arg, _ in pickletools.genops(path.read_bytes()) if op.name == "GLOBAL"}
    assert not any(n.startswith("numpy._core") for n in names)
    assert "numpy.core.multiarray _reconstruct" in names
    assert not list(tmp_path.glob(".*.tmp"))


def test_raw_episodes_without_failed_key_are_failures(tmp_path):
    ep = _episode(5, 13, 0, True)
    record = {"episode_number": 0, "time_stamps": ep.time_stamps, "states": ep.states,
              "actions": ep.actions, "next_states": ep.next_states}
    got = read_raw_episodes(_write_pickle(tmp_path / "raw_t42_x_d.obj", [record, dict(record, failed=False)]))
    assert [e.failed for e in got] == [True, False]


@pytest.mark.parametrize("change, field, text", [
    (lambda r: {k: v for k, v in r.items() if k != "actions"}, "episode[0]", "missing key(s) actions"),
    (lambda r: dict(r, actions=np.zeros((5, 3))), "episode[0].actions", "expected shape (N, 2)"),
    (lambda r: dict(r, next_states=np.zeros((4, 13))), "episode[0].next_states", "expected 5"),
    (lambda r: dict(r, failed="no"), "episode[0].failed", "expected a bool"),
])
def test_raw_episode_errors(tmp_path, change, field, text):
    ep = _episode(5, 13, 0, True)
    record = {"episode_number": 0, "time_stamps": ep.time_stamps, "states": ep.states,
              "actions": ep.actions, "next_states": ep.next_states}
    path = _write_pickle(tmp_path / "raw.obj", [change(record)])
    with pytest.raises(InputError) as exc:
        read_raw_episodes(path)
    assert exc.value.field == field and text in str(exc.value)


# ---------------------------------------------------------------------- classifier files

def _classifier_dict():
    rng = np.random.default_rng(3)
    return {"train_data": rng.normal(size=(40, 6)), "train_labels": rng.integers(0, 2, size=40),
            "test_data": rng.normal(size=(10, 6)), "test_labels": rng.integers(0, 2, size=(10, 1)),
            "test_action_seq": rng.choice([-1.0, 1.0], size=(30, 2))}


def test_classifier_file_round_trip(tmp_path):
    d = _classifier_dict()
    got = read_classifier_file(_write_pickle(tmp_path / "classifier_data_t42_cyl35_d.obj", d))
    np.testing.assert_array_equal(got.train_data, d["train_data"])
    np.testing.assert_array_equal(got.train_labels, d["train_labels"])
    assert got.test_labels.shape == (10,)
    assert got.test_action_seq.shape == (30, 2)


def test_classifier_file_errors(tmp_path):
    d = _classifier_dict()
    del d["test_labels"]
    with pytest.raises(InputError, match="missing key"):
        read_classifier_file(_write_pickle(tmp_path / "a.obj", d))
    d = dict(_classifier_dict(), train_labels=np.zeros(39))
    with pytest.raises(InputError, match=r"expected shape \(40,\)") as exc:
        read_classifier_file(_write_pickle(tmp_path / "b.obj", d))
    assert exc.value.field == "train_labels"


# ---------------------------------------------------------------------- odd but plain content

@pytest.mark.parametrize("parse, obj, field", [
    (parse_classifier_data, {"train_data": [[1.0, 2.0], [3.0]], "train_labels": [0, 1], "test_data": np.zeros((1, 2)),
                             "test_labels": [0], "test_action_seq": []}, "train_data"),
    (parse_raw_episodes, [{"episode_number": float("inf"), "time_stamps": np.zeros(2), "states": np.zeros((2, 13)),
                           "actions": np.zeros((2, 2)), "next_states": np.zeros((2, 13))}], "episode[0].episode_number"),
    (parse_raw_episodes, [{"episode_number": 10**30, "time_stamps": np.zeros(2), "states": np.zeros((2, 13)),
                           "actions": np.zeros((2, 2)), "next_states": np.zeros((2, 13))}], "episode[0].episode_number"),
    (parse_raw_episodes, [{"episode_number": 0, "time_stamps": np.zeros(2), "states": np.zeros((2, 13)) * 1j,
                           "actions": np.zeros((2, 2)), "next_states": np.zeros((2, 13))}], "episode[0].states"),
])
def test_odd_plain_content_is_an_input_error(parse, obj, field):
    with pytest.raises(InputError) as exc:
        parse(obj, "f.obj")
    assert exc.value.field == field


# ---------------------------------------------------------------------- locating bare names

def test_bare_name_is_found_in_the_rum_dir_env(tmp_path, monkeypatch):
    rum = tmp_path / "rum"
    rum.mkdir()
    _write_pickle(rum / "testpaths_sqr30_d_v0.pkl", _paths())
    work = tmp_path / "work"
    work.mkdir()
    monkeypatch.chdir(work)
    monkeypatch.setenv(RUM_DIR_ENV, str(rum))
    assert resolve_rum_path("testpaths_sqr30_d_v0.pkl") == rum / "testpaths_sqr30_d_v0.pkl"
    assert read_validation_paths("testpaths_sqr30_d_v0.pkl").object_name == "sqr30"
    assert load_any("testpaths_sqr30_d_v0.pkl").metadata["object"] == "sqr30"
    # a file of that name in the working folder wins; a path with a folder is never looked up
    _write_pickle(work / "testpaths_sqr30_d_v0.pkl", _paths(n_actions=(4,), n_states=(3,))[:2] + ["cyl30", [True]])
    assert read_validation_paths("testpaths_sqr30_d_v0.pkl").object_name == "cyl30"
    with pytest.raises(InputError, match=r"no such file \(expected a RUM pickle\)$"):
        read_validation_paths("sub/testpaths_cyl45_d_v0.pkl")


def test_bare_name_found_nowhere_says_where_it_looked(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv(RUM_DIR_ENV, str(tmp_path / "empty"))
    with pytest.raises(InputError) as err:
        load_any("testpaths_nothing_d_v0.pkl")
    msg = str(err.value)
    assert "\n" not in msg and msg.startswith("testpaths_nothing_d_v0.pkl")
    for d in rum_search_dirs():
        assert str(d) in msg
    assert str(tmp_path / "empty") in msg and "../shared/data/rum/validation" in msg


def test_cli_takes_a_bare_validation_name_from_any_folder(rum_dir, tmp_path, monkeypatch, capsys):
    from handplan import cli

    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv(RUM_DIR_ENV, str(rum_dir))
    assert cli.main(["data", "info", "testpaths_cyl35_d_v0.pkl", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["object"] == "cyl35"
    monkeypatch.setenv(RUM_DIR_ENV, str(tmp_path))
    assert cli.main(["data", "info", "testpaths_cyl99_d_v0.pkl"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "looked in" in err and str(tmp_path) in err
