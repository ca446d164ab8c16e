"""RUM dataset files: validation paths, raw episodes, failure-classifier data.

The RUM files are pickles, and pickles are code: everything here reads them
through `handplan.data.safe_pickle`, which rebuilds numpy arrays and scalars
of plain numeric dtypes and plain Python data (numbers, strings, lists,
tuples, dicts, sets), refuses any other class or callable with
`UnsafePickleError` and bounds what a file may expand to. The shared files
are Python 2 pickles, read with `encoding="latin1"`.

File kinds (`parse_rum_name` guesses them from the name):

- `testpaths_<obj>[_<hand>]_<d|c>_v<k>.pkl`: `[action_seqs, state_paths,
  object_name, success_flags]` -> `ValidationPaths`
- `raw_t42_<obj>[_<hand>]_<d|c>.obj`: list of episode dicts -> `list[Episode]`
- `classifier_data_t42_<obj>[_<hand>]_d.obj`: dict of train/test arrays ->
  `ClassifierData`

Readers keep NaN (markers lost by the tracker) and unknown trailing state
columns exactly as stored; use `transitions.drop_nan_transitions` to clean.

A bare file name (`testpaths_cyl35_d_v0.pkl`, no folder) that is not in the
working folder is looked up where the RUM files live (`resolve_rum_path`):
`$HANDPLAN_RUM_DIR`, then `../shared/data/rum/validation` from the working
folder and from the source checkout.
"""

from __future__ import annotations

import os
import pickle
import pickletools
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple, Sequence

import numpy as np

from handplan.data import safe_pickle
from handplan.data.safe_pickle import RestrictedUnpickler
from handplan.data.transitions import Episode, float_matrix, real_array
from handplan.errors import InputError, short_repr
from handplan.layout import ACTION_DIM, CONTROL_PERIOD, STATE_DIM
from handplan.outputs import atomic_write

__all__ = [
    "RestrictedUnpickler", "load_pickle", "ValidationPaths", "read_validation_paths",
    "parse_validation_paths", "write_validation_paths", "read_raw_episodes", "parse_raw_episodes", "write_raw_episodes",
    "ClassifierData", "read_classifier_file", "parse_classifier_data", "RumName",
    "parse_rum_name", "split_hand", "rum_kind", "HANDS",
    "resolve_rum_path", "rum_search_dirs", "RUM_DIR_ENV",
]

#: hand names a RUM object name or file name may end with; no suffix is the blue hand
HANDS = ("blue", "red")
DEFAULT_HAND = "blue"

#: environment variable naming the folder of the RUM files
RUM_DIR_ENV = "HANDPLAN_RUM_DIR"
#: where the RUM validation files sit beside a checkout
_SHARED_RUM = Path("..", "shared", "data", "rum", "validation")


# --------------------------------------------------------------------------- locating

def rum_search_dirs() -> list[Path]:
    """The folders a bare RUM file name is looked up in, in order:
    `$HANDPLAN_RUM_DIR`, `../shared/data/rum/validation` from the working
    folder, then the same from the source checkout holding this package."""
    dirs = []
    env = os.environ.get(RUM_DIR_ENV)
    if env:
        dirs.append(Path(env).expanduser())
    dirs.append(_SHARED_RUM)
    checkout = Path(__file__).resolve().parents[2]
    dirs.append(checkout / _SHARED_RUM)
    return dirs


def resolve_rum_path(path) -> Path:
    """The file `path` names. A path that exists, or one with a folder in it,
    is taken as given; a bare name that is not in the working folder is looked
    up in `rum_search_dirs()`. A bare name found nowhere raises `InputError`
    listing where it looked."""
    p = Path(path).expanduser()
    if p.exists() or len(p.parts) != 1:
        return p
    dirs = rum_search_dirs()
    for d in dirs:
        if (d / p).is_file():
            return d / p
    looked = ", ".join([".", *map(str, dirs)])
    raise InputError(str(path), None, f"no such file (looked in {looked}; ${RUM_DIR_ENV} names the RUM files' folder)")


def load_pickle(path) -> Any:
    """`safe_pickle.load_pickle` of the file `path` names; a bare file name is
    located with `resolve_rum_path`."""
    return safe_pickle.load_pickle(resolve_rum_path(path))


# --------------------------------------------------------------------------- names

class RumName(NamedTuple):
    """What a RUM file name says: `testpaths_cyl35_red_d_v0.pkl` ->
    object "cyl35", mode "d", hand "red", kind "testpaths", version 0."""

    object: str
    mode: str  # "d" discrete or "c" continuous actions
    hand: str
    kind: str  # "testpaths" | "raw" | "classifier"
    version: int | None = None

    @property
    def action_mode(self) -> str:
        return "discrete" if self.mode == "d" else "continuous"


