"""Collecting transitions on the real hand, unattended: grasp, act, detect the end, release, reset, again.

The same strategies (`naive`, `shoot`; discrete or continuous actions), chunk
writer and dataset as sim collection (`handplan.collection.sim`), run at the
hand's control period (10 Hz) on a `RealHand`:

    hand.reset(); hand.grasp()             # torque on, open, close to the grasp load
    observe -> action -> apply -> wait for the tick -> observe ...   (`handplan.hardware.loop`, the one loop)
    until the `EndDetector` names the end (drop, limit, fault, heat) or the step cap
    release (torque off) -> cool down if hot -> the `Reset` puts the object back

Every step keeps its time stamp (Unix s) and `STEP_FLAGS` (late, missing,
marker lost: the NaN stay); each chunk records why each of its episodes ended
(`episode_ends` in its metadata, merged into the dataset's). The hand is never
left gripping while the loop waits: it is released before a reset or a
cool-down. Whatever ends a run early (Ctrl-C, SIGTERM, a pause, an error)
keeps what was recorded (the episode under way too, ended "interrupted") in
the chunks, so `resume=True` continues with nothing lost or repeated; a
SIGKILL loses at most the chunk being filled. A finished run puts the object
back after its last episode too (unless an operator does the resets), so the
next run starts with a grasp, not a reset.

A pause (`CollectionPaused`: a reset that failed, the hand or camera gone, the
servos not cooling) stops the run the same way, with the finished episodes on
disk and a message saying what it waited for.
"""

from __future__ import annotations

import itertools
import json
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterator

import numpy as np

from handplan.collection.sim import RUN_KEY, ActionPolicy, ChunkWriter, CollectionConfig, episode_seed
from handplan.data.dataset import Dataset
from handplan.data.transitions import STEP_FLAGS, Episode
from handplan.sim.hand_params import load_hand
from handplan.hardware.loop import EpisodeRecord, episode_loop
from handplan.errors import HandplanError, InputError
from handplan.hardware.episodes import (
    EndDetector, GraspRegion, object_in_region, observation_flags,
)
from handplan.hardware.hand import StopReason
from handplan.hardware.resets import Reset, ResetFailed, wait_until
from handplan.hardware.safety import PAUSE_TEMPERATURE, RESUME_TEMPERATURE, uninterrupted
from handplan.layout import CONTROL_PERIOD, T42_LAYOUT
from handplan.outputs import save_or_keep

#: the metadata a resumed real run must share with the interrupted one
REAL_RUN_KEY = RUN_KEY + ("collected_on",)
GRASP_ATTEMPTS = 3  # failed grasps in a row (with a reset between) before the run pauses
HAND_ATTEMPTS = 3  # failed resets of the hand (bus, servo) in a row before the run pauses
COOLDOWN_TIMEOUT_S = 1800.0
_STILL_MM = 2.0  # the object counts as put back once it moves less than this over `_STILL_FRAMES` frames
_STILL_FRAMES = 3
_LOOK_FRAMES = 2 * _STILL_FRAMES  # observations the look before a grasp may take to see the object still
_LOOK_TIMEOUT_S = 10.0  # however slow they are, the look ends after this


class CollectionPaused(HandplanError):
    """The run stopped waiting for something it cannot fix itself; its episodes are on disk."""


@dataclass
class RunStats:
    """What the terminal and the summary report."""

    transitions: int = 0
    episodes: int = 0
    ends: Counter = field(default_factory=Counter)
    drops: int = 0
    grasp_failures: int = 0
    periods: list = field(default_factory=list)  # s between consecutive observations within episodes
    flagged: Counter = field(default_factory=Counter)
    temperatures: tuple = (float("nan"), float("nan"))
    cooldowns: int = 0
    status: str = ""

    @property
    def rate_hz(self) -> float | None:
        return 1.0 / float(np.mean(self.periods)) if self.periods else None

    def to_dict(self) -> dict:
        p = np.asarray(self.periods, dtype=float)
        return {
            "transitions_recorded": self.transitions, "episodes_recorded": self.episodes,
            "end_reasons": dict(self.ends), "drops": self.drops, "grasp_failures": self.grasp_failures,
            "control_rate_hz": None if not len(p) else round(1.0 / float(p.mean()), 3),
            "period_median_ms": None if not len(p) else round(1e3 * float(np.median(p)), 2),
            "period_p95_ms": None if not len(p) else round(1e3 * float(np.percentile(p, 95)), 2),
            "flagged_steps": dict(self.flagged), "cooldowns": self.cooldowns,
            "max_temperature_c": (None if not np.isfinite(self.temperatures).any()
                                  else float(np.nanmax(self.temperatures))),
        }


