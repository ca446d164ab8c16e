"""handplan's .npz dataset, load_any, and the transition helpers."""

from __future__ import annotations

import json
import pickle
import zipfile

import numpy as np
import pytest

from handplan.data import (
    Dataset,
    Episode,
    default_features,
    drop_nan_transitions,
    fail_labels,
    initial_state_context,
    load_any,
    read_validation_paths,
    select_features,
    write_raw_episodes,
)
from handplan.errors import InputError

META = {"object": "cyl35", "hand": {"name": "blue", "finger_stiffness": 1.5}, "action_mode": "discrete",
        "strategy": "naive", "seed": np.int64(7), "note": "free extra"}


def _episode(n, number, failed, seed, cols=13):
    rng = np.random.default_rng(seed)
    states = rng.normal(size=(n + 1, cols))
    states[:, 0] = rng.uniform(-40, 90, n + 1)
    states[:, 1] = rng.uniform(70, 120, n + 1)
    return Episode(states=states[:-1], actions=rng.choice([-1.0, 1.0], size=(n, 2)), next_states=states[1:],
                   time_stamps=None, episode_number=number, failed=failed)


def make_dataset(lengths=(5, 3, 4), failed=(True, True, False), metadata=None, first_id=0):
    eps = [_episode(n, first_id + i, f, seed=first_id + i) for i, (n, f) in enumerate(zip(lengths, failed))]
    return Dataset.from_episodes(eps, dict(META if metadata is None else metadata))


def _raw_npz(path, **overrides):
    ds = make_dataset()
    arrays = {"states": ds.states, "actions": ds.actions, "next_states": ds.next_states,
              "failed": ds.failed, "episode": ds.episode,
              "metadata": np.array(json.dumps({"version": 1, "object": "cyl35"}))}
    arrays.update(overrides)
    np.savez(path, **{k: v for k, v in arrays.items() if v is not None})
    return path


# ---------------------------------------------------------------------- building

def test_from_episodes_layout():
    ds = make_dataset()
    assert len(ds) == 12 and ds.n_episodes == 3
    assert ds.states.shape == (12, 13) and ds.actions.shape == (12, 2)
    assert ds.failed.dtype == bool and ds.episode.dtype == np.int64
    np.testing.assert_array_equal(np.flatnonzero(ds.failed), [4, 7])
    np.testing.assert_array_equal(ds.episode, [0] * 5 + [1] * 3 + [2] * 4)


def test_from_episodes_cuts_trailing_columns_and_renumbers_duplicates():
    eps = [_episode(3, 9, False, 0, cols=14), _episode(2, 9, True, 1, cols=14)]
    ds = Dataset.from_episodes(eps)
    assert ds.states.shape == (5, 13)
    np.testing.assert_array_equal(ds.episode, [0, 0, 0, 1, 1])


def test_episodes_round_trip():
    ds = make_dataset()
    eps = list(ds.episodes())
    assert [len(e) for e in eps] == [5, 3, 4]
    assert [e.failed for e in eps] == [True, True, False]
    again = Dataset.from_episodes(eps, ds.metadata)
    for name in ("states", "actions", "next_states", "failed", "episode"):
        np.testing.assert_array_equal(getattr(again, name), getattr(ds, name))


def test_constructor_rejects_inconsistent_rows():
    ds = make_dataset()
    failed = ds.failed.copy()
    failed[1] = True  # a drop mid-episode
    with pytest.raises(InputError, match="not the last of episode 0") as exc:
        Dataset(ds.states, ds.actions, ds.next_states, failed, ds.episode)
    assert exc.value.field == "failed"
    episode = ds.episode.copy()
    episode[-1] = 0  # episode 0 in two blocks
    with pytest.raises(InputError, match="contiguous") as exc:
        Dataset(ds.states, ds.actions, ds.next_states, np.zeros(len(ds), bool), episode)
    with pytest.raises(InputError, match="action_mode"):
        Dataset(ds.states, ds.actions, ds.next_states, ds.failed, ds.episode, {"action_mode": "fast"})


