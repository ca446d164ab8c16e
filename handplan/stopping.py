"""Stopping a long command: the first Ctrl-C, SIGTERM or SIGHUP asks it to stop, later ones hurry it.

A handler that raises wherever the signal lands (Python's default for Ctrl-C)
is unsafe in long work: inside a pymunk callback cffi swallows the
KeyboardInterrupt and the simulation goes on; inside a worker pool's shutdown
it leaves the pool half shut and the process hangs at exit; raised again while
the first one unwinds, it breaks the clean-up itself. So the handlers that
`handle_signals` installs (`handplan.cli.main` does, for every command) only
record the request while a loop has said it looks for it:

    from handplan import stopping

    with stopping.polled():               # this loop checks between its units of work
        for unit in units:
            stopping.check()              # raises StopRequested once a stop was asked for
            ...                           # a run, a fold, an episode, an epoch, a generation

A second signal hurries: it raises `StopRequested` where it lands, so the
unit under way is dropped rather than finished, except inside `protected()`
(a pool's shutdown, the writes that keep what finished, a planner's search in
OMPL), where it is only recorded; work inside a unit also calls
`stopping.check_hurry()` at safe points (a control step, a sim step, a wait
for a worker), which raises after a second signal whatever swallowed it (cffi
does, in a pymunk callback). The command catches `StopRequested` where it can
keep what finished, says what it kept in `exc.kept`, and lets it go on;
`cli.main` ends with one line and exit status 128 + the first signal's number.
Outside `polled()` (a command with no such loop) the first signal raises
`StopRequested` at once, as Ctrl-C always did, and `check_hurry()` raises too.
No signal after the second raises anything (outside `polled()`, none after the
first), so the clean-up always runs to its end.
"""

from __future__ import annotations

import contextlib
import signal
import sys
import threading

from handplan.errors import HandplanError

__all__ = ["StopRequested", "handle_signals", "polled", "protected", "check", "check_hurry", "stop_requested",
           "STOP_SIGNALS", "signal_name", "last_signal",
           "stopped_status", "run_script"]

#: the signals that stop a command (SIGHUP: the terminal went away)
STOP_SIGNALS = tuple(s for s in (signal.SIGINT, getattr(signal, "SIGTERM", None), getattr(signal, "SIGHUP", None))
                     if s is not None)


class StopRequested(KeyboardInterrupt):
    """A stop signal asked the work to end. `kept` says what was kept (for the command's last line),
    `partial` carries the results that finished to a caller that keeps them.

    A KeyboardInterrupt, so every `except KeyboardInterrupt` that already
    releases a hand or flushes a file treats SIGTERM and SIGHUP as it treats Ctrl-C.
    """

    def __init__(self, signum: int, kept: str = ""):
        super().__init__(signum)
        self.signum = int(signum)
        self.kept = kept
        self.partial = None


class _State:
    def __init__(self):
        self.requested = threading.Event()
        self.hurry = threading.Event()
        self.signum: int | None = None
        self.polling = 0  # depth of `polled()` blocks
        self.protecting = 0  # depth of `protected()` blocks
        self.finished = False  # the command is over: a signal is only recorded
        self.label = "handplan"


_state = _State()


def signal_name(signum: int) -> str:
    try:
        return signal.Signals(signum).name
    except ValueError:
        return f"signal {signum}"


def _notice(text: str) -> None:
    try:
        # off the progress bar's line first, on a terminal
        print(f"{chr(10) if sys.stderr.isatty() else ''}{_state.label}: {text}", file=sys.stderr, flush=True)
    except (OSError, ValueError):  # stderr gone with the terminal (SIGHUP)
        pass


