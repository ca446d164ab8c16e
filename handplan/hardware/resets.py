"""Putting the object back in the real hand between episodes (`collect --real --reset`).

The hand has released and stands open (torque off) when a reset starts; it
ends once the object is back where the hand can grasp it:

- `operator` (default): ask on the terminal, wait for Enter or for the camera
  to see the object still in the grasp region;
- `command:CMD`: run CMD (a shell command: a robot arm, a conveyor) and wait for
  it to exit 0 within `timeout` s, then for the object to be seen. CMD runs
  in its own process group, ended when CMD exits or times out (whatever it
  left running goes with it) and when the collector dies, even by SIGKILL;
- `emulator`: ask `handplan hand emulate` on the hand's port to offer the
  object again, then wait for it to be seen (`handplan.emulator.reset`: the
  command passes it in, `named`; this package never imports the emulator).

A reset that fails raises `ResetFailed` with what went wrong; the collector
pauses on it (finished episodes are on disk) instead of grasping at nothing.
The operator reset fails at once when standard input is closed: nobody could
press Enter.
"""

from __future__ import annotations

import math
import os
import re
import select
import signal
import subprocess
import sys
import tempfile
import time
from typing import Callable, Protocol

from handplan.errors import HandplanError, InputError

RESET_KINDS = ("operator", "command:CMD")  # and what `parse_reset(named=...)` adds
DEFAULT_TIMEOUT_S = 60.0
MAX_TIMEOUT_S = 86_400.0
_OUTPUT_TAIL = 300  # characters of a failed command's output quoted in the message
_OUTPUT_READ = 4096  # bytes read from the end of its output (a command may print a lot)
_GROUP_GRACE_S = 1.0  # a command's processes have this long after SIGTERM before SIGKILL
#: escape sequences (colours, cursor moves, titles) stripped from a command's output before it is quoted
_ESCAPES = re.compile(r"\x1b(\[[0-?]*[ -/]*[@-~]|\][^\x07\x1b]*(\x07|\x1b\\)?|[@-_])")
#: run beside a reset command: when its standard input ends (the collector gone, however it
#: died), it kills the command's process group
_GUARDIAN = """
import os, signal, sys
os.read(0, 1)
try:
    os.killpg(int(sys.argv[1]), signal.SIGKILL)
except OSError:
    pass
"""


class ResetFailed(HandplanError):
    """The object could not be put back; the collection pauses."""


#: `wait(timeout_s, stop)`: True once the camera sees the object back in the grasp region
#: (False at the timeout or when `stop()` turns True)
ObjectWait = Callable[[float, Callable[[], bool]], bool]


class Reset(Protocol):
    name: str
    needs_operator: bool  # a person puts the object back (False when absent: it happens by itself)

    def __call__(self, wait_for_object: ObjectWait, say: Callable[[str], None]) -> None:
        """Put the object back; raise ResetFailed when that did not happen."""


class OperatorReset:
    name = "operator"
    needs_operator = True

    def __init__(self, stdin=None):
        self.stdin = stdin if stdin is not None else sys.stdin

    def __call__(self, wait_for_object: ObjectWait, say: Callable[[str], None]) -> None:
        say("waiting for the operator: put the object back between the fingers, then press Enter "
            "(or leave it there: the camera sees it)")
        pressed = []

        def enter() -> bool:
            if pressed:
                return True
            try:
                ready, _, _ = select.select([self.stdin], [], [], 0)
            except (ValueError, OSError, TypeError):
                ready, closed = [], True
            else:
                closed = False
            if ready:
                closed = self.stdin.readline() == ""
                pressed.append(not closed)
            if closed:  # nobody can press Enter: waiting for one would never end
                raise ResetFailed("standard input is closed, so no operator can press Enter; run from a "
                                  "terminal, or pass --reset command:CMD")
            return bool(pressed)

        while not wait_for_object(3600.0, enter):
            if pressed:
                return  # Enter: the operator says it is there (the grasp will tell)


def checked_timeout(timeout_s, source: str = "reset_timeout") -> float:
    """A reset's timeout in seconds: finite, positive, at most a day (one-line InputError otherwise)."""
    t = float(timeout_s)
    if not (math.isfinite(t) and 0.0 < t <= MAX_TIMEOUT_S):
        raise InputError(source, None, f"expected a number of seconds in (0, {MAX_TIMEOUT_S:g}], got {timeout_s}")
    return t


def quoted_output(raw: bytes, limit: int = _OUTPUT_TAIL) -> str:
    """A command's output as a message quotes it: invalid UTF-8 replaced, escape sequences and other
    unprintable characters gone, one line, its last `limit` characters."""
    text = _ESCAPES.sub("", raw.decode("utf-8", errors="replace"))
    text = " ".join("".join(c if c.isprintable() else " " for c in text).split())
    return text if len(text) <= limit else "..." + text[-(limit - 3):]