def test_concatenate_renumbers_episodes():
    a = make_dataset()
    b = make_dataset(lengths=(2, 6), failed=(False, True), metadata=dict(META, strategy="shoot"))
    ds = Dataset.concatenate([a, b])
    assert len(ds) == len(a) + len(b)
    np.testing.assert_array_equal(np.unique(ds.episode), [0, 1, 2, 3, 4])
    assert ds.n_episodes == 5 and ds.failed.sum() == 3
    assert ds.metadata["object"] == "cyl35" and ds.metadata["strategy"] is None
    assert [p["strategy"] for p in ds.metadata["parts"]] == ["naive", "shoot"]
    with pytest.raises(InputError):
        Dataset.concatenate([])


# ---------------------------------------------------------------------- files

def test_save_load_round_trip(tmp_path):
    ds = make_dataset()
    path = tmp_path / "sub" / "cyl35.npz"
    ds.save(path)
    got = Dataset.load(path)
    for name in ("states", "actions", "next_states", "failed", "episode"):
        np.testing.assert_array_equal(getattr(got, name), getattr(ds, name))
        assert getattr(got, name).dtype == getattr(ds, name).dtype
    assert got.metadata["hand"] == META["hand"]
    assert got.metadata["seed"] == 7 and got.metadata["note"] == "free extra"
    assert got.metadata["version"] == 1 and got.metadata["created"]
    assert (got.metadata["object"], got.metadata["action_mode"], got.metadata["strategy"]) == ("cyl35", "discrete", "naive")
    # plain arrays only: readable with pickles forbidden, metadata a 0-d unicode array
    with np.load(path, allow_pickle=False) as npz:
        assert npz["metadata"].shape == () and npz["metadata"].dtype.kind == "U"
    assert [p.name for p in path.parent.iterdir()] == ["cyl35.npz"]


def test_save_rejects_unserialisable_metadata(tmp_path):
    ds = make_dataset(metadata=dict(META, extra=object()))
    with pytest.raises(InputError, match="JSON") as exc:
        ds.save(tmp_path / "x.npz")
    assert exc.value.field == "metadata"
    assert not (tmp_path / "x.npz").exists()


@pytest.mark.parametrize("existing", [False, True])
def test_failed_save_leaves_nothing_half_written(tmp_path, monkeypatch, existing):
    path = tmp_path / "d.npz"
    if existing:
        make_dataset(lengths=(2,), failed=(False,)).save(path)
    before = path.read_bytes() if existing else None

    def broken_savez(file, **arrays):
        file.write(b"PK\x03\x04 half an archive")
        raise OSError("disk full")

    monkeypatch.setattr(np, "savez", broken_savez)
    with pytest.raises(OSError, match="disk full"):
        make_dataset().save(path)
    if existing:
        assert path.read_bytes() == before
    else:
        assert not path.exists()
    assert [p.name for p in tmp_path.iterdir()] == (["d.npz"] if existing else [])


@pytest.mark.parametrize("name, value, text", [
    ("states", np.zeros((12, 12)), "expected shape (N, 13), got (12, 12)"),
    ("actions", np.zeros((11, 2)), "expected shape (12, 2)"),
    ("next_states", np.zeros(12), "expected shape (12, 13)"),
    ("failed", np.zeros(12, dtype=float), "expected booleans"),
    ("episode", np.zeros((12, 1), dtype=np.int64), "expected shape (12,)"),
    ("episode", np.zeros(12), "expected integers"),
])
def test_load_wrong_arrays_names_the_array(tmp_path, name, value, text):
    path = _raw_npz(tmp_path / "bad.npz", **{name: value})
    with pytest.raises(InputError) as exc:
        Dataset.load(path)
    assert exc.value.source == str(path) and exc.value.field == name
    assert text in str(exc.value)