class RealCollector:
    """Runs episodes on an open `RealHand`: the grasp, the control loop, the end, the reset."""

    def __init__(self, hand, reset: Reset, region: GraspRegion, period: float = CONTROL_PERIOD,
                 say: Callable[[str], None] = print, on_step: Callable[[RunStats], None] | None = None,
                 cooldown_timeout_s: float = COOLDOWN_TIMEOUT_S):
        if not 0.0 < period <= 1.0:
            raise InputError("period", None, f"expected 0 < period <= 1 s, got {period}")
        self.hand, self.reset, self.region, self.period = hand, reset, region, float(period)
        self.say, self.on_step = say, on_step
        self.cooldown_timeout_s = float(cooldown_timeout_s)
        #: the hand's row columns (a hand of d fingers: `hand_layout(d)`)
        self.layout = getattr(hand, "layout", T42_LAYOUT)
        self.detector = EndDetector(region, hand.calibration.grasp_load, layout=self.layout)
        self.stats = RunStats()
        self._record = EpisodeRecord()  # the episode under way
        self._flags: list[int] = []  # its steps' STEP_FLAGS

    # --- one episode ---------------------------------------------------------------

    def check_camera(self, timeout_s: float = 5.0) -> None:
        """A one-line error unless the camera sees the hand's base marker within `timeout_s`."""
        end, why = time.monotonic() + timeout_s, "no frame"
        while time.monotonic() < end:
            reading = self.hand.pose_source.read() if self.hand.pose_source is not None else None
            if reading is None:
                raise InputError("camera", None, "collecting needs the camera: the object's pose is the data")
            why = reading.reason or ""
            if reading.valid or "base" not in why:
                return
            time.sleep(self.period)
        raise InputError("camera", "markers", f"the camera does not see the hand ({why}); check the view")

    def prepare(self) -> None:
        """Cool, open, grasp: the hand holds the object when this returns (CollectionPaused when it cannot)."""
        failures = 0
        while True:
            self._cool_down()
            if not self.object_in_place():
                self.say("the object is not in the grasp region")
                self.put_back()
            self._reset_hand()
            if self.hand.pose_source is not None and hasattr(self.hand.pose_source, "reset"):
                self.hand.pose_source.reset()  # a new grasp: forget the markers' jump history
            self._status("grasping")
            if self.hand.grasp():
                return
            failures += 1
            self.stats.grasp_failures += 1
            why = self.hand.stop_reason or "the grasp load was not reached"
            self.hand.release()
            if failures >= GRASP_ATTEMPTS:
                raise CollectionPaused(f"{failures} grasps in a row failed (last: {why}); check the object and the "
                                       "hand")
            self.say(f"the grasp failed ({why}); putting the object back and trying again")
            self.put_back()

    def episode(self, index: int, actions: Callable[[], np.ndarray] | Iterator,
                max_steps: int) -> tuple[Episode | None, StopReason]:
        """Act from the grasp until the end: (the recorded episode or None, why it ended).

        `actions`: a policy (called once per step) or an iterator of actions (a test path).
        """
        hand = self.hand
        self._record, self._flags = EpisodeRecord(), []
        self.detector.start()
        next_action = actions if callable(actions) else iter(actions).__next__
        seen = {"flags": 0, "previous": 0, "at": time.time()}  # the latest observation's STEP_FLAGS and time

        def act(state, step):
            try:
                return np.asarray(next_action(), dtype=float)
            except StopIteration:
                return StopReason("actions_done", "the test path's actions ran out")

        def on_observe(row, late):
            late = late or self._pose_age(time.monotonic()) > self.period
            seen["previous"], seen["flags"], seen["at"] = seen["flags"], observation_flags(row, late, self.layout), \
                time.time()
            if hand.last_status is not None:
                self.stats.temperatures = tuple(hand.last_status.temperatures)
            # (the heat is not looked at here: a hand too hot holds still at its next apply, and the loop ends
            # the episode then; its pause flag stays up until that apply, so it would end every episode at once)
            return self.detector.check(row)

        def on_step(step, state, sent, nxt):
            flags = seen["previous"] | seen["flags"]  # what was wrong with either end of the step
            self._flags.append(flags)
            for name, bit in STEP_FLAGS.items():
                if flags & bit:
                    self.stats.flagged[name] += 1
            self.stats.periods.append(seen["at"] - self._record.stamps[-1])
            if self.on_step:
                self.on_step(self.stats)

        self.say(f"episode {index}: grasped, collecting (at most {max_steps} steps)")
        self._status("collecting")
        reason = episode_loop(hand, act, max_steps=max_steps, period=self.period, record=self._record,
                              on_observe=on_observe, on_step=on_step)
        episode = self.take_episode(index, failed=reason.is_failure)
        self.say(f"episode {index}: {len(episode) if episode else 0} steps, ended by {reason}")
        self.stats.ends[reason.kind] += 1
        if reason.is_drop:
            self.stats.drops += 1
        hand.release()  # never left gripping while the loop waits for what comes next
        return episode, reason

    def _pose_age(self, now: float) -> float:
        """How old the camera's reading in the last observation is (0 when the source cannot tell)."""
        age = getattr(self.hand.pose_source, "age", None)
        return age(now) if age is not None else 0.0

    @property
    def steps_under_way(self) -> int:
        """Transitions recorded in the episode under way."""
        return len(self._flags)

    def take_episode(self, index: int, failed: bool = False) -> Episode | None:
        """The steps recorded so far as episode `index` (None when there are none); forgets them."""
        record, flags = self._record, self._flags
        self._record, self._flags = EpisodeRecord(), []
        n = len(flags)  # the steps recorded in full (an interruption may land between the two)
        if not n:
            return None
        self.stats.transitions += n
        self.stats.episodes += 1
        return Episode(np.array(record.states[:n]), np.array(record.actions[:n], dtype=float),
                       np.array(record.next_states[:n]), np.array(record.stamps[:n]), episode_number=index,
                       failed=failed, step_flags=np.array(flags, dtype=np.uint8), layout=self.layout)

    # --- between episodes ---------------------------------------------------------

    def put_back(self) -> None:
        """The hand released and open, the reset puts the object back (CollectionPaused when it fails)."""
        self.hand.release()
        self._check_hand()  # a dead servo would keep the hand from opening: say so instead of waiting
        self._status(f"reset: {self.reset.name}")
        try:
            self.reset(self.wait_for_object, self.say)
        except ResetFailed as exc:
            raise CollectionPaused(f"reset failed: {exc}") from None

    def object_in_place(self) -> bool:
        """True when the camera sees the object still in the grasp region within `_LOOK_FRAMES`
        observations: counted, not timed, so a slow camera or bus (a loaded machine) still gets the
        frames the answer needs."""
        failed = itertools.count(1)
        return self.wait_for_object(_LOOK_TIMEOUT_S, lambda: next(failed) >= _LOOK_FRAMES)

    def wait_for_object(self, timeout_s: float, stop: Callable[[], bool]) -> bool:
        """True once the camera sees the object still in the grasp region (the hand is not touched)."""
        recent: list[np.ndarray] = []

        def ready() -> bool:
            row = self.hand.observe()
            if not object_in_region(row, self.region):
                recent.clear()
                return False
            recent.append(np.asarray(row[:2], dtype=float))
            del recent[:-_STILL_FRAMES]
            moved = max(float(np.hypot(*(p - recent[0]))) for p in recent)
            return len(recent) == _STILL_FRAMES and moved < _STILL_MM

        return wait_until(ready, timeout_s, stop, self.period)

    def _check_hand(self) -> None:
        """Both servos answer (a reading), or CollectionPaused after a few tries."""
        for attempt in range(1, HAND_ATTEMPTS + 1):
            try:
                self.hand.status()
                return
            except HandplanError as exc:
                if attempt == HAND_ATTEMPTS:
                    raise CollectionPaused(f"the hand does not answer ({exc}); check power and cable") from None
                time.sleep(0.5)

    def _reset_hand(self) -> None:
        """Torque on and open; a bus or servo that keeps failing pauses the run."""
        for attempt in range(1, HAND_ATTEMPTS + 1):
            try:
                self.hand.reset()
                return
            except HandplanError as exc:
                self.hand.release()
                if attempt == HAND_ATTEMPTS:
                    raise CollectionPaused(f"the hand does not answer ({exc}); check power and cable") from None
                self.say(f"resetting the hand failed ({exc}); retrying")
                time.sleep(0.5)

    def _temperatures(self) -> np.ndarray | None:
        try:
            return np.asarray(self.hand.status().temperatures, dtype=float)
        except HandplanError:
            return None

    def _cool_down(self) -> None:
        """With torque off, wait until every servo is below the resume temperature (if one is too hot)."""
        t = self._temperatures()
        # the hand's own pause clears at its next move: here the temperatures decide
        if t is None or t.max() <= PAUSE_TEMPERATURE and not (self.hand.paused and t.max() >= RESUME_TEMPERATURE):
            return
        self.hand.release()
        self.stats.cooldowns += 1
        end = time.monotonic() + self.cooldown_timeout_s
        while t is None or t.max() >= RESUME_TEMPERATURE:
            if time.monotonic() > end:
                raise CollectionPaused(f"the servos did not cool below {RESUME_TEMPERATURE:.0f} °C in "
                                       f"{self.cooldown_timeout_s:.0f} s")
            if t is not None:
                self.stats.temperatures = tuple(t)
                self._status(f"cooling: {', '.join(f'{v:.0f}' for v in t)} °C, resuming below "
                             f"{RESUME_TEMPERATURE:.0f} °C (torque off)")
            time.sleep(max(self.period, 0.5))
            t = self._temperatures()
        self.say(f"the servos cooled to {', '.join(f'{v:.0f}' for v in t)} °C; resuming")

    def _status(self, text: str) -> None:
        if text != self.stats.status and text.startswith(("cooling", "reset")):
            self.say(text)
        self.stats.status = text
        if self.on_step:
            self.on_step(self.stats)


