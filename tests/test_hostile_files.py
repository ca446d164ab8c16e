"""Hostile and damaged files: pickles that build arrays from attacker bytes,
resource bombs, devices and FIFOs. Every reader must answer with one line
and exit 2: never a traceback, a hang or a crash."""

from __future__ import annotations

import os
import pickle
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from numpy._core import multiarray

from handplan.data.safe_pickle import PickleLimits, load_pickle
from handplan.errors import InputError, UnsafePickleError
from cli_runs import run_cli  # noqa: E402  (tests/ is on sys.path)
from model_files import damaged_copies, damaged_copy  # noqa: E402

REPO = Path(__file__).resolve().parents[1]


class _Reduce:
    """Pickles as whatever call `reduce` names: how a hostile file is written."""

    def __init__(self, *reduce):
        self.reduce = reduce

    def __reduce__(self):
        return self.reduce


def _paths_with(array) -> list:
    # a validation-paths structure whose first action sequence is `array`
    return [[array], [np.zeros((1, 13))], "cyl35", [True]]


def _write(path: Path, obj, protocol: int = 2) -> Path:
    path.write_bytes(pickle.dumps(obj, protocol=protocol))
    return path


def _array_state(shape, dtype, data):
    """`_reconstruct` + BUILD, as numpy pickles an array, with a chosen state."""
    return _Reduce(multiarray._reconstruct, (np.ndarray, (0,), b"b"), (1, shape, dtype, False, data))


def _plain_f8_dtype_with_state(state):
    """dtype('f8') whose BUILD state is `state` (numpy's dtype pickling, other state)."""
    return _Reduce(np.dtype, ("f8", False, True), state)


_POINTERS = b"\x41" * 16  # two "object pointers" an object array would dereference

HOSTILE = {
    # numpy.ndarray called directly: an object array over attacker bytes (SIGSEGV before)
    "ndarray_object": _paths_with(_Reduce(np.ndarray, ((1, 2), np.dtype("O"), _POINTERS))),
    "ndarray_float": _paths_with(_Reduce(np.ndarray, ((1, 2), np.dtype("f8"), _POINTERS))),
    "reconstruct_object": _paths_with(_array_state((1, 2), np.dtype("O"), _POINTERS)),
    "structured_object": _paths_with(_array_state((1, 2), np.dtype([("a", "O")]), _POINTERS)),
    "void": _paths_with(_array_state((1, 2), np.dtype("V8"), _POINTERS)),
    "string": _paths_with(_array_state((1, 2), np.dtype("U2"), b"\x00" * 16)),
    # a plain dtype whose BUILD state adds an object field
    "dtype_fields": _paths_with(_array_state((1, 2), _plain_f8_dtype_with_state(
        (3, "|", None, ("a",), {"a": (np.dtype("O"), 0)}, 8, 8, 63)), _POINTERS)),
    "dtype_elsize": _paths_with(_array_state((1, 2), _plain_f8_dtype_with_state(
        (3, "<", None, None, None, 4096, -1, 0)), _POINTERS)),
    "short_buffer": _paths_with(_array_state((100000, 2), np.dtype("f8"), _POINTERS)),
    "scalar_object": _paths_with(_Reduce(multiarray.scalar, (np.dtype("O"), 12345))),
    "frombuffer_object": _paths_with(_Reduce(np.frombuffer, (_POINTERS, np.dtype("O")))),
    "build_on_set": _paths_with(_Reduce(set, ([1],), {"x": 1})),
}


@pytest.mark.parametrize("name", sorted(HOSTILE))
def test_hostile_pickle_is_refused(tmp_path, name):
    path = _write(tmp_path / f"testpaths_{name}_d_v0.pkl", HOSTILE[name])
    with pytest.raises(InputError) as exc:
        load_pickle(path)
    msg = str(exc.value)
    assert str(path) in msg and "\n" not in msg


