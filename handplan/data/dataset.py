"""handplan's own dataset: transitions in one `.npz` file, no pickled objects.

Arrays (N transitions, rows grouped by episode in contiguous blocks):

    states       (N, 13) float64   RUM layout (`handplan.layout`); a hand of d
                                   fingers: (N, D) in `hand_layout(d)`
    actions      (N, 2)  float64   (N, d)
    next_states  (N, 13) float64
    failed       (N,)    bool      True on the transition where the object dropped
                                   (always the last of its episode)
    episode      (N,)    int64     episode id of each row
    metadata     ()      unicode   JSON: object, hand (dict), action_mode
                                   ("discrete" | "continuous"), strategy, seed,
                                   version (format version), created, extras;
                                   layout ({"fingers": d, "columns": [...]}:
                                   the hand's state columns; absent: the T42's)

Recorded on the real hand, also (optional; absent in sim datasets):

    time_stamps  (N,)    float64   wall-clock time (Unix s) of each row's state
    step_flags   (N,)    uint8     `handplan.data.transitions.STEP_FLAGS` bits:
                                   late, missing or marker-lost observations

Files are read with `allow_pickle=False` and written atomically.
`load_any` also reads RUM raw-episode and validation-path files.
"""

from __future__ import annotations

import json
import sys
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Iterable, Iterator, Sequence

import numpy as np

from handplan.data import rum
from handplan.data.run_file import read_run, run_episode
from handplan.data.header_npz import open_npz, read_member
from handplan.data.transitions import Episode, STEP_FLAGS, episode_to_transitions, new_episode_mask
from handplan.errors import InputError, short_repr
from handplan.files import open_regular
from handplan.jsonable import json_default
from handplan.layout import CONTROL_PERIOD, DISCRETE_ACTIONS, T42_LAYOUT, StateLayout, layout_from_dict
from handplan.outputs import atomic_write

__all__ = ["Dataset", "load_any", "check_one_hand", "hand_label", "layout_of", "FORMAT_VERSION", "ACTION_MODES",
           "ARRAYS", "OPTIONAL_ARRAYS"]

#: version of the .npz layout this module writes and the newest it reads
FORMAT_VERSION = 1
ACTION_MODES = ("discrete", "continuous")
ARRAYS = ("states", "actions", "next_states", "failed", "episode")
#: arrays only recorded datasets have (one value per transition)
OPTIONAL_ARRAYS = {"time_stamps": "f", "step_flags": "u"}
_METADATA_DEFAULTS = {
    "object": None, "hand": {}, "action_mode": None, "strategy": None,
    "seed": None, "version": FORMAT_VERSION, "created": None,
}


def _shape_text(shape) -> str:
    return "(" + ", ".join(str(s) for s in shape) + ("," if len(shape) == 1 else "") + ")"


def _checked_arrays(source: str, arrays: dict[str, Any], layout: StateLayout = T42_LAYOUT) -> dict[str, np.ndarray]:
    """Coerce and check the five arrays against the hand's `layout`; InputError(source, name, ...)
    on the first problem. Returns them with canonical dtypes."""
    out: dict[str, np.ndarray] = {}
    states = np.asarray(arrays["states"])
    width, hand = layout.state_dim, f" (a hand of {layout.fingers} fingers)" if layout != T42_LAYOUT else ""
    if states.ndim != 2 or states.shape[1] != width:
        raise InputError(source, "states", f"expected shape (N, {width}){hand}, got {_shape_text(states.shape)}")
    n = len(states)
    want = {
        "states": ((n, width), "f"), "actions": ((n, layout.action_dim), "f"),
        "next_states": ((n, width), "f"), "failed": ((n,), "b"), "episode": ((n,), "i"),
    }
    for name, (shape, kind) in want.items():
        arr = np.asarray(arrays[name])
        if arr.shape != shape:
            rows = " (one row per transition)" if name != "states" else ""
            raise InputError(source, name, f"expected shape {_shape_text(shape)}{rows}, got {_shape_text(arr.shape)}")
        out[name] = _coerce(arr, kind, source, name)
    _check_episode_blocks(source, out["episode"], out["failed"])
    return out


def _checked_optional(source: str, name: str, kind: str, value, n: int) -> np.ndarray:
    arr = np.asarray(value)
    if arr.shape != (n,):
        raise InputError(source, name,
                         f"expected shape ({n},) (one value per transition), got {_shape_text(arr.shape)}")
    if kind == "u":
        if arr.dtype.kind not in "iu" or (arr.size and (arr.min() < 0 or arr.max() > 255)):
            raise InputError(source, name, f"expected flags 0..255, got dtype {arr.dtype}")
        return arr.astype(np.uint8)
    return _coerce(arr, kind, source, name)