# --- whole runs -----------------------------------------------------------------------


@dataclass(frozen=True)
class RealRun:
    """Where and how a run on the real hand happens (the config says what it collects)."""

    hand: Callable[[], object]  # opens the RealHand (a context manager)
    reset: Reset
    region: GraspRegion | None = None  # default: around the sim preset's palm centre
    period: float = CONTROL_PERIOD
    cooldown_timeout_s: float = COOLDOWN_TIMEOUT_S


def real_metadata(config: CollectionConfig, hand, extra: dict | None = None) -> dict:
    meta = config.metadata(load_hand(hand.calibration.hand).to_dict())
    meta.update(collected_on="real hand", calibration=hand.calibration.to_dict(), **(extra or {}))
    return json.loads(json.dumps(meta, default=float))


def _region(run: RealRun, hand) -> GraspRegion:
    if run.region is not None:
        return run.region

    return GraspRegion.around(load_hand(hand.calibration.hand).palm_center)


def collect_real(config: CollectionConfig, run: RealRun, out: str | Path, resume: bool = False,
                 chunk_transitions: int = 20_000, say: Callable[[str], None] = print,
                 on_step: Callable[[RunStats, int], None] | None = None) -> tuple[Dataset, RunStats]:
    """Collect `config.transitions` on the real hand into `out` (atomically); the dataset and the run's figures.

    `on_step(stats, done)` after every step (done: transitions in the dataset so far).
    """
    config.validate()
    out = _prepared_out(out, chunk_transitions)
    with run.hand() as hand:
        meta = real_metadata(config, hand)
        ends: dict[str, str] = {}
        chunks = ChunkWriter(out, meta, chunk_transitions, key=REAL_RUN_KEY,
                             chunk_metadata=lambda eps: {"episode_ends": {str(e.episode_number): ends.get(
                                 str(e.episode_number)) for e in eps}})
        episodes, index = chunks.existing(resume)
        for m in chunks.resumed_metadata:
            ends.update(m.get("episode_ends") or {})
        done = sum(len(e) for e in episodes)
        chunks.start()
        region = _region(run, hand)
        collector = RealCollector(hand, run.reset, region, run.period, say,
                                  (lambda s: on_step(s, done + collector.steps_under_way)) if on_step else None,
                                  run.cooldown_timeout_s)
        try:
            collector.check_camera()
            if done:
                say(f"resuming: {done} transitions in {len(episodes)} episodes on disk, next episode {index}")
            while done < config.transitions:
                policy = ActionPolicy(config, np.random.default_rng(episode_seed(config.seed, index).spawn(2)[1]))
                collector.prepare()
                ep, reason = collector.episode(index, policy, min(config.max_episode_steps, config.transitions - done))
                ends[str(index)] = str(reason)
                index += 1
                if ep is not None:
                    episodes.append(ep)
                    done += len(ep)
                    chunks.add(ep, index)
                if done < config.transitions:
                    collector.put_back()
        except BaseException as stop:  # whatever ends the run (Ctrl-C, a pause, a bug), what it recorded stays
            ep = collector.take_episode(index)  # the episode under way, up to the interruption
            if ep is not None:
                ends[str(index)] = f"interrupted: {type(stop).__name__}"
                chunks.pending.append(ep)
                index += 1
            uninterrupted(lambda: _keep(chunks, index))
            if collector.stats.transitions:
                say(f"stopped: {collector.stats.transitions} transitions recorded in this session, all kept in "
                    f"{chunks.dir}" + (f" (the episode under way: {len(ep)} steps)" if ep is not None else ""))
            raise
        chunks.flush(index)
        meta["episode_ends"] = {str(e.episode_number): ends.get(str(e.episode_number)) for e in episodes}
        meta["run"] = collector.stats.to_dict()
        dataset = Dataset.from_episodes(episodes, meta)
        save_or_keep(out, dataset.save)  # the chunks stay for --resume when this fails
        chunks.remove()
        _leave_object_back(collector, run.reset, say)
        return dataset, collector.stats