def test_load_missing_array(tmp_path):
    path = _raw_npz(tmp_path / "m.npz", next_states=None)
    with pytest.raises(InputError, match="missing array") as exc:
        Dataset.load(path)
    assert exc.value.field == "next_states"


def test_load_refuses_pickled_arrays(tmp_path):
    path = _raw_npz(tmp_path / "obj.npz", actions=np.array([{"a": 1}] * 12, dtype=object))
    with pytest.raises(InputError, match="pickled objects") as exc:
        Dataset.load(path)
    assert exc.value.field == "actions"


@pytest.mark.parametrize("version, text", [(2, "newer"), ("1", "format version"), (None, "format version")])
def test_load_version_check(tmp_path, version, text):
    meta = {"object": "cyl35"} if version is None else {"version": version}
    path = _raw_npz(tmp_path / "v.npz", metadata=np.array(json.dumps(meta)))
    with pytest.raises(InputError, match=text):
        Dataset.load(path)


def test_not_a_handplan_dataset(tmp_path):
    np.savez(tmp_path / "other.npz", a=np.zeros(3))
    with pytest.raises(InputError, match="not a handplan dataset"):
        Dataset.load(tmp_path / "other.npz")
    with zipfile.ZipFile(tmp_path / "plain.zip", "w") as z:
        z.writestr("readme.txt", "hello")
    with pytest.raises(InputError, match="not a handplan dataset"):
        Dataset.load(tmp_path / "plain.zip")
    (tmp_path / "text.npz").write_text("just text")
    for loader in (Dataset.load, load_any):
        with pytest.raises(InputError, match="not a handplan dataset"):
            loader(tmp_path / "text.npz")
    np.save(tmp_path / "one.npy", np.zeros(3))
    with pytest.raises(InputError, match="single .npy"):
        load_any(tmp_path / "one.npy")
    with pytest.raises(InputError, match="no such file"):
        Dataset.load(tmp_path / "missing.npz")


# ---------------------------------------------------------------------- load_any

def test_load_any_validation_paths(rum_dir):
    path = rum_dir / "testpaths_cyl35_red_d_v0.pkl"
    vp = read_validation_paths(path)
    ds = load_any(path)
    assert len(ds) == sum(len(s) - 1 for s in vp.state_paths)
    assert ds.n_episodes == 6 and int(ds.failed.sum()) == vp.success.count(False)
    assert ds.metadata["object"] == "cyl35" and ds.metadata["hand"] == {"name": "red"}
    assert ds.metadata["action_mode"] == "discrete"
    np.testing.assert_array_equal(ds.states[0], vp.state_paths[0][0])
    np.testing.assert_array_equal(ds.next_states[0], vp.state_paths[0][1])
    np.testing.assert_array_equal(ds.actions[0], vp.action_seqs[0][0])


def test_load_any_npz_and_raw(tmp_path):
    ds = make_dataset()
    ds.save(tmp_path / "d.npz")
    assert len(load_any(tmp_path / "d.npz")) == len(ds)
    raw = tmp_path / "raw_t42_sqr30_red_d.obj"
    write_raw_episodes(raw, [_episode(6, 0, True, 0, cols=14), _episode(4, 1, False, 1, cols=14)])
    got = load_any(raw)
    assert len(got) == 10 and got.states.shape == (10, 13)
    assert got.metadata["object"] == "sqr30" and got.metadata["hand"] == {"name": "red"}
    np.testing.assert_array_equal(np.flatnonzero(got.failed), [5])


def test_load_any_rejects_other_pickles(tmp_path):
    with open(tmp_path / "classifier_data_t42_cyl35_d.obj", "wb") as f:
        pickle.dump({"train_data": np.zeros((2, 2))}, f, protocol=2)
    with pytest.raises(InputError, match="failure-classifier"):
        load_any(tmp_path / "classifier_data_t42_cyl35_d.obj")
    with open(tmp_path / "ints.pkl", "wb") as f:
        pickle.dump([1, 2, 3], f)
    with pytest.raises(InputError, match="unrecognised content"):
        load_any(tmp_path / "ints.pkl")


