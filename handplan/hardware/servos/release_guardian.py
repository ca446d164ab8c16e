"""A second process that releases the hand's torque when the process driving it dies without doing so.

A process killed by SIGKILL (or the OOM killer, or a crash in native code)
runs no `finally`, no atexit hook and no signal handler, so it cannot release
torque itself. The servos' own Bus Watchdog (armed by `RealHand` while it
drives) stops them once the host goes quiet, but an XM servo's watchdog only
stops the motion: torque stays on and holds the fingers where they are.

`ReleaseGuardian` starts a small child process in its own session (Ctrl-C
and signals to the driver's process group do not reach it) holding the read
end of a pipe. The driver writes "released" and closes the pipe when it
closes the hand; if the pipe closes without that word, the driver died: the
guardian opens the port itself, releases torque (a broadcast, then a
confirmed write to each servo) and says on stderr what it did, naming any
servo whose release it could not confirm.

The guardian runs the driver's own code, whatever folder the driver runs in:
it starts in Python's isolated mode (no working folder, PYTHONPATH or user
site on its import path) with the driver's own import path, the folder of
the driver's `handplan` package first, and the driver waits until it reports
ready from the driver's own `release_guardian.py` (else a one-line
`HandplanError`: no guardian, no driving). Once the driver is gone it waits
for the driver's lock on the port to go with it (`PortLock`); a port that
another live process holds by then is that process's to release.

It cannot act when the whole host stops (power, kernel) or the adapter is
unplugged: then only the servos' Bus Watchdog acts (motion stops, torque
stays on).

    guardian = ReleaseGuardian("/dev/ttyUSB0", 57600, (1, 2))
    ...                    # drive the hand
    guardian.dismiss()     # the hand was released normally
"""

from __future__ import annotations

import os
import select
import signal
import subprocess
import sys
import time
from pathlib import Path

import handplan
from handplan.errors import HandplanError
# imported before the guardian waits: once the driver is dead, only the release should take time
from handplan.hardware.servos.bus import ServoBus
from handplan.hardware.servos.port_lock import PortInUse

RELEASED = b"released\n"
READY = b"ready "
_REAP_S = 1.0
READY_TIMEOUT_S = 30.0  # a loaded machine: the guardian's start costs about 0.2 s on an idle one
LOCK_WAIT_S = 5.0  # how long the dead driver's lock on the port may take to go
#: run by `python -I`: the driver's import path replaces the isolated one, then the guardian runs
_BOOTSTRAP = ("import os, sys; sys.path[:] = sys.argv.pop(1).split(os.pathsep); "
              "from handplan.hardware.servos.release_guardian import main; sys.exit(main())")


def module_file() -> str:
    """This module's file, resolved: what a guardian must report to be the driver's own."""
    return os.path.realpath(__file__)


def import_path() -> list[str]:
    """The driver's import path for the guardian: its `handplan` package's folder first, no relative entries."""
    root = str(Path(handplan.__file__).resolve().parent.parent)
    return [root] + [p for p in sys.path if p and os.path.isabs(p) and p != root]


