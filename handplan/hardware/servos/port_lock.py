"""One process per servo port: an exclusive lock on the serial device itself.

Two processes on one bus drive the same hand: each one's moves are the
other's surprises, and both runs end in faults. `PortLock(port).acquire()`
takes `flock(LOCK_EX)` on the device (the lock pyserial's `exclusive=True`
takes, so other programs that ask for exclusive use respect it too). The
lock belongs to the device's inode, so a second process is refused whatever
name it reaches the device by (a symlink, /dev/serial/by-id/...), whichever
user runs it; and the kernel drops it when its holder dies, however it dies
(SIGKILL included): there is no lock file to go stale.

A second opener is refused before it sends a byte, with a one-line
`PortInUse` naming the holder: its pid and command line (from /proc/locks).
A lock that outlived the process that took it (a descriptor inherited by a
child forked without exec that lives on) has no live holder to name and
does not block: `acquire()` goes on without it (`stale` is True). The lock's
descriptor is closed in children forked by this process, so a fork does not
keep the port locked after its parent exits.

    lock = PortLock("/dev/ttyUSB0").acquire()   # PortInUse if a live process holds it
    ...                                         # open the port, drive the hand
    lock.release()
"""

from __future__ import annotations

import fcntl
import os

from handplan.errors import InputError, one_line

_LOCKS_TABLE = "/proc/locks"
_COMMAND_CHARS = 120
#: tries at the lock while the holder it failed on is gone from the lock table by the time it is read
_LOOKS = 50
_held: set[int] = set()  # descriptors of the locks this process holds


class PortInUse(InputError):
    """The port is locked by another live process (`pid`, `command`: None when unknown)."""

    def __init__(self, port: str, pid: int | None, command: str | None):
        self.port, self.pid, self.command = port, pid, command
        if pid is None:
            who = "another process"
        elif pid == os.getpid():
            who = f"this process (pid {pid})"
        else:
            who = f"pid {pid}" + (f" ({command})" if command else "")
        #: who holds the port, as the message names it
        self.holder = who
        super().__init__("--port", None, f"{port} is in use by {who}: one process per hand; stop it first "
                                         "(it releases the torque as it exits)")


class PortLock:
    """The exclusive lock on one serial device (see the module docstring)."""

    def __init__(self, port: str):
        self.port = str(port)
        self._fd: int | None = None
        #: True when the device was locked by a process that is gone (the lock could not be taken)
        self.stale = False

    @property
    def held(self) -> bool:
        return self._fd is not None

    def acquire(self) -> "PortLock":
        """Lock the device; PortInUse if a live process holds it, OSError if it cannot be opened."""
        if self._fd is not None:
            return self
        # O_NONBLOCK: a tty without carrier would block open(); O_NOCTTY: never our controlling terminal
        fd = os.open(self.port, os.O_RDONLY | os.O_NOCTTY | os.O_NONBLOCK | os.O_CLOEXEC)
        if not os.isatty(fd):  # not a serial line (/dev/null, a file): opening it as a port fails next
            os.close(fd)
            return self
        for look in range(_LOOKS):
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                break
            except BlockingIOError:
                pid = lock_holder(fd)
                if pid is None and look < _LOOKS - 1:
                    # no holder in the table: the lock went between the two looks (a dying process's
                    # files closing, the moment a guardian takes over); look again
                    continue
                os.close(fd)
                if pid is not None and not _alive(pid):
                    self.stale = True
                    return self
                raise PortInUse(self.port, pid, command_of(pid) if pid is not None else None) from None
            except OSError:
                os.close(fd)  # a device that cannot be locked (no flock support): nothing to respect
                return self
        self._fd = fd
        _held.add(fd)
        return self

    def release(self) -> None:
        """Drop the lock. Idempotent."""
        fd, self._fd = self._fd, None
        if fd is not None and fd in _held:  # not closed already by a fork (see _close_in_child)
            _held.discard(fd)
            os.close(fd)


def lock_holder(fd: int) -> int | None:
    """The pid that took the flock held on the file open as `fd` (0: a process that is gone), or None."""
    info = os.fstat(fd)
    wanted = (os.major(info.st_dev), os.minor(info.st_dev), info.st_ino)
    try:
        with open(_LOCKS_TABLE) as f:
            lines = f.read().splitlines()
    except OSError:
        return None
    for line in lines:
        fields = line.split()
        # "1: FLOCK  ADVISORY  WRITE 7715 00:1b:3 0 EOF" (device numbers in hex); "->" marks a waiter
        if len(fields) < 6 or fields[1] != "FLOCK":
            continue
        try:
            major, minor, inode = fields[5].split(":")
            if (int(major, 16), int(minor, 16), int(inode)) == wanted:
                return int(fields[4])
        except ValueError:
            continue
    return None


def command_of(pid: int) -> str | None:
    """Process `pid`'s command line, shortened, or None when it cannot be read."""
    try:
        with open(f"/proc/{pid}/cmdline", "rb") as f:
            raw = f.read()
    except OSError:
        return None
    words = [w.decode(errors="replace") for w in raw.split(b"\0") if w]
    return one_line(" ".join(words), _COMMAND_CHARS) if words else None


def _alive(pid: int) -> bool:
    """Whether `pid` is a running process (a zombie is not: it has closed its files)."""
    if pid <= 0:
        return False
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except (OSError, IndexError):
        pass
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True  # another user's process
    return True


def _close_in_child() -> None:
    # a forked child must not keep its parent's port locked (closing its copy leaves the parent's lock held)
    for fd in list(_held):
        try:
            os.close(fd)
        except OSError:
            pass
    _held.clear()


os.register_at_fork(after_in_child=_close_in_child)