_ARRAY_STATE = (b"(I1\n(I2\ntcnumpy\ndtype\n(S'f8'\nI0\nI1\ntR(I3\nS'<'\nNNNI-1\nI-1\nI0\ntbI00\nS'"
                + b"\\x00" * 16 + b"'\ntb")
_ARRAY = b"cnumpy.core.multiarray\n_reconstruct\n(cnumpy\nndarray\n(I0\ntS'b'\ntRp0\n" + _ARRAY_STATE


def test_array_state_is_set_only_once(tmp_path):
    # a second BUILD on an array would free data a view of it may still use
    path = tmp_path / "once.pkl"
    path.write_bytes(_ARRAY + b".")
    np.testing.assert_array_equal(load_pickle(path), np.zeros(2))
    path.write_bytes(_ARRAY + b"0g0\n" + _ARRAY_STATE + b".")
    with pytest.raises(UnsafePickleError, match="refused to set the state"):
        load_pickle(path)


def _cli(*args, timeout=120) -> subprocess.CompletedProcess:
    """The command in a process of its own: for the files that could crash or hang a reader whose guard failed
    (the others run in-process, `run_cli`)."""
    env = dict(os.environ, PYTHONPATH=str(REPO), OMP_NUM_THREADS="1")
    return subprocess.run([sys.executable, "-m", "handplan.cli", *args], capture_output=True, text=True,
                          timeout=timeout, env=env, cwd=REPO)


def _assert_one_line_refusal(proc, path: Path) -> None:
    assert proc.returncode == 2, (proc.returncode, proc.stderr[-2000:])  # negative: killed by a signal
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and str(path) in lines[0], proc.stderr[-2000:]


@pytest.fixture(scope="module")
def sim_model_file(tmp_path_factory) -> Path:
    from handplan.dynamics import SimModel

    path = tmp_path_factory.mktemp("model") / "sim.npz"
    SimModel().save(path)
    return path


@pytest.mark.parametrize("command", ["data", "train", "evaluate", "classify", "collect", "view"])
def test_cli_readers_refuse_an_object_array_pickle(tmp_path, command, sim_model_file, capsys):
    path = _write(tmp_path / "testpaths_cyl35_d_v0.pkl", HOSTILE["ndarray_object"])
    argv = {
        "data": ["data", "info", str(path)],
        "train": ["train", "nn", "--data", str(path), "--out", str(tmp_path / "m.npz")],
        "evaluate": ["evaluate", "--model", str(sim_model_file), "--paths", str(path)],
        "classify": ["classify", "--data", str(path)],
        "collect": ["collect", "--object", "cyl35", "--replay", str(path), "--out", str(tmp_path / "d.npz")],
        "view": ["view", "--paths", str(path), "--out", str(tmp_path / "v.rrd")],
    }[command]
    proc = run_cli(capsys, *argv)  # refused in Python before any array is built: in this process
    _assert_one_line_refusal(proc, path)
    assert "refused dtype object" in proc.stderr


@pytest.mark.parametrize("name", ["reconstruct_object", "dtype_fields", "short_buffer"])
def test_data_info_refuses_hostile_arrays(tmp_path, name):
    path = _write(tmp_path / f"testpaths_{name}_d_v0.pkl", HOSTILE[name])
    _assert_one_line_refusal(_cli("data", "info", str(path)), path)


def test_real_files_load_as_numpy_loads_them(rum_dir):
    for f in sorted(rum_dir.glob("testpaths_*.pkl")):
        ours = load_pickle(f)
        ref = pickle.loads(f.read_bytes(), encoding="latin1")  # noqa: S301 - the shared reference data
        assert len(ours) == len(ref) == 4
        assert ours[2] == ref[2] and ours[3] == ref[3]
        for mine, theirs in zip(ours[0] + ours[1], ref[0] + ref[1]):
            assert mine.dtype == theirs.dtype and mine.shape == theirs.shape
            np.testing.assert_array_equal(mine, theirs)


