"""Autonomous data collection on the simulated hand.

Each episode grasps the object, acts until the object drops or a step cap,
and the hand regrasps for the next one. Exploration strategies:

- `naive`: a random action held for a random number of steps, repeated;
- `shoot`: with probability 0.5 an episode first pushes far to one side
  (a lateral action held for 100-500 steps), then continues as `naive`,
  which reaches the edges of the workspace that random walks rarely visit.

A hand of d fingers acts in R^d: its discrete actions are
`handplan.layout.discrete_actions(d)` (the RUM's eight on the T42), its
continuous ones uniform in [-1.5, 1.5]^d, and a lateral push closes the
fingers of one palm side while opening the other's.

Episode i is generated from its own seed (the run seed and i), so a run is
the same whatever the number of workers and whichever executor runs them
(a local process pool or Ray, `handplan.executor`); a worker that dies has
its episode rerun, with the same result. Several runs (objects x hands) can
share one executor (`collect_many`). Finished episodes are
written in chunks (`OUT.partial/chunk_NNNNN.npz`, each atomic); an
interrupted run loses at most the episodes not yet in a chunk, and
`resume=True` continues from the chunks on disk. The final dataset is
written atomically to `OUT` and the chunks removed. A run whose grasps keep
failing (`MAX_FAILED_GRASPS` in a row) stops with an error naming the hand:
its parameters cannot hold the object, and retrying would never end.
"""

from __future__ import annotations

import json
import shutil
import time
import uuid
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Callable, Iterator

import numpy as np

from handplan import stopping
from handplan.data.dataset import Dataset
from handplan.outputs import atomic_write
from handplan.data.transitions import Episode, new_episode_mask
from handplan.sim.hand_params import HandParams, cannot_hold, load_hand
from handplan.hardware.loop import EpisodeRecord, episode_loop
from handplan.errors import InputError, short_repr
from handplan.executor import Executor, get_executor
from handplan.files import read_text
from handplan.hardware.sim_hand import SimHand
from handplan.layout import ACTION_LIMIT, CONTROL_PERIOD, discrete_actions, hand_layout
from handplan.outputs import check_output, save_or_keep

STRATEGIES = ("naive", "shoot")
ACTION_MODES = ("discrete", "continuous")
#: grasps in a row that may fail before a run stops: a sound hand fails almost none, so this many
#: says the hand parameters cannot hold the object (retrying would run forever)
MAX_FAILED_GRASPS = 20
#: steps one episode may last (the object usually drops within a few thousand)
MAX_EPISODE_STEPS = 100_000


def lateral_actions(hand: HandParams) -> np.ndarray:
    """(2, d): the pushes towards +x and towards -x, each actuator closing (+1) where its finger stands
    on the pushing side and opening (-1) on the other (the T42's (-1, 1) and (1, -1))."""
    towards_plus = np.array([-hand.finger_sides[f] for f in hand.actuator_fingers], dtype=float)
    return np.array([towards_plus, -towards_plus])


@dataclass(frozen=True)
class CollectionConfig:
    object: str = "cyl35"
    hand: str | dict = "blue"  # preset name, YAML path, or parameters
    transitions: int = 10_000
    strategy: str = "naive"
    actions: str = "discrete"
    seed: int = 0
    max_episode_steps: int = 1500
    hold_steps: tuple[int, int] = (1, 30)  # naive: an action is held for this many steps (inclusive)
    shoot_steps: tuple[int, int] = (100, 500)
    shoot_probability: float = 0.5

    def validate(self) -> None:
        if self.strategy not in STRATEGIES:
            raise InputError("strategy", None, f"expected one of {', '.join(STRATEGIES)}, got {self.strategy!r}")
        if self.actions not in ACTION_MODES:
            raise InputError("actions", None, f"expected one of {', '.join(ACTION_MODES)}, got {self.actions!r}")
        if self.transitions <= 0:
            raise InputError("transitions", None, f"expected a positive count, got {self.transitions}")
        if not 1 <= self.max_episode_steps <= MAX_EPISODE_STEPS:
            raise InputError("max_episode_steps", None,
                             f"expected a count in [1, {MAX_EPISODE_STEPS}], got {self.max_episode_steps}")

    def metadata(self, hand_params: dict) -> dict:
        meta = asdict(self)
        meta["hand_spec"] = meta.pop("hand")
        meta.update(object=self.object, hand=hand_params, action_mode=self.actions, strategy=self.strategy,
                    layout=hand_layout(len(hand_params["fingers"])).to_dict())
        return meta