def _on_signal(signum, frame) -> None:
    if _state.finished:
        return
    if not _state.requested.is_set():
        _state.signum = signum
        _state.requested.set()
        if _state.polling == 0 and not _state.protecting:
            raise StopRequested(signum)
        if _state.polling:
            again = "Ctrl-C" if signum == signal.SIGINT else signal_name(signum)
            _notice(f"{signal_name(signum)}: stopping after the work under way, keeping what finished "
                    f"({again} again: stop sooner)")
    elif not _state.hurry.is_set():
        _state.hurry.set()
        if _state.polling:
            _notice(f"{signal_name(signum)} again: dropping the work under way")
            if not _state.protecting:
                raise StopRequested(_state.signum)


def stop_requested() -> bool:
    """True once a stop signal arrived."""
    return _state.requested.is_set()


def last_signal() -> int:
    """The number of the signal that asked for the stop (SIGINT when none did)."""
    return _state.signum or signal.SIGINT


def check() -> None:
    """Raise StopRequested when a stop was asked for: call it between units of work."""
    if _state.requested.is_set():
        raise StopRequested(last_signal())


def check_hurry() -> None:
    """Raise StopRequested when the unit under way must be dropped: a second signal, or a first one
    that no `polled()` loop is there to honour. Call it at safe points inside a unit."""
    if _state.hurry.is_set() or (_state.requested.is_set() and _state.polling == 0):
        raise StopRequested(last_signal())


@contextlib.contextmanager
def polled():
    """Within: the first signal only records the stop (the code checks with `check()`)."""
    _state.polling += 1
    try:
        yield
    finally:
        _state.polling -= 1


@contextlib.contextmanager
def protected():
    """Within: no signal raises, the first included (they are recorded): for work that must not be
    cut half-way."""
    _state.protecting += 1
    try:
        yield
    finally:
        _state.protecting -= 1


def stopped_status(label: str, exc: StopRequested) -> int:
    """Say on stderr, in one line, that a stop signal ended the work (and what was kept); the exit status."""
    kept = f": {exc.kept}" if exc.kept else ""
    print(f"{label}: stopped by {signal_name(exc.signum)}{kept}", file=sys.stderr)
    return 128 + exc.signum


def run_script(main, label: str) -> int:
    """A script's `main()` (a benchmark's) under the stop handlers, as `handplan.cli.main` runs a
    command: a stop signal ends it with one line and exit status 128 + the signal's number, bad
    input (a `HandplanError`) with one line and exit status 2."""
    with handle_signals(label, keep=True):
        try:
            return int(main() or 0)
        except StopRequested as exc:
            return stopped_status(label, exc)
        except HandplanError as exc:
            print(f"{label}: error: {exc}", file=sys.stderr)
            return 2


@contextlib.contextmanager
def handle_signals(label: str = "handplan", keep: bool = False):
    """Install the stop handlers for SIGINT, SIGTERM and SIGHUP (where they are Python's defaults:
    a handler of the caller's, or SIGHUP ignored under nohup, stays) and start with no stop asked.

    `keep`: leave them installed after the block, only recording signals: for the process's own
    command, so a signal while the interpreter exits (joining threads, flushing) never raises.
    """
    global _state
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    _state = _State()
    _state.label = label
    defaults = {signal.SIGINT: signal.default_int_handler}
    replaced = {}
    for sig in STOP_SIGNALS:
        if signal.getsignal(sig) in (signal.SIG_DFL, defaults.get(sig, signal.SIG_DFL)):
            replaced[sig] = signal.signal(sig, _on_signal)
    try:
        yield
    finally:
        if keep:
            _state.finished = True
            # the command has decided its exit status and released what it held: a stop signal while the
            # interpreter shuts down (where Python puts its handlers back to the default: death by the
            # signal) changes nothing; SIGKILL still ends a shutdown that hangs
            for sig in replaced:
                signal.signal(sig, signal.SIG_IGN)
        else:
            for sig, previous in replaced.items():
                if signal.getsignal(sig) is _on_signal:
                    signal.signal(sig, previous)
            _state = _State()  # an in-process caller's later work starts with no stop asked