@pytest.mark.parametrize("protocol", [0, 2, 4, 5])
def test_plain_arrays_of_every_kind_round_trip(tmp_path, protocol):
    arrays = [(np.arange(24) % 5).astype(dt).reshape(2, 3, 4) for dt in ("?", "i1", "u2", ">i4", "<u8", "f4", ">f8", "c16")]
    arrays.append(np.asfortranarray(arrays[-2]))
    obj = [arrays, arrays[0], np.float32(2.5), np.int64(-3)]
    got = load_pickle(_write(tmp_path / "kinds.pkl", obj, protocol))
    ref = pickle.loads(pickle.dumps(obj, protocol=protocol))  # noqa: S301 - our own data
    for mine, theirs in zip(got[0], ref[0]):
        assert mine.dtype == theirs.dtype and mine.flags.f_contiguous == theirs.flags.f_contiguous
        np.testing.assert_array_equal(mine, theirs)
        assert mine.flags.writeable
    assert got[1] is got[0][0]  # a shared array stays shared
    assert got[2] == np.float32(2.5) and type(got[2]) is np.float32 and got[3] == -3


# ---------------------------------------------------------------------- pickle bombs

def test_memo_bomb_is_refused_quickly(tmp_path):
    # 330 KB: one 30,000-float row referenced 30,000 times is a 7 GB array to float_matrix
    row = np.zeros(30_000)
    path = _write(tmp_path / "testpaths_bomb_d_v0.pkl", [[row] * 30_000, [np.zeros((1, 13))], "x", [True]])
    assert path.stat().st_size < 400_000
    start = time.perf_counter()
    with pytest.raises(InputError, match="shared references are expanded"):
        load_pickle(path)
    assert time.perf_counter() - start < 10


def test_repeated_buffer_bomb_is_refused(tmp_path):
    # one 1 MB byte string rebuilt into an array 500 times: 500 MB from a 1 MB file
    raw = np.zeros(131_072).tobytes()
    arrays = [_array_state((131_072,), np.dtype("f8"), raw) for _ in range(500)]
    path = _write(tmp_path / "buffers.pkl", arrays)
    assert path.stat().st_size < 2_000_000
    with pytest.raises(InputError, match="builds more than"):
        load_pickle(path)


def test_opcode_count_is_bounded(tmp_path):
    path = _write(tmp_path / "many.pkl", [[] for _ in range(2000)])
    load_pickle(path)
    with pytest.raises(InputError, match="more than 1,000 objects"):
        load_pickle(path, PickleLimits(max_opcodes=1000))


@pytest.mark.parametrize("payload, match", [
    (b"\x80\x02]" + b"\x85" * 100_000 + b".", "nested deeper"),  # a tuple in a tuple ... 100,000 deep
    (b"\x80\x02]q\x00h\x00a.", "nested deeper"),  # a list that contains itself
    (b"\x80\x02c__builtin__\nbytes\nJ\x00\x00\x00\x7f\x85R.", "refused bytes"),  # bytes(2 GB)
    (b"\x80\x05\x96" + (1 << 40).to_bytes(8, "little") + b".", "truncated"),  # BYTEARRAY8 of 1 TB
    (b"\x80\x02cnumpy\ndtype\nX\x0b\x00\x00\x00U1000000000\x85R.", "refused dtype"),
    (b"\x80\x02cnumpy.core.multiarray\n_reconstruct\ncnumpy\nndarray\n(J\xff\xff\xff\x7fJ\xff\xff\xff\x7f"
     b"tC\x01b\x87R.", "builds more than"),  # an empty array of 2^62 elements
])
def test_small_pickle_bombs(tmp_path, payload, match):
    path = tmp_path / "bomb.pkl"
    path.write_bytes(payload)
    with pytest.raises(InputError, match=match) as exc:
        load_pickle(path)
    assert len(str(exc.value)) < 400