class ActionPolicy:
    """The exploration policy of one episode: yields an action per step."""

    def __init__(self, config: CollectionConfig, rng: np.random.Generator, hand: HandParams | None = None):
        self.cfg, self.rng = config, rng
        hand = hand if hand is not None else load_hand(config.hand)
        self._actions, self._dim = discrete_actions(hand.n_fingers), hand.n_fingers
        self._queue: list[np.ndarray] = []
        if config.strategy == "shoot" and rng.random() < config.shoot_probability:
            side = lateral_actions(hand)[rng.integers(2)]
            self._queue = [side] * int(rng.integers(config.shoot_steps[0], config.shoot_steps[1] + 1))
        self._queue.reverse()  # pop() from the end

    def _random_action(self) -> np.ndarray:
        if self.cfg.actions == "discrete":
            return self._actions[self.rng.integers(len(self._actions))]
        return self.rng.uniform(-ACTION_LIMIT, ACTION_LIMIT, size=self._dim)

    def __call__(self) -> np.ndarray:
        if not self._queue:
            action = self._random_action()
            hold = int(self.rng.integers(self.cfg.hold_steps[0], self.cfg.hold_steps[1] + 1))
            self._queue = [action] * hold
        return self._queue.pop()


def episode_seed(seed: int, index: int) -> np.random.SeedSequence:
    return np.random.SeedSequence([int(seed), int(index)])


def run_episode(config: CollectionConfig, index: int) -> Episode | None:
    """Collect episode `index` of a run: grasp, act until drop or the step cap.

    Returns None when the grasp itself fails (nothing to record).
    """
    episode = _grasp_and_run(config, index)
    return episode if isinstance(episode, Episode) else None


def _grasp_and_run(config: CollectionConfig, index: int) -> Episode | str:
    """Episode `index`, or why its grasp failed ("dropped", "actuator_limit", "overload")."""
    hand_seed, policy_seed = episode_seed(config.seed, index).spawn(2)
    hand = SimHand(config.object, config.hand, seed=np.random.default_rng(hand_seed).integers(2**31))
    policy = ActionPolicy(config, np.random.default_rng(policy_seed), hand.params)
    if not hand.grasp():
        return hand.stop_reason.kind if hand.stop_reason is not None else "dropped"
    return _sim_episode(hand, lambda state, step: policy(), config.max_episode_steps, index)


def _sim_episode(hand: SimHand, act, max_steps: int, index: int) -> Episode:
    """One episode of the sim in the episode loop, its time stamps at the control period from 0."""
    record = EpisodeRecord()
    why = episode_loop(hand, act, max_steps=max_steps, record=record)
    n = len(record)
    return Episode(
        states=np.array(record.states), actions=np.array(record.actions, dtype=float),
        next_states=np.array(record.next_states), time_stamps=np.arange(n) * CONTROL_PERIOD,
        episode_number=index, failed=why.is_failure,
        layout=hand_layout(hand.params.n_fingers),
    )


def _episode_task(task) -> tuple[int, int, Episode | str]:
    """One executor task: episode `index` of run `run` (the run's config travels with it),
    or why its grasp failed."""
    run, config, index = task
    return run, index, _grasp_and_run(config, index)


#: the metadata a resumed run must share with the interrupted one
RUN_KEY = ("object", "hand", "strategy", "action_mode", "seed", "max_episode_steps", "hold_steps", "shoot_steps")


