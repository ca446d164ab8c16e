"""The real hand's safety limits and the machinery that enforces them.

The limits are constants, not settings: a calibration file or a caller can
not loosen them.

- every commanded actuator angle stays in `ANGLE_LIMITS` (normalized)
- a move is refused while any |load| exceeds `MAX_LOAD` (servo load units)
- above `PAUSE_TEMPERATURE` °C the hand holds still (no new moves) until every
  servo has cooled below `RESUME_TEMPERATURE`
- a `Watchdog` thread releases torque when the control loop stops calling in
- an `ExitGuard` turns SIGTERM/SIGHUP into a normal exit (so `with` blocks and
  `finally` run) and releases at interpreter exit (atexit)
- `uninterrupted` (`DeferredSignals`) runs a release or a close to its end
  whatever signals arrive meanwhile: they are handled after it, never inside
"""

from __future__ import annotations

import atexit
import signal
import threading
import time
from typing import Callable

import numpy as np

ANGLE_LIMITS = (0.02, 0.9)
MAX_LOAD = 280.0
PAUSE_TEMPERATURE = 52.0
RESUME_TEMPERATURE = 49.0  # hysteresis: a servo at 51 °C after a pause is still too warm
MAX_PAUSE_S = 120.0  # a pause longer than this ends the episode ("overheated")
DEFAULT_WATCHDOG_S = 1.0
MAX_WATCHDOG_S = 5.0


def clip_angles(target: np.ndarray) -> tuple[np.ndarray, list[int]]:
    """`target` clipped into ANGLE_LIMITS, and the (0-based) actuators that were clipped."""
    lo, hi = ANGLE_LIMITS
    clipped = np.clip(target, lo, hi)
    return clipped, [k for k in range(len(target)) if clipped[k] != target[k]]


def overload(loads: np.ndarray) -> str | None:
    """Why a move must be refused at these loads ("|loadK| = V > MAX"), or None."""
    for k, v in enumerate(np.abs(np.asarray(loads, dtype=float))):
        if v > MAX_LOAD:
            return f"|load{k + 1}| = {v:.0f} > {MAX_LOAD:.0f}"
    return None


class TemperatureGuard:
    """Pause above PAUSE_TEMPERATURE, resume below RESUME_TEMPERATURE (hysteresis)."""

    def __init__(self):
        self.paused = False
        self.since: float | None = None
        self.reason: str | None = None

    def update(self, temperatures) -> bool:
        t = np.asarray(temperatures, dtype=float)
        hottest = int(np.argmax(t))
        if not self.paused and t[hottest] > PAUSE_TEMPERATURE:
            self.paused, self.since = True, time.monotonic()
            self.reason = f"servo of actuator {hottest + 1} at {t[hottest]:.0f} °C > {PAUSE_TEMPERATURE:.0f} °C"
        elif self.paused and np.all(t < RESUME_TEMPERATURE):
            self.paused, self.since, self.reason = False, None, None
        return self.paused

    @property
    def paused_for(self) -> float:
        return 0.0 if self.since is None else time.monotonic() - self.since


class Watchdog:
    """Calls `on_trip(stalled_s)` once when armed and not kicked for `period_s`.

    A daemon thread polls every `poll_s`; `kick()` is one attribute store, so
    the control loop may call it every tick.
    """

    def __init__(self, period_s: float, on_trip: Callable[[float], None], poll_s: float = 0.05):
        self.period_s = float(period_s)
        self._on_trip = on_trip
        self._poll = min(poll_s, self.period_s / 4)
        self._last = time.monotonic()
        self._armed = False
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="handplan-watchdog", daemon=True)
        self._thread.start()

    def kick(self) -> None:
        self._last = time.monotonic()

    def arm(self) -> None:
        self._last = time.monotonic()
        self._armed = True

    def disarm(self) -> None:
        self._armed = False

    @property
    def armed(self) -> bool:
        return self._armed

    def close(self) -> None:
        self._stop.set()
        if self._thread is not threading.current_thread():
            self._thread.join(timeout=1.0)

    def _run(self) -> None:
        while not self._stop.wait(self._poll):
            stalled = time.monotonic() - self._last
            if self._armed and stalled > self.period_s:
                self._armed = False
                try:
                    self._on_trip(stalled)
                except BaseException:  # the thread must survive a failing release (bus gone, sys.exit)
                    pass