def test_truncated_and_bit_flipped_real_file(rum_dir, tmp_path):
    data = (rum_dir / "testpaths_cyl35_d_v0.pkl").read_bytes()
    rng = np.random.default_rng(0)
    path = tmp_path / "testpaths_cyl35_d_v0.pkl"
    from handplan.data.rum import read_validation_paths

    for damaged in damaged_copies(data, rng, 60, truncated=lambda trial: trial % 2 == 1, flips=3):
        path.write_bytes(damaged)
        try:
            read_validation_paths(path)
        except InputError as exc:
            assert "\n" not in str(exc) and len(str(exc)) < 400


# ---------------------------------------------------------------------- YAML bombs

_LAUGHS = "a: &a [lol, lol, lol, lol, lol, lol, lol, lol, lol]\n" + "".join(
    f"{chr(98 + i)}: &{chr(98 + i)} [{', '.join([f'*{chr(97 + i)}'] * 9)}]\n" for i in range(8))


def test_yaml_alias_bomb_is_refused_quickly():
    from handplan.yamlfile import YAMLLimitError, load_yaml

    assert len(_LAUGHS) < 600
    start = time.perf_counter()
    with pytest.raises(YAMLLimitError, match="aliases are expanded"):
        load_yaml(_LAUGHS)
    assert time.perf_counter() - start < 5


@pytest.mark.parametrize("text, match", [
    ("a: &a [1, *a]", "inside the node it names"),
    ("[" * 200 + "]" * 200, "nested more than"),
    ("x: " + "9" * 6000, "cannot be read"),
    ("when: 2020-13-45", "cannot be read"),
])
def test_yaml_bounds(text, match):
    from handplan.yamlfile import YAMLLimitError, load_yaml

    with pytest.raises(YAMLLimitError, match=match):
        load_yaml(text)


def test_yaml_plain_documents_and_small_aliases_load():
    from handplan.yamlfile import load_yaml

    assert load_yaml("base: &b {mass: 1.5}\nred: {<<: *b, name: red}\nlist: [*b, *b]") == {
        "base": {"mass": 1.5}, "red": {"mass": 1.5, "name": "red"}, "list": [{"mass": 1.5}] * 2}


def test_a_large_value_in_a_scenario_gives_a_short_message(tmp_path):
    from handplan.scenario import load_scenario

    # four levels of nine aliases (6,561 leaves, under the node bound) where the object name belongs
    levels = [line.split(": ", 1)[1] for line in _LAUGHS.splitlines()[:4]]
    text = (REPO / "scenarios" / "cyl35_slot_left.yaml").read_text()
    assert "\nobject: cyl35\n" in text
    path = tmp_path / "big_value.yaml"
    path.write_text(text.replace("\nobject: cyl35\n", f"\nobject: [{', '.join(levels)}]\n"))
    start = time.perf_counter()
    with pytest.raises(InputError) as exc:
        load_scenario(path)
    assert exc.value.field == "object" and len(exc.value.problem) <= 300 and "\n" not in str(exc.value)
    assert time.perf_counter() - start < 10


@pytest.mark.parametrize("command, filename", [
    (["plan", "{}", "--time", "1"], "scenario.yaml"),
    (["collect", "--object", "{}", "--transitions", "10", "--out", "{out}"], "object.yaml"),
    (["collect", "--object", "cyl35", "--hand", "{}", "--transitions", "10", "--out", "{out}"], "hand.yaml"),
])
def test_cli_yaml_readers_refuse_an_alias_bomb(tmp_path, command, filename):
    path = tmp_path / filename
    path.write_text(_LAUGHS)
    argv = [a.replace("{}", str(path)).replace("{out}", str(tmp_path / "out.npz")) for a in command]
    proc = _cli(*argv, timeout=60)
    _assert_one_line_refusal(proc, path)
    assert "aliases are expanded" in proc.stderr or "not valid YAML" in proc.stderr


# ---------------------------------------------------------------------- devices, FIFOs, huge files