class ChunkWriter:
    """The chunk folder beside the output: what an interrupted run keeps.

    `add(episode, next_index)` queues a finished episode and writes a chunk
    (atomically) once `chunk_transitions` are queued. `run.json` holds the
    run's key and a run id; each chunk carries them, its number and the
    episode indices it covers (`first_index` to `next_index`, contiguous from
    chunk to chunk), so `existing(resume=True)` continues after the last
    chunk on disk, with nothing repeated, and refuses, naming it, a chunk
    that is not the next one of this run (a copy, another run's, a dataset
    dropped in, a damaged one).
    """

    def __init__(self, out: Path, metadata: dict, chunk_transitions: int, key: tuple[str, ...] = RUN_KEY,
                 chunk_metadata: Callable[[list[Episode]], dict] | None = None):
        self.dir = out.with_name(out.name + ".partial")
        self.metadata = metadata
        self.chunk_transitions = chunk_transitions
        self.key = key
        self.chunk_metadata = chunk_metadata  # more metadata for the chunk of these episodes
        self.pending: list[Episode] = []
        #: the metadata of every chunk found by `existing()`, in order
        self.resumed_metadata: list[dict] = []
        self.run_id = uuid.uuid4().hex  # a resumed run keeps the one in run.json
        self._chunks = 0  # chunks on disk
        self._first_index = 0  # the episode index the next chunk starts from

    def _key(self) -> dict:
        return {k: self.metadata.get(k) for k in self.key}

    def existing(self, resume: bool) -> tuple[list[Episode], int]:
        """Episodes already on disk and the next episode index to run."""
        if not self.dir.exists():
            return [], 0
        if not self.dir.is_dir():
            raise InputError(self.dir, None, "is not a folder: the chunk folder of this --out must be one; "
                                             "move the file away")
        if not resume:
            raise InputError(self.dir, None, "an interrupted collection is here: pass --resume to continue it, "
                                             "or delete the folder to start over")
        self.run_id = self._read_run_file()
        episodes: list[Episode] = []
        names = sorted(p.name for p in self.dir.glob("chunk_*.npz"))
        for number, name in enumerate(names):
            chunk = self.dir / name
            if name != _chunk_name(number):
                raise InputError(chunk, None, f"expected {_chunk_name(number)} before it (chunks are numbered from "
                                              "0 without gaps: one is missing, or this one is stray)")
            data = Dataset.load(chunk)
            self._check_chunk(chunk, data, number)
            self.resumed_metadata.append(data.metadata)
            episodes.extend(data.episodes())
            self._first_index = data.metadata["next_index"]
        self._chunks = len(names)
        return episodes, self._first_index

    def _read_run_file(self) -> str:
        """The interrupted run's id, once its run.json says it had this run's settings."""
        key_file = self.dir / "run.json"
        try:
            saved = json.loads(read_text(key_file, what="run file (JSON)"))
        except (ValueError, RecursionError):  # bad JSON, an integer too long to read, nesting too deep
            raise InputError(key_file, None, "is damaged (not the JSON a collection writes); restore it, or "
                                             "delete the folder to start over") from None
        run_id = saved.get("run_id") if isinstance(saved, dict) else None
        if not _is_run_id(run_id):
            raise InputError(key_file, "run_id", "missing or damaged (a folder from an older handplan, or not a "
                                                 "collection's); delete the folder to start over")
        if {k: v for k, v in saved.items() if k != "run_id"} != json.loads(json.dumps(self._key())):
            raise InputError(key_file, None, "the interrupted run used other settings (object, hand, strategy, "
                                             "actions or seed); resume it with the same ones")
        return run_id

    def _check_chunk(self, chunk: Path, data: Dataset, number: int) -> None:
        """InputError naming `chunk` unless it is chunk `number` of this run, right after the one before."""
        meta = data.metadata
        if meta.get("run_id") != self.run_id or {k: meta.get(k) for k in self.key} != \
                json.loads(json.dumps(self._key())):
            raise InputError(chunk, "run_id", "not a chunk of this run (another run's, or a dataset dropped in); "
                                              "move it out of the folder to resume")
        for name in ("chunk", "first_index", "next_index"):
            value = meta.get(name)
            if not isinstance(value, int) or isinstance(value, bool) or value < 0:
                raise InputError(chunk, name, f"expected a count (integer >= 0), got {short_repr(value)}")
        if meta["chunk"] != number or meta["first_index"] != self._first_index:
            raise InputError(chunk, "chunk", f"is chunk {meta['chunk']} from episode {meta['first_index']}, "
                                             f"expected chunk {number} from episode {self._first_index} (a copy of "
                                             "another chunk?); move it out of the folder to resume")
        numbers = [int(n) for n in np.unique(data.episode)]
        ordered = [int(data.episode[i]) for i in np.flatnonzero(new_episode_mask(data.episode))]
        if not numbers or ordered != numbers or not meta["first_index"] <= numbers[0] <= numbers[-1] < \
                meta["next_index"]:
            got = f"episodes {numbers[0]}..{numbers[-1]} (in file order {short_repr(ordered)})" if numbers else \
                "no episodes"
            raise InputError(chunk, "episode", f"expected episodes in order from first_index {meta['first_index']} "
                                               f"to below next_index {meta['next_index']}, got {got}; move it out "
                                               "of the folder to resume")

    def start(self) -> None:
        self.dir.mkdir(parents=True, exist_ok=True)
        text = json.dumps(dict(self._key(), run_id=self.run_id)).encode()
        atomic_write(self.dir / "run.json", lambda f: f.write(text))  # a crash never leaves half a run.json

    def add(self, episode: Episode, next_index: int, force: bool = False) -> None:
        self.pending.append(episode)
        if force or sum(len(e) for e in self.pending) >= self.chunk_transitions:
            self.flush(next_index)

    def flush(self, next_index: int) -> None:
        """Write the queued episodes as the next chunk."""
        if not self.pending:
            return
        extra = self.chunk_metadata(self.pending) if self.chunk_metadata else {}
        meta = dict(self.metadata, **extra, run_id=self.run_id, chunk=self._chunks, first_index=self._first_index,
                    next_index=next_index)
        Dataset.from_episodes(self.pending, meta).save(self.dir / _chunk_name(self._chunks))
        self.pending = []
        self._chunks += 1
        self._first_index = next_index

    def remove(self) -> None:
        shutil.rmtree(self.dir, ignore_errors=True)

    def remove_if_empty(self) -> None:
        if not any(self.dir.glob("chunk_*.npz")):
            self.remove()