_TERMINATING = tuple(s for s in (getattr(signal, "SIGTERM", None), getattr(signal, "SIGHUP", None)) if s)


def _exit_on_signal(signum, frame):
    # SystemExit unwinds the stack: `with` blocks and `finally` clauses release the hand
    raise SystemExit(128 + signum)


class ExitGuard:
    """While installed: SIGTERM/SIGHUP raise SystemExit, and `on_exit` runs at interpreter exit.

    Signal handlers are only replaced where they are the default (a program
    with its own handler keeps it) and only from the main thread (Python's
    rule). `uninstall()` restores what it replaced.
    """

    def __init__(self, on_exit: Callable[[], None]):
        self._on_exit = on_exit
        self._replaced: dict[int, object] = {}
        atexit.register(self._on_exit)
        if threading.current_thread() is threading.main_thread():
            for sig in _TERMINATING:
                if signal.getsignal(sig) == signal.SIG_DFL:
                    self._replaced[sig] = signal.signal(sig, _exit_on_signal)

    def uninstall(self) -> None:
        atexit.unregister(self._on_exit)
        if threading.current_thread() is threading.main_thread():
            for sig, previous in self._replaced.items():
                if signal.getsignal(sig) is _exit_on_signal:
                    signal.signal(sig, previous)
        self._replaced.clear()


#: the signals a release or a close holds back until it is done
DEFERRED_SIGNALS = tuple(s for s in (getattr(signal, n, None) for n in ("SIGINT", "SIGTERM", "SIGHUP")) if s)


class DeferredSignals:
    """While the block runs, SIGINT/SIGTERM/SIGHUP are noted, not handled; on leaving it each one noted
    reaches the handler it was meant for (once per signal, in arrival order).

    Python runs signal handlers in the main thread, between any two bytecodes:
    a Ctrl-C raising KeyboardInterrupt half-way through a release or a thread's
    join leaves torque on or a thread running into interpreter exit. Elsewhere
    than in the main thread (where no handler runs) the block changes nothing.
    Handlers installed from C (`signal.getsignal` None) and ignored signals
    are left alone.
    """

    def __enter__(self) -> "DeferredSignals":
        self._noted: list[int] = []
        self._saved: dict[int, object] = {}
        if threading.current_thread() is not threading.main_thread():
            return self
        try:
            for sig in DEFERRED_SIGNALS:
                previous = signal.getsignal(sig)
                if previous is not None and previous is not signal.SIG_IGN:
                    self._saved[sig] = signal.signal(sig, self._note)
        except BaseException:  # a signal handled before all were held: nothing stays replaced
            self._restore()
            raise
        return self

    def _note(self, signum, frame) -> None:
        if signum not in self._noted:
            self._noted.append(signum)

    def _restore(self) -> None:
        for sig, previous in self._saved.items():
            signal.signal(sig, previous)
        self._saved = {}

    def __exit__(self, *exc) -> None:
        self._restore()
        for sig in self._noted:
            signal.raise_signal(sig)  # its own handler runs now (SIG_DFL: what it would have done)


def uninterrupted(fn: Callable[[], object], attempts: int = 3):
    """Run `fn` to completion even if Ctrl-C or SIGTERM arrives meanwhile; their handlers run afterwards.

    A release interrupted half-way would leave torque on; the interruption is
    postponed (`DeferredSignals`), not lost. One that came before the signals
    were held (`fn` has not started) is re-raised once `fn` has run.
    """
    pending: BaseException | None = None
    result = None
    for _ in range(attempts):
        done = False
        try:
            with DeferredSignals():
                result = fn()
                done = True
        except (KeyboardInterrupt, SystemExit) as exc:
            if done:  # a held signal's handler, once fn was done
                raise
            pending = pending or exc
            continue
        break
    if pending is not None:
        raise pending
    return result