@pytest.mark.parametrize("argv", [
    ["data", "info", "{}"],
    ["plan", "{}"],
    ["evaluate", "--model", "{}", "--paths", "{}"],
])
def test_cli_refuses_devices(argv):
    proc = _cli(*[a.replace("{}", "/dev/zero") for a in argv], timeout=60)
    _assert_one_line_refusal(proc, Path("/dev/zero"))
    assert "character device" in proc.stderr


def test_readers_refuse_a_fifo_without_waiting(tmp_path):
    from handplan.data import load_any
    from handplan.dynamics.loading import load_model
    from handplan.scenario import load_scenario

    fifo = tmp_path / "pipe"
    os.mkfifo(fifo)
    for read in (load_any, load_pickle, load_model, load_scenario):
        with pytest.raises(InputError, match="FIFO"):
            read(fifo)


def test_oversized_files_are_refused_before_reading(tmp_path):
    from handplan.files import MAX_DATA_BYTES, MAX_TEXT_BYTES
    from handplan.scenario import load_scenario

    big = tmp_path / "big.pkl"
    with open(big, "wb") as f:
        f.truncate(MAX_DATA_BYTES + 1)  # sparse: no disk used
    with pytest.raises(InputError, match="larger than"):
        load_pickle(big)
    scenario = tmp_path / "big.yaml"
    with open(scenario, "wb") as f:
        f.truncate(MAX_TEXT_BYTES + 1)
    with pytest.raises(InputError, match="larger than"):
        load_scenario(scenario)


# ---------------------------------------------------------------------- model files given to the CLI

@pytest.mark.parametrize("command", ["plan", "track", "evaluate"])
def test_cli_refuses_a_damaged_model(tmp_path, sim_model_file, rum_dir, command, capsys):
    path = damaged_copy(sim_model_file, tmp_path / "damaged_model.npz", lambda h, a: h.pop("hand"))
    scenario = REPO / "scenarios" / "cyl35_slot_left.yaml"
    argv = {
        "plan": ["plan", str(scenario), "--model", str(path), "--time", "1"],
        "track": ["track", str(scenario), "--model", str(path), "--controller", "open-loop"],
        "evaluate": ["evaluate", "--model", str(path), "--paths", str(rum_dir / "testpaths_cyl35_d_v0.pkl")],
    }[command]
    proc = run_cli(capsys, *argv)
    _assert_one_line_refusal(proc, path)
    assert "hand: expected hand parameters" in proc.stderr


def test_cli_says_a_model_directory_is_a_directory(tmp_path, capsys):
    proc = run_cli(capsys, "evaluate", "--model", tmp_path, "--paths", tmp_path)
    _assert_one_line_refusal(proc, tmp_path)
    assert "is a directory" in proc.stderr


# ---------------------------------------------------------------------- .npz members declaring huge shapes

def _npz_with_declared_shape(path: Path, members: dict[str, np.ndarray], name: str, shape: tuple) -> Path:
    """An .npz of `members` whose member `name` declares `shape` in its .npy
    header but holds the original (small) data."""
    import io
    import zipfile

    with zipfile.ZipFile(path, "w") as zf:
        for key, arr in members.items():
            buf = io.BytesIO()
            np.lib.format.write_array(buf, np.asarray(arr), allow_pickle=False)
            data = buf.getvalue()
            if key == name:
                header = {"descr": np.lib.format.dtype_to_descr(arr.dtype), "fortran_order": False, "shape": shape}
                head = io.BytesIO()
                np.lib.format.write_array_header_1_0(head, header)
                data = head.getvalue() + data[len(data) - arr.nbytes:]
            zf.writestr(f"{key}.npy", data)
    return path