class CommandReset:
    def __init__(self, command: str, timeout_s: float = DEFAULT_TIMEOUT_S):
        if not command.strip():
            raise InputError("reset", None, "command: needs a command, e.g. command:'./put_back.sh'")
        self.command = command
        self.timeout_s = checked_timeout(timeout_s)
        self.name = f"command {command!r}"

    def __call__(self, wait_for_object: ObjectWait, say: Callable[[str], None]) -> None:
        say(f"waiting for the reset command {self.command!r} to exit (at most {self.timeout_s:g} s)")
        with tempfile.TemporaryFile() as stdout, tempfile.TemporaryFile() as stderr:
            # files, not pipes: a background child the command leaves would hold a pipe open
            status = run_in_own_group(self.command, self.timeout_s, stdout, stderr)
            out = quoted_output(_tail(stderr)) or quoted_output(_tail(stdout))
        if status is None:
            raise ResetFailed(f"the reset command {self.command!r} did not exit within {self.timeout_s:g} s")
        if status != 0:
            raise ResetFailed(f"the reset command {self.command!r} exited with status {status}"
                              + (f": {out}" if out else ""))
        say("waiting for the camera to see the object in the grasp region")
        if not wait_for_object(self.timeout_s, lambda: False):
            raise ResetFailed(f"the reset command {self.command!r} exited 0 but the camera does not see the object "
                              f"in the grasp region after {self.timeout_s:g} s")


def run_in_own_group(command: str, timeout_s: float, stdout, stderr) -> int | None:
    """Run the shell `command` in a process group of its own; its exit status, None after `timeout_s`.

    Whatever the command leaves running (background children) is ended with
    it, and a guardian process ends the group if this process dies first.
    ResetFailed when the command cannot start.
    """
    guard_read, guard_write = os.pipe()  # not inherited: only the guardian gets the read end
    try:
        proc = subprocess.Popen(command, shell=True, stdout=stdout, stderr=stderr, start_new_session=True)
    except OSError as exc:
        os.close(guard_read)
        os.close(guard_write)
        raise ResetFailed(f"the reset command {command!r} could not run: {exc}") from None
    guardian = None
    try:
        guardian = subprocess.Popen([sys.executable, "-c", _GUARDIAN, str(proc.pid)], stdin=guard_read,
                                    stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
        # exited but not reaped: its pid, the group's id, cannot be reused while the group is ended
        exited = wait_until(lambda: _exited(proc.pid), timeout_s, lambda: False, 0.02)
        _end_group(proc)
        return proc.returncode if exited else None
    finally:
        if proc.returncode is None:
            _end_group(proc)
        if guardian is not None:
            guardian.kill()
            guardian.wait()
        os.close(guard_read)
        os.close(guard_write)


def _exited(pid: int) -> bool:
    return os.waitid(os.P_PID, pid, os.WEXITED | os.WNOHANG | os.WNOWAIT) is not None


def _group_alive(pgid: int) -> bool:
    try:
        os.killpg(pgid, 0)
        return True
    except ProcessLookupError:
        return False
    except PermissionError:  # a member changed user: still there
        return True


def _end_group(proc: subprocess.Popen) -> None:
    """End the command's process group: SIGTERM, then SIGKILL to what is left after a grace period."""
    pgid = proc.pid
    deadline = time.monotonic() + _GROUP_GRACE_S
    _signal_group(pgid, signal.SIGTERM)
    try:
        proc.wait(timeout=_GROUP_GRACE_S)  # reaped, the shell no longer counts as a member
    except subprocess.TimeoutExpired:
        pass
    if proc.returncode is None or not wait_until(lambda: not _group_alive(pgid),
                                                 max(0.0, deadline - time.monotonic()), lambda: False, 0.02):
        _signal_group(pgid, signal.SIGKILL)
    proc.wait()


def _signal_group(pgid: int, sig: int) -> None:
    try:
        os.killpg(pgid, sig)
    except OSError:  # already gone
        pass


def _tail(f) -> bytes:
    size = f.seek(0, os.SEEK_END)
    f.seek(max(0, size - _OUTPUT_READ))
    return f.read()


def parse_reset(spec: str | None, timeout_s: float = DEFAULT_TIMEOUT_S,
                named: dict[str, Callable[[float], Reset]] | None = None) -> Reset:
    """The reset a `--reset` value names; `named` adds resets made elsewhere, each from the timeout
    (the emulator's: `handplan.emulator.reset`)."""
    spec = (spec or "operator").strip()
    checked_timeout(timeout_s)
    if spec == "operator":
        return OperatorReset()
    if spec in (named or {}):
        return named[spec](timeout_s)
    if spec.startswith("command:"):
        return CommandReset(spec[len("command:"):], timeout_s)
    raise InputError("reset", None, f"expected one of {', '.join(RESET_KINDS + tuple(named or ()))}, got {spec!r}")


def wait_until(ready: Callable[[], bool], timeout_s: float, stop: Callable[[], bool], poll_s: float) -> bool:
    """Poll `ready()` every `poll_s` until it holds (True) or `timeout_s` passes or `stop()` (False)."""
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if ready():
            return True
        if stop():
            return False
        time.sleep(poll_s)
    return ready()