# ---------------------------------------------------------------------- summary

def test_summary():
    ds = make_dataset()
    ds.states[0, 0] = np.nan  # lost marker: ignored by the extents
    s = ds.summary()
    assert (s["transitions"], s["episodes"], s["failures"]) == (12, 3, 2)
    assert s["failure_rate"] == pytest.approx(2 / 12)
    assert s["mean_episode_length"] == pytest.approx(4.0)
    both = np.concatenate([ds.states, ds.next_states])
    assert s["x_min"] == pytest.approx(np.nanmin(both[:, 0]))
    assert s["load2_max"] == pytest.approx(np.nanmax(both[:, 12]))
    assert s["nan_rows"] == 1
    assert (s["object"], s["hand"], s["action_mode"], s["strategy"]) == ("cyl35", "blue", "discrete", "naive")
    json.dumps(s)  # plain types only


def test_summary_of_empty_dataset():
    s = Dataset.from_episodes([]).summary()
    assert s["transitions"] == 0 and s["failure_rate"] is None and s["x_min"] is None


# ---------------------------------------------------------------------- transitions helpers

def test_fail_labels_k_before():
    ds = make_dataset(lengths=(5, 2, 4), failed=(True, True, False))
    np.testing.assert_array_equal(fail_labels(ds), ds.failed)
    k2 = fail_labels(ds, k_before=2)
    # episode 0: rows 2..4; episode 1 (rows 5, 6): clipped at its own start
    np.testing.assert_array_equal(np.flatnonzero(k2), [2, 3, 4, 5, 6])
    assert not ds.failed[2]  # the dataset itself is untouched
    with pytest.raises(InputError):
        fail_labels(ds, k_before=-1)


def test_initial_state_context():
    ds = make_dataset()
    ctx = initial_state_context(ds)
    assert ctx.shape == ds.states.shape
    np.testing.assert_array_equal(ctx[:5], np.repeat(ds.states[:1], 5, axis=0))
    np.testing.assert_array_equal(ctx[5:8], np.repeat(ds.states[5:6], 3, axis=0))
    np.testing.assert_array_equal(ctx[8:], np.repeat(ds.states[8:9], 4, axis=0))


def test_select_features():
    ds = make_dataset()
    got = select_features(ds.states, ["x", "y", "load1", "load2"])
    np.testing.assert_array_equal(got, ds.states[:, [0, 1, 11, 12]])
    with pytest.raises(InputError) as exc:
        select_features(ds.states, ["x", "speed"])
    assert exc.value.field == "speed" and "load1" in str(exc.value) and "angle" in str(exc.value)


def test_default_features():
    assert default_features(circular=True) == ["x", "y", "load1", "load2"]
    assert set(default_features(circular=False)) == {"x", "y", "angle", "load1", "load2"}


def test_drop_nan_transitions():
    ds = make_dataset()
    ds.states[1, 5] = np.nan      # finger marker lost
    ds.next_states[7, 0] = np.nan  # object lost on episode 1's failing row
    cleaned, n = drop_nan_transitions(ds, ["x", "y", "load1", "load2"])
    assert n == 1 and len(cleaned) == 11
    assert cleaned.failed.sum() == 1  # the dropped row carried a failure
    cleaned, n = drop_nan_transitions(ds)
    assert n == 2 and len(cleaned) == 10
    same, n = drop_nan_transitions(make_dataset())
    assert n == 0

    ep = _episode(4, 0, True, 0)
    ep.next_states[3, 1] = np.nan
    cleaned_ep, n = drop_nan_transitions(ep)
    assert n == 1 and len(cleaned_ep) == 3 and not cleaned_ep.failed