def test_npz_member_declaring_a_huge_shape_is_refused_before_allocating(tmp_path, sim_model_file):
    from handplan.data import Dataset
    from handplan.dynamics.loading import load_model

    with np.load(sim_model_file) as npz:
        members = {k: npz[k] for k in npz.files}
    members["extra"] = np.zeros(4)
    path = _npz_with_declared_shape(tmp_path / "model.npz", members, "extra", (1 << 40, 1 << 20))
    with pytest.raises(InputError, match=r"extra: declares shape \(1099511627776, 1048576\)"):
        load_model(path)
    dataset = {"metadata": np.array('{"version": 1}'), "states": np.zeros((2, 13)), "actions": np.zeros((2, 2)),
               "next_states": np.zeros((2, 13)), "failed": np.zeros(2, bool), "episode": np.zeros(2, int)}
    path = _npz_with_declared_shape(tmp_path / "data.npz", dataset, "states", (1 << 45, 13))
    with pytest.raises(InputError, match="states: declares shape"):
        Dataset.load(path)
    proc = _cli("data", "info", str(path))
    _assert_one_line_refusal(proc, path)


def test_dataset_files_truncated_or_bit_flipped(tmp_path):
    from handplan.data import Dataset, load_any

    rng = np.random.default_rng(2)
    n = 300
    good = Dataset(states=rng.normal(size=(n, 13)), actions=rng.normal(size=(n, 2)),
                   next_states=rng.normal(size=(n, 13)), failed=np.zeros(n, bool), episode=np.repeat(np.arange(3), 100),
                   metadata={"object": "cyl35"})
    good.save(tmp_path / "good.npz")
    data = (tmp_path / "good.npz").read_bytes()
    path = tmp_path / "fuzzed.npz"
    for damaged in damaged_copies(data, rng, 80, truncated=lambda trial: trial % 4 == 0, flips=2):
        path.write_bytes(damaged)
        try:
            load_any(path)
        except InputError as exc:
            assert "\n" not in str(exc) and len(str(exc)) < 500


def test_npz_member_with_a_garbled_header(tmp_path):
    import io
    import zipfile

    from handplan.dynamics.loading import load_model

    buf = io.BytesIO()
    np.lib.format.write_array(buf, np.zeros(3))
    data = bytearray(buf.getvalue())
    data[data.index(b"(3,)")] = ord("[")  # an unclosed bracket: numpy's header tokenizer fails
    path = tmp_path / "garbled.npz"
    with zipfile.ZipFile(path, "w") as zf:
        zf.writestr("__header__.npy", bytes(data))
    with pytest.raises(InputError, match="__header__: not a readable array"):
        load_model(path)


def test_plan_and_classifier_data_readers_refuse_fifos_and_deep_json(tmp_path):
    from handplan.failure.labels import load_labelled
    from handplan.planners import load_plan

    deep = tmp_path / "plan.json"
    deep.write_text("[" * 100_000 + "]" * 100_000)
    with pytest.raises(InputError, match="nested too deeply"):
        load_plan(deep)
    fifo = tmp_path / "data"
    os.mkfifo(fifo)
    with pytest.raises(InputError, match="FIFO"):
        load_labelled(fifo)


# ---------------------------------------------------------------------- hostile plan files

def _plan_text(**fields) -> str:
    """A valid 3-step plan file's JSON with `fields` replaced; a value "RAW:text" is written as bare JSON text."""
    import json

    from handplan.planners.plan_file import Plan

    states = np.zeros((4, 13))
    states[:, :2] = [[30.5, 103.8], [30.6, 103.0], [30.6, 102.0], [30.6, 101.0]]
    d = Plan(scenario="cyl35_pocket", object="cyl35", hand="blue", model="sim", planner="rrt", states=states,
             actions=np.ones((3, 2)), durations=np.full(3, 0.1), exact=True, solve_time=0.5,
             predicted_goal_error_mm=1.0, path_length_mm=2.8, p_fail=np.full(3, 0.01),
             goal={"position": [30.5, 97.0], "tolerance": 2.0},
             segments=[{"first": 0, "steps": 3, "mode": "action"}]).to_dict()
    raw = {}
    for key, value in fields.items():
        if isinstance(value, str) and value.startswith("RAW:"):
            raw[f'"@{key}@"'] = value[4:]
            value = f"@{key}@"
        d[key] = value
    text = json.dumps(d).replace('"RAW:1e999"', "1e999")  # an infinite number inside a list
    for placeholder, value in raw.items():
        text = text.replace(placeholder, value)
    return text