def _coerce(arr: np.ndarray, kind: str, source: str, name: str) -> np.ndarray:
    k = arr.dtype.kind
    if kind == "f" and k in "fiu":
        return arr.astype(np.float64, copy=False)
    if kind == "b":
        if k == "b":
            return arr
        # integer 0/1 flags are as good as booleans
        if k in "iu" and np.isin(arr, (0, 1)).all():
            return arr.astype(bool)
        raise InputError(source, name, f"expected booleans, got dtype {arr.dtype}")
    if kind == "i" and k in "iu":
        return arr.astype(np.int64, copy=False)
    expected = {"f": "numbers", "i": "integers"}[kind]
    raise InputError(source, name, f"expected {expected}, got dtype {arr.dtype}")


def _run_starts(episode: np.ndarray) -> np.ndarray:
    """Indices of the first row of each episode block."""
    return np.flatnonzero(new_episode_mask(episode))


def _check_episode_blocks(source: str, episode: np.ndarray, failed: np.ndarray) -> None:
    new = new_episode_mask(episode)
    if new.sum() != len(np.unique(episode)):
        raise InputError(source, "episode", "each episode id must label one contiguous block of rows")
    last = np.r_[new[1:], True] if len(episode) else new
    stray = np.flatnonzero(failed & ~last)
    if len(stray):
        raise InputError(source, "failed",
                         f"row {stray[0]} is marked failed but is not the last of episode {episode[stray[0]]}; "
                         "a drop ends its episode")


def _normalised_metadata(source: str, metadata: dict | None) -> dict:
    meta = dict(_METADATA_DEFAULTS)
    meta["hand"] = {}
    meta.update(metadata or {})
    if meta["action_mode"] not in (None, *ACTION_MODES):
        raise InputError(source, "metadata.action_mode",
                         f"expected one of {', '.join(ACTION_MODES)}, got {short_repr(meta['action_mode'])}")
    if not isinstance(meta["hand"], dict):
        raise InputError(source, "metadata.hand", f"expected a dict of hand parameters, got {type(meta['hand']).__name__}")
    return meta


def layout_of(source: str, metadata: dict | None) -> StateLayout:
    """The state layout a dataset's metadata names (`layout`; none: the T42's RUM layout), checked
    against its hand's fingers."""
    meta = metadata or {}
    layout = layout_from_dict(meta.get("layout"), source, "metadata.layout")
    hand = meta.get("hand")
    named = hand.get("fingers") if isinstance(hand, dict) else None
    if isinstance(named, list) and len(named) != layout.fingers:
        raise InputError(source, "metadata.hand.fingers", f"the hand has {len(named)} fingers but the layout is "
                                                          f"of {layout.fingers}")
    return layout


def hand_label(metadata: dict) -> str:
    """Which hand a dataset's metadata names, with its fingers: "blue (2 fingers)"."""
    hand = metadata.get("hand")
    name = hand.get("name") if isinstance(hand, dict) else None
    return f"{name or 'unnamed hand'} ({layout_of('dataset', metadata).fingers} fingers)"