def _leave_object_back(collector: RealCollector, reset: Reset, say: Callable[[str], None]) -> None:
    """After the last episode, the object put back, as after every other one: the next run then starts
    with it in the grasp region instead of with a reset. Not with an operator (a finished run does not
    wait for a person) and never failing the finished run."""
    if getattr(reset, "needs_operator", False):
        return
    try:
        collector.put_back()
    except (CollectionPaused, KeyboardInterrupt) as exc:
        say(f"the object was not put back after the last episode ({exc or 'interrupted'}); the next run resets "
            "it first")


def _keep(chunks: ChunkWriter, next_index: int) -> None:
    """The queued episodes on disk; no chunk folder (that would ask for --resume) when nothing is in it."""
    chunks.flush(next_index)
    chunks.remove_if_empty()


def record_paths_real(action_seqs: list[np.ndarray], run: RealRun, out: str | Path,
                      write: Callable[[list[Episode], dict], None], resume: bool = False,
                      metadata: dict | None = None, say: Callable[[str], None] = print,
                      on_step: Callable[[RunStats, int], None] | None = None) -> tuple[list[Episode], RunStats]:
    """Test paths on the real hand: each action sequence from a fresh grasp until it ends or the episode does.

    Each path is kept on disk as it finishes (`out`'s chunk folder), so an
    interrupted recording resumes at the next path. `write(paths, metadata)`
    writes the output (episode i is sequence i) before the chunks go.
    Returns the paths and the run's figures.
    """
    out = _prepared_out(out, 1)
    with run.hand() as hand:
        config = CollectionConfig(object=(metadata or {}).get("object", "cyl35"), hand=hand.calibration.hand,
                                  strategy="naive", seed=0)
        meta = real_metadata(config, hand, dict(metadata or {}, strategy="validation", paths=len(action_seqs)))
        ends: dict[str, str] = {}
        chunks = ChunkWriter(out, meta, 1, key=("object", "strategy", "paths", "replayed", "collected_on"),
                             chunk_metadata=lambda eps: {"episode_ends": {str(e.episode_number): ends.get(
                                 str(e.episode_number)) for e in eps}})
        episodes, index = chunks.existing(resume)
        for m in chunks.resumed_metadata:
            ends.update(m.get("episode_ends") or {})
        chunks.start()
        collector = RealCollector(hand, run.reset, _region(run, hand), run.period, say,
                                  (lambda s: on_step(s, index)) if on_step else None, run.cooldown_timeout_s)
        try:
            collector.check_camera()
            while index < len(action_seqs):
                collector.prepare()
                seq = np.asarray(action_seqs[index], dtype=float)
                ep, reason = collector.episode(index, iter(seq), len(seq) + 1)  # ends "actions_done"
                ends[str(index)] = str(reason)
                index += 1
                if ep is not None:
                    episodes.append(ep)
                    chunks.add(ep, index)
                chunks.flush(index)  # a path with nothing recorded still moves the index on
                if index < len(action_seqs):
                    collector.put_back()
        except BaseException:  # whatever ends the recording, the finished paths stay
            uninterrupted(lambda: _keep(chunks, index))  # the path under way is not kept: it must be whole
            raise
        meta["episode_ends"] = dict(ends)
        meta["run"] = collector.stats.to_dict()
        write(episodes, meta)
        chunks.remove()
        _leave_object_back(collector, run.reset, say)
        return episodes, collector.stats


def _prepared_out(out, chunk_transitions: int) -> Path:
    if chunk_transitions < 1:
        raise InputError("chunk", None, f"expected a positive count, got {chunk_transitions}")
    out = Path(out)
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise InputError(out, None, f"cannot create folder {out.parent}: {exc.strerror}") from None
    return out