HOSTILE_PLAN_FIELDS = {
    "seed string": ("seed", "abc"),
    "seed 1e999": ("seed", "RAW:1e999"),
    "seed 5000 digits": (None, "RAW:" + "9" * 5000),
    "seed list": ("seed", [1, 2]),
    "seed negative": ("seed", -1),
    "solve_time string": ("solve_time", "fast"),
    "solve_time infinite": ("solve_time", "RAW:-1e999"),
    "goal string": ("goal", "north"),
    "goal position": ("goal.position", {"position": ["a", 1], "tolerance": 2.0}),
    "stats list": ("stats", [1, 2]),
    "segments": ("segments[0]", [{"first": "zero", "steps": 3}]),
    "durations strings": ("durations", ["a", "b", "c"]),
    "durations nested": ("durations", [[0.1], [0.1], [0.1]]),
    "durations negative": ("durations", [0.1, -0.1, 0.1]),
    "p_fail above 1": ("p_fail", [0.1, 2.0, 0.1]),
    "p_fail nested": ("p_fail", [[0.1, 0.2]]),
    "error string": ("predicted_goal_error_mm", "small"),
    "length 1e999": ("path_length_mm", "RAW:1e999"),
    "angle error list": ("predicted_goal_angle_error", [0.1]),
    "exact string": ("exact", "no"),
    "states infinite": ("states", [[0.0] * 13, ["RAW:1e999"] + [0.0] * 12, [0.0] * 13, [0.0] * 13]),
}


@pytest.mark.parametrize("name", sorted(HOSTILE_PLAN_FIELDS))
def test_hostile_plan_fields_are_refused_in_one_line(tmp_path, capsys, name):
    from handplan.cli import main

    field, value = HOSTILE_PLAN_FIELDS[name]
    key = "seed" if field is None else field.split(".")[0].split("[")[0]
    path = tmp_path / "plan.json"
    path.write_text(_plan_text(**{key: value}))
    assert main(["track", "cyl35_pocket", "--plan", str(path)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and str(path) in err, err
    assert (field or "digits") in err, err


def test_a_valid_plan_file_still_loads(tmp_path):
    from handplan.planners import load_plan

    path = tmp_path / "plan.json"
    path.write_text(_plan_text())
    plan = load_plan(path)
    assert plan.steps == 3 and plan.seed == 0 and plan.goal["tolerance"] == 2.0
    path.write_text(_plan_text(durations=None, p_fail=None, segments=None, stats=None, goal=None))
    assert load_plan(path).duration == pytest.approx(0.3)


# ---------------------------------------------------------------------- dataset metadata

def test_dataset_metadata_with_a_5000_digit_integer(tmp_path, capsys):
    from handplan.cli import main
    from handplan.data.dataset import Dataset

    path = tmp_path / "big.npz"
    n = 3
    Dataset(states=np.zeros((n, 13)), actions=np.zeros((n, 2)), next_states=np.zeros((n, 13)),
            failed=np.zeros(n, bool), episode=np.zeros(n, int), metadata={"object": "cyl35"}).save(path)
    arrays = dict(np.load(path))
    arrays["metadata"] = np.array('{"version": 1, "object": "cyl35", "seed": ' + "9" * 5000 + "}")
    np.savez(path, **arrays)
    for argv in (["data", "info", str(path)], ["train", "knn", "--data", str(path), "--out", str(tmp_path / "m.npz")]):
        assert main(argv) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and "metadata" in err and "digits" in err, err