_NAME_RE = re.compile(
    r"^(?P<kind>testpaths|raw_t42|classifier_data_t42)_(?P<object>.+?)"
    r"_(?P<mode>[dc])(?:_v(?P<version>\d+))?\.(?:pkl|obj)$"
)
_KINDS = {"testpaths": "testpaths", "raw_t42": "raw", "classifier_data_t42": "classifier"}


def split_hand(object_name: str) -> tuple[str, str]:
    """RUM object name -> (object, hand): "cyl35_red" -> ("cyl35", "red");
    a name without a hand suffix is the blue hand."""
    base, _, suffix = object_name.rpartition("_")
    if base and suffix in HANDS:
        return base, suffix
    return object_name, DEFAULT_HAND


def parse_rum_name(path) -> RumName | None:
    """Guess object, action mode, hand and kind from a RUM file name; None if
    the name does not follow the RUM pattern."""
    m = _NAME_RE.match(Path(path).name)
    if not m:
        return None
    obj, hand = split_hand(m["object"])
    version = int(m["version"]) if m["version"] is not None else None
    return RumName(obj, m["mode"], hand, _KINDS[m["kind"]], version)


# --------------------------------------------------------------------------- validation paths

@dataclass
class ValidationPaths:
    """Recorded real-hand paths: `len(self)` paths, path i being

    action_seqs[i]: (N_i, 2) float, the actions sent
    state_paths[i]: (M_i, D) float, D >= 13, the states seen, M_i <= N_i + 1
                    (usually N_i - 1; shorter where the object dropped)
    success[i]:     False where the object dropped before the path ended
    object_name:    as stored, e.g. "cyl35" or "cyl35_red" (see `split_hand`)
    """

    action_seqs: list[np.ndarray]
    state_paths: list[np.ndarray]
    object_name: str
    success: list[bool]
    source: str = "<memory>"

    def __len__(self) -> int:
        return len(self.state_paths)

    @property
    def object(self) -> str:
        return split_hand(self.object_name)[0]

    @property
    def hand(self) -> str:
        return split_hand(self.object_name)[1]

    def to_episodes(self) -> list[Episode]:
        """Path i as an episode: transitions (state_paths[i][k], action_seqs[i][k])
        -> state_paths[i][k+1], k < M_i - 1; a path that did not succeed ends
        with its failing transition."""
        episodes = []
        for i, (actions, states) in enumerate(zip(self.action_seqs, self.state_paths)):
            n = max(len(states) - 1, 0)
            episodes.append(Episode(
                states=states[:n], actions=actions[:n], next_states=states[1:n + 1],
                time_stamps=np.arange(n) * CONTROL_PERIOD, episode_number=i,
                failed=not self.success[i] and n > 0,
            ))
        return episodes


def read_validation_paths(path) -> ValidationPaths:
    """Read a `testpaths_*.pkl` file (see `ValidationPaths`)."""
    return parse_validation_paths(load_pickle(path), str(path))


def parse_validation_paths(obj: Any, source: str) -> ValidationPaths:
    """Check an unpickled `[action_seqs, state_paths, object_name, success_flags]`."""
    if not isinstance(obj, (list, tuple)) or len(obj) != 4:
        got = f"a {type(obj).__name__} of length {len(obj)}" if isinstance(obj, (list, tuple)) else f"a {type(obj).__name__}"
        raise InputError(source, None, f"expected [action_seqs, state_paths, object_name, success_flags], got {got}")
    action_seqs, state_paths, object_name, success = obj
    for field, value in (("action_seqs", action_seqs), ("state_paths", state_paths), ("success_flags", success)):
        if not isinstance(value, (list, tuple)):
            raise InputError(source, field, f"expected a list, got {type(value).__name__}")
    if isinstance(object_name, bytes):
        object_name = object_name.decode("latin1")
    if not isinstance(object_name, str):
        raise InputError(source, "object_name", f"expected a string, got {type(object_name).__name__}")
    n_paths = len(action_seqs)
    for field, value in (("state_paths", state_paths), ("success_flags", success)):
        if len(value) != n_paths:
            raise InputError(source, field, f"expected {n_paths} entries (one per action sequence), got {len(value)}")

    actions_out, states_out, flags = [], [], []
    for i in range(n_paths):
        actions = float_matrix(action_seqs[i], source, f"action_seqs[{i}]", cols=ACTION_DIM)
        states = float_matrix(state_paths[i], source, f"state_paths[{i}]", min_cols=STATE_DIM)
        if len(states) > len(actions) + 1:
            raise InputError(source, f"state_paths[{i}]",
                             f"has {len(states)} states for {len(actions)} actions; expected at most {len(actions) + 1}")
        flag = success[i]
        if isinstance(flag, (bool, np.bool_)) or (isinstance(flag, (int, np.integer)) and flag in (0, 1)):
            flags.append(bool(flag))
        else:
            raise InputError(source, f"success_flags[{i}]", f"expected a bool, got {short_repr(flag)}")
        actions_out.append(actions)
        states_out.append(states)
    return ValidationPaths(actions_out, states_out, object_name, flags, source)