@dataclass
class Dataset:
    """N transitions grouped into episodes (see the module docstring for
    shapes). Construct from arrays, `from_episodes`, `load` or `load_any`."""

    states: np.ndarray
    actions: np.ndarray
    next_states: np.ndarray
    failed: np.ndarray
    episode: np.ndarray
    metadata: dict = field(default_factory=dict)
    time_stamps: np.ndarray | None = None
    step_flags: np.ndarray | None = None

    def __post_init__(self):
        self.layout = layout_of("dataset", self.metadata)
        checked = _checked_arrays("dataset", {name: getattr(self, name) for name in ARRAYS}, self.layout)
        for name, arr in checked.items():
            setattr(self, name, arr)
        for name, kind in OPTIONAL_ARRAYS.items():
            value = getattr(self, name)
            if value is not None:
                setattr(self, name, _checked_optional("dataset", name, kind, value, len(self.states)))
        self.metadata = _normalised_metadata("dataset", self.metadata)

    def _optional(self, rows=slice(None)) -> dict:
        return {name: getattr(self, name)[rows] for name in OPTIONAL_ARRAYS if getattr(self, name) is not None}

    def __len__(self) -> int:
        return len(self.states)

    @property
    def n_episodes(self) -> int:
        return len(_run_starts(self.episode))

    # ------------------------------------------------------------------ building

    @classmethod
    def from_episodes(cls, episodes: Iterable[Episode], metadata: dict | None = None) -> "Dataset":
        """Flatten episodes (columns past the layout's, the 13 RUM ones on the T42, are dropped).
        Episode numbers are kept when unique, else renumbered 0, 1, ... Recorded
        episodes (all with `step_flags`) keep their time stamps and flags. The
        episodes' layout is the one `metadata` names."""
        episodes = list(episodes)
        layout = layout_of("dataset", metadata)
        for ep in episodes:
            if ep.layout != layout:
                raise InputError(f"episode {ep.episode_number}", "layout",
                                 f"a hand of {ep.layout.fingers} fingers in a dataset of {layout.fingers}")
        numbers = [ep.episode_number for ep in episodes]
        arrays = episode_to_transitions(episodes, columns=layout.state_dim, actions=layout.action_dim)
        if len(set(numbers)) != len(numbers):
            arrays["episode"] = np.repeat(np.arange(len(episodes), dtype=np.int64), [len(ep) for ep in episodes])
        if episodes and all(ep.step_flags is not None for ep in episodes):
            arrays["time_stamps"] = np.concatenate([ep.time_stamps for ep in episodes])
            arrays["step_flags"] = np.concatenate([ep.step_flags for ep in episodes])
        return cls(metadata=dict(metadata or {}), **arrays)

    @classmethod
    def concatenate(cls, datasets: Sequence["Dataset"]) -> "Dataset":
        """One dataset of all rows, in order. Episode ids are renumbered
        0, 1, ... so they stay unique; metadata fields the parts disagree on
        become None, and `parts` lists each part's object/strategy/size. Parts
        of hands of different layouts (finger counts) are refused: their rows
        do not mean the same."""
        datasets = list(datasets)
        if not datasets:
            raise InputError("concatenate", None, "expected at least one dataset")
        check_one_hand([(f"part {k + 1}", ds) for k, ds in enumerate(datasets)])
        episode_ids, offset = [], 0
        for ds in datasets:
            # the k-th episode block of this part becomes episode offset + k
            episode_ids.append(np.cumsum(new_episode_mask(ds.episode), dtype=np.int64) - 1 + offset)
            offset += ds.n_episodes
        meta = dict(datasets[0].metadata)
        for key in ("object", "hand", "action_mode", "strategy", "seed"):
            if any(ds.metadata.get(key) != meta.get(key) for ds in datasets[1:]):
                meta[key] = {} if key == "hand" else None
        meta["created"] = None
        meta["parts"] = [
            {k: ds.metadata.get(k) for k in ("object", "strategy", "action_mode", "seed")} | {"transitions": len(ds)}
            for ds in datasets
        ]
        optional = {name: np.concatenate([getattr(ds, name) for ds in datasets]) for name in OPTIONAL_ARRAYS
                    if all(getattr(ds, name) is not None for ds in datasets)}
        return cls(**optional,
            states=np.concatenate([ds.states for ds in datasets]),
            actions=np.concatenate([ds.actions for ds in datasets]),
            next_states=np.concatenate([ds.next_states for ds in datasets]),
            failed=np.concatenate([ds.failed for ds in datasets]),
            episode=np.concatenate(episode_ids),
            metadata=meta,
        )

    def subset(self, rows) -> "Dataset":
        """The rows picked by a boolean mask (N,) or increasing indices; same metadata."""
        rows = np.asarray(rows)
        return Dataset(
            states=self.states[rows], actions=self.actions[rows], next_states=self.next_states[rows],
            failed=self.failed[rows], episode=self.episode[rows], metadata=dict(self.metadata),
            **self._optional(rows),
        )

    def episodes(self) -> Iterator[Episode]:
        """The episodes, in file order; time stamps are the recorded ones, else
        synthesised at 10 Hz."""
        starts = _run_starts(self.episode)
        ends = np.r_[starts[1:], len(self)]
        for a, b in zip(starts, ends):
            yield Episode(
                states=self.states[a:b], actions=self.actions[a:b], next_states=self.next_states[a:b],
                time_stamps=(np.arange(b - a) * CONTROL_PERIOD if self.time_stamps is None
                             else self.time_stamps[a:b]),
                episode_number=int(self.episode[a]), failed=bool(self.failed[b - 1]),
                step_flags=None if self.step_flags is None else self.step_flags[a:b], layout=self.layout,
            )

    # ------------------------------------------------------------------ files

    def save(self, path) -> None:
        """Write the .npz atomically (nothing is left at `path` if writing fails).
        Fills `version` and, when unset, `created`."""
        meta = dict(self.metadata)
        meta["version"] = FORMAT_VERSION
        if not meta.get("created"):
            meta["created"] = datetime.now(timezone.utc).isoformat(timespec="seconds")
        try:
            text = json.dumps(meta, default=json_default, sort_keys=True)
        except (TypeError, ValueError) as exc:
            raise InputError(path, "metadata", f"cannot be stored as JSON ({exc})") from None
        arrays = {name: getattr(self, name) for name in ARRAYS} | self._optional()
        atomic_write(path, lambda f: np.savez(f, metadata=np.array(text), **arrays))
        self.metadata = meta

    @classmethod
    def load(cls, path) -> "Dataset":
        """Read and check a handplan .npz; InputError naming the file and the
        array on any problem."""
        path = Path(path)
        source = str(path)
        with open_npz(path, "handplan dataset") as npz:
            files = set(npz.files)
            if "metadata" not in files:
                found = ", ".join(sorted(files)) or "none"
                raise InputError(source, None, f"not a handplan dataset (no 'metadata' array; arrays found: {found})")
            meta = _read_metadata(source, read_member(npz, source, "metadata"))
            missing = [name for name in ARRAYS if name not in files]
            if missing:
                raise InputError(source, missing[0], "missing array")
            arrays = {name: read_member(npz, source, name) for name in ARRAYS}
            optional = {name: read_member(npz, source, name) for name in OPTIONAL_ARRAYS if name in files}
        checked = _checked_arrays(source, arrays, layout_of(source, meta))
        for name, value in optional.items():
            checked[name] = _checked_optional(source, name, OPTIONAL_ARRAYS[name], value, len(checked["states"]))
        return cls(metadata=_normalised_metadata(source, meta), **checked)

    # ------------------------------------------------------------------ summary

    def summary(self) -> dict[str, Any]:
        """Headline numbers: sizes, failures (`failure_rate` = failed
        transitions / transitions), object workspace (mm) and load ranges
        over states and next states (NaN ignored; None when there is no data)."""
        n, n_ep, n_fail = len(self), self.n_episodes, int(self.failed.sum())
        both = np.concatenate([self.states, self.next_states])
        hand = self.metadata.get("hand") or {}
        layout = self.layout
        out: dict[str, Any] = {
            "object": self.metadata.get("object"),
            "hand": hand.get("name") if isinstance(hand, dict) else None,
            "fingers": layout.fingers,
            "action_mode": self.metadata.get("action_mode"),
            "strategy": self.metadata.get("strategy"),
            "transitions": n,
            "episodes": n_ep,
            "failures": n_fail,
            "failure_rate": n_fail / n if n else None,
            "mean_episode_length": n / n_ep if n_ep else None,
        }
        loads = range(layout.loads.start, layout.loads.stop)
        for name, col in (("x", 0), ("y", 1), *((layout.columns[c], c) for c in loads)):
            values = both[:, col]
            values = values[~np.isnan(values)]
            out[f"{name}_min"] = float(values.min()) if len(values) else None
            out[f"{name}_max"] = float(values.max()) if len(values) else None
        out["nan_rows"] = int(np.isnan(self.states).any(axis=1).sum())
        if self.step_flags is not None:
            out["flagged_steps"] = {name: int((self.step_flags & bit != 0).sum()) for name, bit in STEP_FLAGS.items()}
        return out


