"""The emulator's simulated hand state, shared with other processes.

`handplan hand emulate` runs the pymunk hand behind its servos; a tracker in
another process (`handplan track --real --port PTY --camera synthetic`)
needs that hand's current RUM row to render marker images. The emulator
publishes the row in a small file whose path follows from the
pseudo-terminal's path:

    <tempdir>/handplan-<uid>/emulator-<pty path with / as _>.state

(the pty path resolved through symlinks first). The folder is the user's own
(mode 0700, checked to be a real directory owned by the user, else a
one-line error): in the shared temp folder another user could otherwise plant
a symlink there and have the emulator overwrite a file of theirs choosing.
The file is created anew (O_EXCL) without following links (O_NOFOLLOW), mode
0600. (A random mkdtemp folder would do as well for the writer, but a
tracker given only the port could not find it.) Layout, little endian:
uint64 sequence (odd while a write is in progress), float64 stamp
(time.monotonic, system-wide on Linux), uint64 the row's width W (13 for the
T42's RUM row, 21 for the Model-O's), float64 x W the row. Readers retry
until they see the same even sequence before and after copying.

Both sides use pread/pwrite on the file, never a memory map: a map of a
file that someone truncates kills its process with SIGBUS at the next
access (a driver killed that way cannot release the servos). A truncated
or vanished file reads as "no row" (NaN), and the emulator's next write
gives it its full size again.

    provider = emulator_state_provider("/dev/pts/4")
    row = provider()      # (13,) the sim's row now; NaN if the emulator stopped
    provider.width        # 13 (a hand of d fingers: its layout's width)

The other way, a collector asks the emulator to put the object back in the
hand (what a person does at the bench between episodes): `request_reset(port)`
writes an increasing request number to `<state path>.reset`; the emulator
re-offers the object once per new number, as soon as the hand stands open,
and then writes the number it answered to `<state path>.reset_done`
(`reset_answered(port)`).
"""

from __future__ import annotations

import os
import stat
import struct
import tempfile
import time
from pathlib import Path
from typing import Callable

import numpy as np

from handplan.errors import HandplanError, InputError
from handplan.layout import STATE_DIM

_HEADER = struct.Struct("<QdQ")  # sequence, stamp, row width
MAX_WIDTH = 64  # columns: a width beyond is not a row this module wrote
STALE_AFTER_S = 1.0  # a row older than this means the emulator stopped


def state_dir() -> Path:
    """The user's private folder for emulator state, made (0700) if missing; HandplanError if unsafe."""
    path = Path(tempfile.gettempdir()) / f"handplan-{os.getuid()}"
    try:
        os.mkdir(path, 0o700)
    except FileExistsError:
        pass
    info = os.lstat(path)
    if not stat.S_ISDIR(info.st_mode) or info.st_uid != os.getuid() or info.st_mode & 0o077:
        raise HandplanError(f"{path}: not a private folder of this user (a symlink, another owner, or open to "
                            "others): remove it and try again")
    return path


def state_path(port: str) -> Path:
    real = os.path.realpath(str(port))
    return state_dir() / f"emulator-{real.replace(os.sep, '_').strip('_')}.state"


class StatePublisher:
    """Writes rows for `emulator_state_provider` readers (the emulator's side)."""

    def __init__(self, port: str, width: int = STATE_DIM):
        self.path = state_path(port)
        self.width = int(width)
        self._row = struct.Struct(f"<{self.width}d")
        try:
            os.unlink(self.path)  # a stale file of an emulator that was killed (pty paths come back)
        except FileNotFoundError:
            pass
        self._fd = os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW | os.O_CLOEXEC, 0o600)
        self._seq = 0
        self.publish(np.full(self.width, np.nan))

    def publish(self, row: np.ndarray) -> None:
        """Write `row` (a file that cannot be written, a full disk: readers see the row go stale)."""
        self._seq += 2
        try:
            os.pwrite(self._fd, _HEADER.pack(self._seq - 1, time.monotonic(), self.width), 0)  # odd: writing
            os.pwrite(self._fd, self._row.pack(*np.asarray(row, dtype=float)[:self.width]), _HEADER.size)
            os.pwrite(self._fd, _HEADER.pack(self._seq, time.monotonic(), self.width), 0)
        except OSError:
            pass

    def close(self) -> None:
        try:
            os.close(self._fd)
        finally:
            try:
                self.path.unlink()
            except FileNotFoundError:
                pass


def reset_request_path(port: str) -> Path:
    return state_path(port).with_suffix(".reset")


def request_reset(port: str) -> int:
    """Ask the emulator on `port` to offer the object again; the request's number."""
    path = reset_request_path(port)
    if not state_path(port).exists():
        raise InputError("port", None, f"{port}: no emulator state ({state_path(port)} missing); is "
                                         "`handplan hand emulate` running with a simulated object?")
    number = read_reset_request(path) + 1
    tmp = path.with_name(path.name + f".{os.getpid()}.tmp")
    tmp.write_text(str(number))
    os.replace(tmp, path)  # atomic: the emulator never reads half a number
    return number


def reset_answer_path(port: str) -> Path:
    return state_path(port).with_suffix(".reset_done")


def reset_answered(port: str) -> int:
    """The newest reset request the emulator on `port` has answered (0 when none)."""
    return read_reset_request(reset_answer_path(port))


def write_reset_answer(path: Path, number: int) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(str(int(number)))
    os.replace(tmp, path)


def read_reset_request(path: Path) -> int:
    """The newest reset request number in `path` (0 when none)."""
    try:
        return int(path.read_text().strip() or 0)
    except (FileNotFoundError, ValueError):
        return 0


def emulator_state_provider(port: str) -> Callable[[], np.ndarray]:
    """A callable returning the emulated hand's current row (NaN once the emulator stops): (13,) the RUM
    row of a T42, the layout's row of a hand of d fingers; its `width` attribute says how many columns."""
    path = state_path(port)
    try:
        file = open(os.open(path, os.O_RDONLY | os.O_NOFOLLOW | os.O_CLOEXEC), "rb", buffering=0)
    except FileNotFoundError:
        raise InputError("port", None, f"{port}: no emulated hand state ({path} missing); is "
                                         "`handplan hand emulate` running with a simulated object?") from None
    try:
        head = os.pread(file.fileno(), _HEADER.size, 0)
    except OSError:
        head = b""
    width = _HEADER.unpack(head)[2] if len(head) == _HEADER.size else STATE_DIM
    if not 1 <= width <= MAX_WIDTH:
        file.close()
        raise InputError("port", None, f"{port}: the emulator state {path} holds no row (width {width})")
    row = struct.Struct(f"<{width}d")
    size = _HEADER.size + row.size

    def read() -> np.ndarray:
        for _ in range(1000):
            try:
                data = os.pread(file.fileno(), size, 0)
                check = os.pread(file.fileno(), _HEADER.size, 0)
            except OSError:
                return np.full(width, np.nan)
            if len(data) < size or len(check) < _HEADER.size:
                return np.full(width, np.nan)  # truncated under us: no row until the emulator writes again
            seq, stamp, written = _HEADER.unpack_from(data, 0)
            if seq % 2 == 0 and _HEADER.unpack(check)[0] == seq:
                if written != width:  # another emulator on this pty path since: not the hand asked for
                    return np.full(width, np.nan)
                values = row.unpack_from(data, _HEADER.size)
                break
        else:
            return np.full(width, np.nan)
        if time.monotonic() - stamp > STALE_AFTER_S:
            return np.full(width, np.nan)
        return np.array(values)

    read.width = width
    return read