# --------------------------------------------------------------------------- raw episodes

_EPISODE_KEYS = ("episode_number", "time_stamps", "states", "actions", "next_states")


def read_raw_episodes(path) -> list[Episode]:
    """Read a `raw_t42_*.obj` file: a pickled list of episode dicts.

    RUM collected each episode until the object dropped, so an episode is
    `failed` unless its dict carries an explicit boolean `failed` key (which
    `write_raw_episodes` writes).
    """
    return parse_raw_episodes(load_pickle(path), str(path))


def parse_raw_episodes(obj: Any, source: str) -> list[Episode]:
    """Check an unpickled list of episode dicts and build `Episode`s."""
    if not isinstance(obj, (list, tuple)):
        raise InputError(source, None, f"expected a list of episode dicts, got {type(obj).__name__}")
    episodes = []
    for i, d in enumerate(obj):
        where = f"episode[{i}]"
        if not isinstance(d, dict):
            raise InputError(source, where, f"expected a dict with keys {', '.join(_EPISODE_KEYS)}, got {type(d).__name__}")
        missing = [k for k in _EPISODE_KEYS if k not in d]
        if missing:
            raise InputError(source, where, f"missing key(s) {', '.join(missing)}")
        failed = d.get("failed", True)
        if not isinstance(failed, (bool, np.bool_)):
            raise InputError(source, f"{where}.failed", f"expected a bool, got {short_repr(failed)}")
        states = float_matrix(d["states"], source, f"{where}.states", min_cols=STATE_DIM)
        n = len(states)
        fields = {
            "next_states": float_matrix(d["next_states"], source, f"{where}.next_states", min_cols=STATE_DIM),
            "actions": float_matrix(d["actions"], source, f"{where}.actions", cols=ACTION_DIM),
        }
        try:
            fields["time_stamps"] = real_array(d["time_stamps"]).reshape(-1)
        except (TypeError, ValueError):
            raise InputError(source, f"{where}.time_stamps", "expected a numeric array of shape (N,)") from None
        for key, arr in fields.items():
            if len(arr) != n:
                raise InputError(source, f"{where}.{key}", f"has {len(arr)} rows, expected {n} (one per state)")
        try:
            number = int(d["episode_number"])
            if not -2**63 <= number < 2**63:
                raise OverflowError
        except (TypeError, ValueError, OverflowError):
            raise InputError(source, f"{where}.episode_number",
                             f"expected an integer, got {short_repr(d['episode_number'])}") from None
        episodes.append(Episode(states=states, episode_number=number, failed=bool(failed), **fields))
    return episodes


def write_raw_episodes(path, episodes: Sequence[Episode]) -> None:
    """Write episodes in the RUM raw layout (pickle protocol 2 of a list of
    dicts of numpy arrays, plus a boolean `failed` key), atomically.

    numpy's own names are written in their numpy 1.x spelling
    (`numpy.core.multiarray`), so the Python 2 RUM tools can read the file.
    """
    records = [
        {
            "episode_number": int(ep.episode_number),
            "time_stamps": np.asarray(ep.time_stamps, dtype=float),
            "states": np.asarray(ep.states, dtype=float),
            "actions": np.asarray(ep.actions, dtype=float),
            "next_states": np.asarray(ep.next_states, dtype=float),
            "failed": bool(ep.failed),
        }
        for ep in episodes
    ]
    data = _legacy_numpy_names(pickle.dumps(records, protocol=2))
    atomic_write(path, lambda f: f.write(data))


def write_validation_paths(path, episodes: Sequence[Episode], object_name: str) -> None:
    """Write episodes as a RUM validation file (`testpaths_*.pkl`: `[action_seqs, state_paths,
    object_name, success_flags]`, pickle protocol 2), atomically: path i is episode i, its
    states followed by its last next state; a failed episode is an unsuccessful path."""
    action_seqs = [np.asarray(ep.actions, dtype=float) for ep in episodes]
    state_paths = [np.vstack([ep.states, ep.next_states[-1:]]).astype(float) if len(ep) else
                   np.zeros((0, STATE_DIM)) for ep in episodes]
    success = [not ep.failed for ep in episodes]
    data = _legacy_numpy_names(pickle.dumps([action_seqs, state_paths, str(object_name), success], protocol=2))
    atomic_write(path, lambda f: f.write(data))


