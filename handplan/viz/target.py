"""Where a recording goes: `--rerun FILE.rrd | spawn | connect[=ADDR]`, checked before any work starts."""

from __future__ import annotations

import os
import re
import sys
from dataclasses import dataclass
from pathlib import Path

from handplan.errors import InputError
from handplan.outputs import check_output

DEFAULT_URL = "rerun+http://127.0.0.1:9876/proxy"
_URL = re.compile(r"^(rerun|rerun\+https?)://[^/\s]+(/proxy)?$")
_HOST_PORT = re.compile(r"^(?:([A-Za-z0-9.\-]+|\[[0-9A-Fa-f:]+\])?:)?(\d{1,5})$")
TARGET_HELP = "FILE.rrd (save), spawn (open a viewer) or connect[=ADDR] (a running viewer, default 127.0.0.1:9876)"


@dataclass(frozen=True)
class Target:
    kind: str  # "file" | "spawn" | "connect"
    path: Path | None = None
    url: str | None = None

    def describe(self) -> str:
        if self.kind == "file":
            return f"wrote {self.path}"
        if self.kind == "spawn":
            return "sent to a spawned viewer"
        return f"sent to the viewer at {self.url}"


def display_available() -> bool:
    """Whether a viewer window can open here (Linux needs an X11 or Wayland display)."""
    if sys.platform.startswith("linux"):
        return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))
    return True


def no_display_message(path: str | None = None) -> str:
    """The one-line advice `view` and `--rerun spawn` give when no display is present."""
    what = path or "FILE.rrd"
    return (f"no display here (DISPLAY and WAYLAND_DISPLAY are unset): copy {what} to a machine with a display "
            f"and run `handplan view {what}` or `rerun {what}` there (pip install rerun-sdk); "
            f"`handplan view {what} --summary` lists what it holds")


def connect_url(addr: str | None, source: str = "rerun") -> str:
    """A rerun gRPC URL from `connect=ADDR`: a full rerun URL, HOST:PORT, or a bare PORT."""
    if not addr:
        return DEFAULT_URL
    addr = addr.strip()
    if _URL.match(addr):
        return addr if addr.endswith("/proxy") else addr + "/proxy"
    m = _HOST_PORT.match(addr)
    if m and 0 < int(m.group(2)) < 65536:
        host = m.group(1) or "127.0.0.1"
        return f"rerun+http://{host}:{m.group(2)}/proxy"
    raise InputError(source, None, f"connect={addr}: expected HOST:PORT, a port, or a rerun URL like {DEFAULT_URL}")


#: what an HTTP/2 client sends first (the connection preface, then an empty SETTINGS frame)
_H2_PREFACE = b"PRI * HTTP/2.0\r\n\r\nSM\r\n\r\n" + bytes([0, 0, 0, 4, 0, 0, 0, 0, 0])
_H2_SETTINGS = 4
#: seconds a viewer has to accept the connection, and to answer the preface
LISTEN_TIMEOUT_S, ANSWER_TIMEOUT_S = 1.0, 3.0


def _check_listening(url: str, source: str) -> None:
    """A viewer must be listening before the work starts (rerun would only fail at the end, the
    recording lost): something accepting connections that answers as a gRPC server does."""
    import socket
    from urllib.parse import urlsplit

    parts = urlsplit(url)
    port = parts.port or (443 if parts.scheme.endswith("https") else 9876)
    where = f"{parts.hostname}:{port}"
    try:
        conn = socket.create_connection((parts.hostname, port), timeout=LISTEN_TIMEOUT_S)
    except OSError:
        raise InputError(source, None, f"no rerun viewer is listening at {where} "
                                       "(start one with `rerun`, or save with --rerun FILE.rrd)") from None
    with conn:
        if parts.scheme.endswith("https"):
            return  # TLS first: the plain HTTP/2 greeting below cannot be tried
        # a gRPC server (a rerun viewer) answers the HTTP/2 preface with its SETTINGS frame
        try:
            conn.settimeout(ANSWER_TIMEOUT_S)
            conn.sendall(_H2_PREFACE)
            header = b""
            while len(header) < 9:
                chunk = conn.recv(9 - len(header))
                if not chunk:
                    break
                header += chunk
        except OSError:
            header = b""
    if len(header) < 9 or header[3] != _H2_SETTINGS:
        raise InputError(source, None, f"something at {where} accepts connections but does not answer as a rerun "
                                       "viewer (gRPC); check the address, or save with --rerun FILE.rrd")


def parse_target(text: str, source: str = "rerun") -> Target:
    """Check a recording target; InputError names what was expected."""
    if not isinstance(text, str) or not text.strip():
        raise InputError(source, None, f"expected {TARGET_HELP}")
    t = text.strip()
    if t == "spawn":
        if not display_available():
            raise InputError(source, None, "spawn: no display here (DISPLAY and WAYLAND_DISPLAY are unset); save "
                                           "with --rerun FILE.rrd and open it with `handplan view FILE.rrd` "
                                           "where there is one")
        return Target("spawn")
    if t == "connect" or t.startswith("connect="):
        url = connect_url(t.partition("=")[2], source)
        _check_listening(url, source)
        return Target("connect", url=url)
    path = Path(t).expanduser()
    if path.suffix.lower() != ".rrd":
        raise InputError(source, None, f"{t!r}: expected {TARGET_HELP}")
    check_output(path, source)
    parent = path.parent
    if not parent.exists():
        try:
            parent.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise InputError(source, None, f"cannot create folder {parent}: {exc.strerror}") from None
    if not os.access(parent, os.W_OK):
        raise InputError(source, None, f"cannot write to folder {parent}")
    return Target("file", path=path)


def trial_target(target: str, trial) -> str:
    """The target of one trial of a comparison: FILE.rrd -> FILE_<trial>.rrd; a viewer keeps its target.

    In a viewer each trial is its own recording (named after it), so the
    viewer's recording list is the trial selector.
    """
    t = target.strip()
    if t == "spawn" or t == "connect" or t.startswith("connect="):
        return t
    label = re.sub(r"[^A-Za-z0-9_.\-]+", "_", str(trial)).strip("_") or "trial"
    p = Path(t)
    return str(p.with_name(f"{p.stem}_{label}{p.suffix}"))