def check_one_hand(parts: Sequence[tuple[str, "Dataset"]]) -> None:
    """One line refusing data of hands of different layouts in one set: (label, dataset) pairs,
    the label naming each (its file)."""
    first_label, first = parts[0]
    for label, ds in parts[1:]:
        if ds.layout != first.layout:
            raise InputError(label, "metadata.hand", f"is data of {hand_label(ds.metadata)} but {first_label} is of "
                                                     f"{hand_label(first.metadata)}: one data set holds one hand's "
                                                     "data")


def _read_metadata(source: str, arr: np.ndarray) -> dict:
    if arr.ndim != 0 or arr.dtype.kind != "U":
        raise InputError(source, "metadata",
                         f"expected a JSON string (0-d unicode array), got dtype {arr.dtype} shape {arr.shape}")
    try:
        meta = json.loads(str(arr))
    except json.JSONDecodeError as exc:
        raise InputError(source, "metadata", f"not valid JSON ({exc})") from None
    except ValueError:  # the only other failure: an integer of more digits than Python converts
        raise InputError(source, "metadata", f"not readable JSON (an integer of more than "
                                             f"{sys.get_int_max_str_digits()} digits)") from None
    except RecursionError:
        raise InputError(source, "metadata", "not valid JSON (nested too deeply)") from None
    if not isinstance(meta, dict):
        raise InputError(source, "metadata", f"expected a JSON object, got {type(meta).__name__}")
    version = meta.get("version")
    if not isinstance(version, int) or isinstance(version, bool) or version < 1:
        raise InputError(source, "metadata.version", f"expected a format version (integer >= 1), got {short_repr(version)}")
    if version > FORMAT_VERSION:
        raise InputError(source, "metadata.version",
                         f"format version {version} is newer than this handplan reads ({FORMAT_VERSION}); upgrade handplan")
    return meta