def _legacy_numpy_names(data: bytes) -> bytes:
    """Rewrite the GLOBAL opcodes of a protocol-2 pickle from `numpy._core.*`
    (numpy >= 2) to `numpy.core.*`, the only spelling older numpy knows.
    Walking the opcodes (not searching bytes) leaves array data untouched."""
    out = bytearray()
    last = 0
    for op, arg, pos in pickletools.genops(data):
        if op.name != "GLOBAL" or not arg.startswith("numpy._core"):
            continue
        module, name = arg.split(" ", 1)
        end = pos + 1 + len(module) + 1 + len(name) + 1  # 'c' module '\n' name '\n'
        legacy = "numpy.core" + module[len("numpy._core"):]
        out += data[last:pos] + b"c" + legacy.encode("ascii") + b"\n" + name.encode("ascii") + b"\n"
        last = end
    out += data[last:]
    return bytes(out)


# --------------------------------------------------------------------------- classifier data

_CLASSIFIER_KEYS = ("train_data", "train_labels", "test_data", "test_labels", "test_action_seq")


@dataclass
class ClassifierData:
    """A RUM failure-classifier file.

    train_data (N, D), train_labels (N,), test_data (M, D), test_labels (M,);
    test_action_seq: the stored test action sequence(s), as a float array
    when it is one, else the list as stored (arrays inside kept).
    """

    train_data: np.ndarray
    train_labels: np.ndarray
    test_data: np.ndarray
    test_labels: np.ndarray
    test_action_seq: Any
    source: str = "<memory>"


def read_classifier_file(path) -> ClassifierData:
    """Read a `classifier_data_t42_*.obj` file (see `ClassifierData`)."""
    return parse_classifier_data(load_pickle(path), str(path))


def parse_classifier_data(obj: Any, source: str) -> ClassifierData:
    if not isinstance(obj, dict):
        raise InputError(source, None, f"expected a dict with keys {', '.join(_CLASSIFIER_KEYS)}, got {type(obj).__name__}")
    missing = [k for k in _CLASSIFIER_KEYS if k not in obj]
    if missing:
        raise InputError(source, None, f"missing key(s) {', '.join(missing)}")
    out = {}
    for split in ("train", "test"):
        data = _numeric(obj[f"{split}_data"], source, f"{split}_data")
        if data.ndim == 1:  # one feature per row
            data = data.reshape(-1, 1)
        if data.ndim != 2:
            raise InputError(source, f"{split}_data", f"expected shape (N, D), got {data.shape}")
        labels = _numeric(obj[f"{split}_labels"], source, f"{split}_labels")
        if labels.ndim == 2 and labels.shape[1] == 1:
            labels = labels[:, 0]
        if labels.shape != (len(data),):
            raise InputError(source, f"{split}_labels",
                             f"expected shape ({len(data)},) (one per {split}_data row), got {labels.shape}")
        out[f"{split}_data"], out[f"{split}_labels"] = data, labels
    if out["test_data"].shape[1] != out["train_data"].shape[1] and len(out["test_data"]) and len(out["train_data"]):
        raise InputError(source, "test_data",
                         f"has {out['test_data'].shape[1]} columns, train_data has {out['train_data'].shape[1]}")
    seq = obj["test_action_seq"]
    try:
        seq = real_array(seq)
    except (TypeError, ValueError):
        if not isinstance(seq, (list, tuple)):
            raise InputError(source, "test_action_seq", f"expected an array or a list, got {type(seq).__name__}") from None
    return ClassifierData(test_action_seq=seq, source=source, **out)


def _numeric(value, source: str, field: str) -> np.ndarray:
    try:
        arr = np.asarray(value)
    except (TypeError, ValueError):  # ragged nested lists
        raise InputError(source, field, "expected a numeric array (rows of equal length)") from None
    if arr.dtype.kind not in "biuf":
        raise InputError(source, field, f"expected a numeric array, got dtype {arr.dtype}")
    return arr


# --------------------------------------------------------------------------- dispatch and writing

def rum_kind(obj: Any) -> str | None:
    """Which RUM structure an unpickled object has: "testpaths", "raw",
    "classifier" or None."""
    if isinstance(obj, dict) and "train_data" in obj:
        return "classifier"
    if isinstance(obj, (list, tuple)):
        if len(obj) == 4 and isinstance(obj[2], (str, bytes)) and isinstance(obj[0], (list, tuple)):
            return "testpaths"
        if all(isinstance(d, dict) for d in obj):
            return "raw"
    return None