def _chunk_name(number: int) -> str:
    return f"chunk_{number:05d}.npz"


def _is_run_id(value) -> bool:
    return isinstance(value, str) and len(value) == 32 and all(c in "0123456789abcdef" for c in value)


class _Run:
    """One dataset being collected: its episodes so far, its chunks, the next index to hand out."""

    def __init__(self, number: int, config: CollectionConfig, out: Path, chunk_transitions: int, resume: bool):
        self.number, self.config, self.out = number, config, out
        self.metadata = config.metadata(load_hand(config.hand).to_dict())
        self.chunks = ChunkWriter(out, json.loads(json.dumps(self.metadata)), chunk_transitions)
        self.episodes, self.next_index = self.chunks.existing(resume)
        self.episodes = _first_transitions(self.episodes, config.transitions)  # a resume asking for fewer
        self.done = sum(len(e) for e in self.episodes)
        self.last_index = self.next_index - 1  # the last episode index consumed
        self.failed_grasps = 0  # in a row

    @property
    def finished(self) -> bool:
        return self.done >= self.config.transitions

    def add(self, index: int, episode: Episode | str | None) -> None:
        """Consume episode `index` (episodes arrive in index order); a string: its grasp failed so.

        Raises InputError when the grasps keep failing (`MAX_FAILED_GRASPS` in a row).
        """
        self.last_index = index
        if isinstance(episode, str):
            self.failed_grasps += 1
            if self.failed_grasps >= MAX_FAILED_GRASPS:
                raise cannot_hold(self.config.hand, self.config.object, episode, self.failed_grasps)
            return
        self.failed_grasps = 0
        if episode is None or len(episode) == 0:
            return
        remaining = self.config.transitions - self.done
        if len(episode) > remaining:  # the run ends inside this episode: keep its first part
            episode = episode.head(remaining)
        self.episodes.append(episode)
        self.done += len(episode)
        self.chunks.add(episode, index + 1)

    def finish(self) -> Dataset:
        self.chunks.flush(next_index=self.episodes[-1].episode_number + 1 if self.episodes else 0)
        dataset = Dataset.from_episodes(self.episodes, self.metadata)
        save_or_keep(self.out, dataset.save)  # the chunks stay for --resume when this fails
        self.chunks.remove()
        return dataset


def _first_transitions(episodes: list[Episode], n: int) -> list[Episode]:
    """The episodes holding the first `n` transitions, the last one cut where they end."""
    out, left = [], n
    for ep in episodes:
        if left <= 0:
            break
        out.append(ep if len(ep) <= left else ep.head(left))
        left -= len(out[-1])
    return out


def _episode_tasks(runs: list[_Run]) -> Iterator[tuple[int, CollectionConfig, int]]:
    """Episode tasks of the unfinished runs, round robin, each run's indices in order.

    Pulled lazily by the executor, so a run that has finished gets no more
    episodes (beyond the few already in flight, which are discarded).
    """
    while True:
        live = [r for r in runs if not r.finished]
        if not live:
            return
        for run in live:
            if not run.finished:
                yield run.number, run.config, run.next_index
                run.next_index += 1


def collect(config: CollectionConfig, out: str | Path, workers: int | None = 1, resume: bool = False,
            chunk_transitions: int = 20_000, progress: Callable[[int, int], None] | None = None,
            executor=None) -> Dataset:
    """Run a collection and write the dataset to `out` (atomically). Returns it.

    `progress(done, total)` is called after every episode. `executor` is a
    `handplan.executor.Executor` or a spec (`local`, `ray`, `ray=ADDRESS`);
    by default a local pool of `workers` processes.
    """
    return collect_many([config], [out], workers, resume, chunk_transitions, progress, executor)[0]