class ReleaseGuardian:
    """The driver's side: start the guardian and wait for it; `dismiss()` once torque was released normally."""

    def __init__(self, port: str, baud: int, ids, *, ready_timeout_s: float = READY_TIMEOUT_S):
        ids_arg = ",".join(str(int(i)) for i in ids)
        self._proc = subprocess.Popen([sys.executable, "-I", "-c", _BOOTSTRAP, os.pathsep.join(import_path()),
                                       str(port), str(int(baud)), ids_arg, str(os.getpid())],
                                      stdin=subprocess.PIPE, stdout=subprocess.PIPE, start_new_session=True,
                                      close_fds=True)
        try:
            self._wait_ready(ready_timeout_s)
        except BaseException:
            self._proc.kill()
            self._proc.wait()
            self._proc.stdin.close()
            raise

    def _wait_ready(self, timeout_s: float) -> None:
        out = self._proc.stdout
        line = b""
        deadline = time.monotonic() + timeout_s
        while not line.endswith(b"\n") and (left := deadline - time.monotonic()) > 0:
            if select.select([out], [], [], left)[0]:
                chunk = os.read(out.fileno(), 4096)
                if not chunk:
                    break  # it exited
                line += chunk
        out.close()
        if not line.endswith(b"\n"):
            why = (f"it exited with code {self._proc.poll()}" if self._proc.poll() is not None
                   else f"no word from it in {timeout_s:g} s")
            raise HandplanError(f"the release guardian process did not start ({why}): the hand is not driven "
                                "without it")
        ran = os.fsdecode(line[len(READY):].strip()) if line.startswith(READY) else line.decode(errors="replace")
        if ran != module_file():
            raise HandplanError(f"the release guardian process ran {ran!r}, not the driver's own {module_file()}: "
                                "the hand is not driven without it")

    @property
    def pid(self) -> int:
        return self._proc.pid

    def dismiss(self) -> None:
        """Tell the guardian the hand was released, and let it exit. Idempotent, never raises."""
        if self._proc.stdin is None or self._proc.stdin.closed:
            return
        try:
            self._proc.stdin.write(RELEASED)
            self._proc.stdin.close()
        except OSError:
            pass  # the guardian is gone already
        try:
            self._proc.wait(timeout=_REAP_S)
        except subprocess.TimeoutExpired:
            pass  # it exits on its own once it reads the word


def _open_after(port: str, baud: int, driver: int) -> ServoBus:
    """The port, once the dead driver's lock on it has gone (PortInUse if another process holds it)."""
    deadline = time.monotonic() + LOCK_WAIT_S
    while True:
        try:
            return ServoBus(port, baud, latency_ms=50.0).open()
        except PortInUse as exc:
            # a holder that cannot be named is taken for the dead driver still closing its files
            if exc.pid not in (driver, None) or time.monotonic() > deadline:
                raise
            time.sleep(0.005)  # the kernel is still closing the driver's files


def _guard(port: str, baud: int, ids: list[int], driver: int) -> int:
    heard = b""
    while chunk := sys.stdin.buffer.read1(64):
        heard += chunk
    if heard.endswith(RELEASED):
        return 0
    who = ", ".join(map(str, ids))
    try:
        with _open_after(port, baud, driver) as bus:
            confirmed = bus.torque_off(ids)
    except PortInUse as exc:
        print(f"handplan: the process driving the hand on {port} died; {exc.holder} holds the port now: "
              "the guardian leaves the hand to it", file=sys.stderr, flush=True)
        return 1
    except Exception as exc:  # no port any more: nothing can be sent
        print(f"handplan: the process driving the hand on {port} died; could not release servos {who}: {exc}; "
              f"power them off", file=sys.stderr, flush=True)
        return 1
    lost = [i for i in ids if i not in confirmed]
    line = f"handplan: the process driving the hand on {port} died without releasing it: "
    if confirmed:
        line += f"torque released on servo {', '.join(map(str, confirmed))}"
    if lost:
        line += ("; " if confirmed else "") + (
            f"release not confirmed on servo {', '.join(map(str, lost))} (a broadcast torque-off was sent): "
            f"power it off or run `handplan hand release --port {port}`")
    print(line, file=sys.stderr, flush=True)
    return 0 if not lost else 1


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    for sig in (signal.SIGINT, signal.SIGHUP):
        signal.signal(sig, signal.SIG_IGN)  # the driver's Ctrl-C or hang-up is the driver's to handle
    port, baud, ids, driver = argv[0], int(argv[1]), [int(t) for t in argv[2].split(",")], int(argv[3])
    sys.stdout.buffer.write(READY + os.fsencode(module_file()) + b"\n")
    sys.stdout.close()  # the driver's read ends here
    return _guard(port, baud, ids, driver)