# ---------------------------------------------------------------------- any file

_ZIP_MAGIC = b"PK\x03\x04"
_EMPTY_ZIP_MAGIC = b"PK\x05\x06"
_NPY_MAGIC = b"\x93NUMPY"


def load_any(path) -> Dataset:
    """A Dataset from a handplan .npz, a RUM raw-episodes file, a RUM
    validation-paths file or a tracked run (`handplan.data.run_file`), told
    apart by content.

    Validation path i becomes episode i: transitions (state_paths[i][k],
    action_seqs[i][k]) -> state_paths[i][k+1]; an unsuccessful path's last
    transition is marked failed. RUM states are cut to the 13 layout columns.
    A bare file name is located with `rum.resolve_rum_path`.
    """
    path = rum.resolve_rum_path(path)
    source = str(path)
    with open_regular(path, what="dataset or RUM file") as f:
        head = f.read(8)
    if head.startswith((_ZIP_MAGIC, _EMPTY_ZIP_MAGIC)):
        return Dataset.load(path)
    if head.startswith(_NPY_MAGIC):
        raise InputError(source, None, "not a handplan dataset (a single .npy array, expected an .npz archive)")
    if path.suffix == ".npz":
        raise InputError(source, None, "not a handplan dataset (not a zip/.npz archive)")
    if head.lstrip().startswith(b"{"):
        return _run_dataset(path)

    obj = rum.load_pickle(path)
    kind = rum.rum_kind(obj)
    name = rum.parse_rum_name(path)
    if kind == "testpaths":
        paths = rum.parse_validation_paths(obj, source)
        obj_name, hand = paths.object, paths.hand
        episodes = paths.to_episodes()
    elif kind == "raw":
        episodes = rum.parse_raw_episodes(obj, source)
        obj_name, hand = (name.object, name.hand) if name else (None, None)
    elif kind == "classifier":
        raise InputError(source, None, "is a RUM failure-classifier file (train/test feature arrays), not transitions")
    else:
        raise InputError(source, None, "unrecognised content: expected a handplan .npz, RUM raw episodes "
                                       "(list of dicts) or RUM validation paths ([actions, states, name, success])")
    action_mode = name.action_mode if name else _guess_action_mode(episodes)
    metadata = {
        "object": obj_name,
        "hand": {"name": hand} if hand else {},
        "action_mode": action_mode,
        "strategy": "rum",
        "source": path.name,
        "rum_kind": kind,
    }
    return Dataset.from_episodes(episodes, metadata)


def _run_dataset(path: Path) -> Dataset:
    """A `handplan track --out` run file as a dataset of its one episode."""
    run = read_run(path)
    episodes = [run_episode(run)]
    metadata = {"object": run.object, "hand": {"name": run.hand} if run.hand else {},
                "action_mode": _guess_action_mode(episodes), "strategy": "track", "source": path.name,
                "controller": run.figures.get("controller")}
    return Dataset.from_episodes(episodes, metadata)


def _guess_action_mode(episodes: Sequence[Episode]) -> str | None:
    actions = np.concatenate([ep.actions for ep in episodes]) if episodes else np.zeros((0, 2))
    if not len(actions):
        return None
    # every action one of the eight discrete ones (or zero, "hold") -> discrete
    known = np.vstack([DISCRETE_ACTIONS, [0.0, 0.0]])
    close = np.isclose(actions[:, None, :], known[None, :, :]).all(axis=2).any(axis=1)
    return "discrete" if close.all() else "continuous"