def collect_many(configs: list[CollectionConfig], outs: list[str | Path], workers: int | None = 1, resume: bool = False,
                 chunk_transitions: int = 20_000, progress: Callable[[int, int], None] | None = None,
                 executor=None) -> list[Dataset]:
    """Several collections (e.g. objects x hands) at once, their episodes spread over one executor.

    Dataset k is what `collect(configs[k], outs[k])` alone would write.
    """
    if len(configs) != len(outs) or not configs:
        raise ValueError("expected one output path per configuration")
    for config in configs:
        config.validate()
    if workers is not None and workers < 1:
        raise InputError("workers", None, f"expected a positive count, got {workers}")
    if chunk_transitions < 1:
        raise InputError("chunk", None, f"expected a positive count, got {chunk_transitions}")
    outs = [Path(o) for o in outs]
    if len({o.resolve() for o in outs}) != len(outs):
        raise InputError("out", None, "two collections would write the same file")
    for out in outs:
        check_output(out)
        try:
            out.parent.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise InputError(out, None, f"cannot create folder {out.parent}: {exc.strerror}") from None
    runs = [_Run(k, c, o, chunk_transitions, resume) for k, (c, o) in enumerate(zip(configs, outs))]
    for run in runs:
        run.chunks.start()
    total = sum(c.transitions for c in configs)

    def report():
        if progress:
            progress(sum(min(r.done, r.config.transitions) for r in runs), total)

    report()
    own = not isinstance(executor, Executor)
    ex = get_executor(executor or "local", workers) if own else executor
    stream = ex.map(_episode_task, _episode_tasks(runs))
    try:
        with stopping.polled():  # a stop signal ends the run between episodes
            while not all(r.finished for r in runs):
                stopping.check()
                try:
                    number, index, episode = next(stream)
                except StopIteration:
                    break
                run = runs[number]
                if run.finished:
                    continue  # in flight when its run completed
                run.add(index, episode)
                report()
    except BaseException as exc:
        with stopping.protected():  # a later signal does not cut the keeping short
            for run in runs:
                run.chunks.flush(run.last_index + 1)  # finished episodes are kept for --resume
                run.chunks.remove_if_empty()  # nothing to resume: no folder that asks for --resume
        if isinstance(exc, stopping.StopRequested):
            kept = [r for r in runs if r.chunks.dir.exists()]
            exc.kept = (f"{sum(r.done for r in kept)} transitions kept in "
                        f"{', '.join(str(r.chunks.dir) for r in kept)} (the same command with --resume continues)"
                        if kept else "no episode had finished: nothing kept")
        raise
    finally:
        stream.close()
        if own:
            ex.close()
    return [run.finish() for run in runs]


def validation_action_sequences(count: int, seed: int = 0, segments: tuple[int, int] = (2, 5),
                                hand=None) -> list[np.ndarray]:
    """Fixed action sequences for sim validation paths, shaped like the real ones:
    a few segments, mostly lateral moves held for hundreds of steps, with
    shorter closing/opening moves between them (long ones would drop the object).
    In the discrete actions of `hand` (None: the T42's)."""
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 7919]))
    params = load_hand(hand)
    actions = discrete_actions(params.n_fingers)
    pushes = {tuple(a) for a in lateral_actions(params)}
    lateral = np.array([tuple(a) in pushes for a in actions])
    weights = np.where(lateral, 4.0, 1.0)
    weights /= weights.sum()
    out = []
    for _ in range(count):
        parts = []
        for _ in range(int(rng.integers(segments[0], segments[1] + 1))):
            k = rng.choice(len(actions), p=weights)
            steps = rng.integers(100, 401) if lateral[k] else rng.integers(20, 101)
            parts.append(np.repeat(actions[k][None], int(steps), axis=0))
        out.append(np.vstack(parts))
    return out


def replay_paths(obj: str, hand, action_seqs, seed: int = 0) -> list[Episode]:
    """Validation paths in the sim: each action sequence replayed from a fresh grasp
    until it ends or the object drops (episode i uses grasp seed (seed, i))."""
    episodes = []
    for i, actions in enumerate(action_seqs):
        hand_seed = np.random.default_rng(episode_seed(seed, i)).integers(2**31)
        sim = SimHand(obj, hand, seed=hand_seed)
        if not sim.grasp():
            continue
        seq = np.asarray(actions, dtype=float)
        episodes.append(_sim_episode(sim, lambda state, step, seq=seq: seq[step], len(seq), i))
    return episodes


def collection_rate(config: CollectionConfig, seconds: float = 5.0) -> float:
    """Simulated transitions per second on this process (a quick benchmark)."""
    t0, n, index = time.perf_counter(), 0, 0
    while time.perf_counter() - t0 < seconds:
        ep = run_episode(config, index)
        n += 0 if ep is None else len(ep)
        index += 1
    return n / (time.perf_counter() - t0)
