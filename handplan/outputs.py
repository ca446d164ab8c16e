"""Output files of the commands: checked before the work starts, kept when the final write fails.

    from handplan.outputs import atomic_write, check_output, save_or_keep
    out = check_output(args.out)                   # one-line InputError now, not after an hour's work
    ...
    save_or_keep(out, model.save)                  # on failure: a copy elsewhere, named in the error

`check_output` refuses a path that is a folder, a device, pipe or socket,
a symlink loop, too long a name or path,
anything under /proc, /sys or /dev (but /dev/shm), an existing read-only
file (it is never replaced), or one whose folder cannot be written (the
nearest existing folder is tried with a real temporary file: permissions,
read-only mounts and root alike). Missing folders are fine: the writers create them.
`atomic_write` is how every file is written: whole or not at all.
`save_or_keep` writes the results of a finished run to a fallback file (in
the working folder, else the temporary folder) when the final write still
fails, and says where in the one-line error.
"""

from __future__ import annotations

import os
import secrets
import stat
import sys
import tempfile
import time
from pathlib import Path
from typing import Any, BinaryIO, Callable

from handplan.errors import InputError

__all__ = ["check_output", "check_output_folder", "check_link", "is_read_only", "quiet_stdout", "save_or_keep",
           "SYSTEM_ROOTS"]

#: trees of the kernel's own files: nothing a command writes belongs there
SYSTEM_ROOTS = (Path("/proc"), Path("/sys"), Path("/dev"))
#: ordinary folders inside them (shared memory is a plain file system)
_ORDINARY = (Path("/dev/shm"),)


def is_read_only(path: Path) -> bool:
    """An existing file nobody may write (no write bit: root included) or this process may not."""
    try:
        mode = path.stat().st_mode
    except OSError:
        return False
    return not mode & (stat.S_IWUSR | stat.S_IWGRP | stat.S_IWOTH) or not os.access(path, os.W_OK)


#: the longest file name and path the kernel takes (Linux: bytes per name, bytes per path)
NAME_MAX, PATH_MAX = 255, 4096


def _path_problem(path: Path) -> str | None:
    """Why `path` can never name a file (too long a name or path, a symlink loop), or None."""
    length = len(os.fsencode(path))
    if length >= PATH_MAX:
        return f"the path is {length} bytes long; at most {PATH_MAX - 1}"
    for part in path.parts:
        if len(os.fsencode(part)) > NAME_MAX:
            return f"the name {part[:40]}... is {len(os.fsencode(part))} bytes long; at most {NAME_MAX}"
    try:
        path.resolve()
    except (RuntimeError, OSError) as exc:  # RuntimeError: Python 3.11's symlink loop
        reason = exc.strerror if isinstance(exc, OSError) and exc.strerror else "a symlink loop"
        return f"it cannot be resolved ({reason})"
    return None


def _short(text: str) -> str:
    """A long path as a message shows it: its start and its end."""
    return text if len(text) <= 100 else f"{text[:60]}...{text[-30:]}"


def _system_root(path: Path) -> Path | None:
    resolved = path.resolve()
    if any(resolved.is_relative_to(folder) and resolved != folder for folder in _ORDINARY):
        return None
    for root in SYSTEM_ROOTS:
        if resolved == root or resolved.is_relative_to(root):
            return root
    return None


def _nearest_existing(folder: Path) -> Path:
    while not folder.exists() and folder != folder.parent:
        folder = folder.parent
    return folder


def _folder_problem(folder: Path) -> str | None:
    """Why files cannot be created in `folder` (or the folder it would be made in), or None."""
    existing = _nearest_existing(folder)
    if not existing.is_dir():
        return f"{existing} is a file, not a folder"
    try:
        with tempfile.TemporaryFile(dir=existing):
            pass
    except OSError as exc:
        return f"cannot write in folder {existing} ({exc.strerror or exc})"
    return None


def atomic_write(path, write: Callable[[BinaryIO], Any]) -> None:
    """Call `write(file)` on a temporary file beside `path`, then move it over
    `path` in one step: readers see the old file or the whole new one, never
    a half-written one. Creates missing parent directories; never replaces a
    read-only file."""
    path = Path(path)
    if is_read_only(path):
        raise InputError(path, None, "is read-only; it is not replaced")
    # the name cut short: a name near the kernel's 255 bytes leaves no room for the suffix
    tmp = path.parent / f".{path.name[:120]}.{os.getpid()}.{secrets.token_hex(4)}.tmp"
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        # O_EXCL: never clobber someone else's file; mode 0o666 lets the umask decide
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
    except OSError as exc:
        raise InputError(path, None, f"cannot write ({exc.strerror or exc})") from None
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise


def check_output(path, source: str = "out") -> Path:
    """`path` as a Path when a file can be written there; else InputError naming `source`."""
    text = str(path).strip() if path is not None else ""
    if not text:
        raise InputError(source, None, "expected a file path")
    p = Path(text).expanduser()
    problem = _path_problem(p)
    if problem:
        raise InputError(source, None, f"cannot write {_short(text)}: {problem}")
    root = _system_root(p)
    if root is not None:
        raise InputError(source, None, f"{text} is under {root}, the system's own files; expected a file path "
                                       "in a folder of yours")
    if p.is_dir():
        raise InputError(source, None, f"{text} is a folder; expected a file path")
    if p.exists() or p.is_symlink():
        if not p.is_file():
            raise InputError(source, None, f"{text} is not a regular file (a device, pipe, socket or broken link)")
        if is_read_only(p):
            raise InputError(source, None, f"{text} is read-only; it is not replaced (choose another path, "
                                           "or make it writable)")
    problem = _folder_problem(p.parent)
    if problem:
        raise InputError(source, None, f"cannot write {text}: {problem}")
    return p


def check_output_folder(path, source: str = "out") -> Path:
    """`path` as a Path when it is (or can be made) a folder to write files in; else InputError."""
    text = str(path).strip() if path is not None else ""
    if not text:
        raise InputError(source, None, "expected a folder path")
    p = Path(text).expanduser()
    problem = _path_problem(p)
    if problem:
        raise InputError(source, None, f"cannot write in {_short(text)}: {problem}")
    root = _system_root(p)
    if root is not None:
        raise InputError(source, None, f"{text} is under {root}, the system's own files; expected a folder of yours")
    if p.exists() and not p.is_dir():
        raise InputError(source, None, f"{text} is a file; expected a folder")
    problem = _folder_problem(p)
    if problem:
        raise InputError(source, None, f"cannot write in {text}: {problem}")
    return p


def check_link(path, source: str = "link") -> Path:
    """`path` as a Path when a symlink can be made there: in an existing folder of the user's, where
    nothing but an old symlink is (it is replaced); else InputError naming `source`."""
    text = str(path).strip() if path is not None else ""
    if not text:
        raise InputError(source, None, "expected a path for the link")
    p = Path(text).expanduser()
    problem = _path_problem(p)
    if problem:
        raise InputError(source, None, f"cannot make a link at {_short(text)}: {problem}")
    root = _system_root(p.parent)
    if root is not None:
        raise InputError(source, None, f"{text} is under {root}, the system's own files; expected a path in a "
                                       "folder of yours")
    if not p.parent.is_dir():
        raise InputError(source, None, f"cannot make a link at {text}: no folder {p.parent}")
    if p.exists() and not p.is_symlink():
        raise InputError(source, None, f"{text} exists and is not a symlink; it is not replaced")
    problem = _folder_problem(p.parent)
    if problem:
        raise InputError(source, None, f"cannot make a link at {text}: {problem}")
    return p


def _fallback(path: Path) -> Path | None:
    """A new file for results that could not go to `path`: the working folder, else the temporary one."""
    stamp = time.strftime("%Y%m%d-%H%M%S")
    name = f"handplan-kept-{stamp}-{os.getpid()}-{path.name}"
    for folder in (Path.cwd(), Path(tempfile.gettempdir())):
        if _system_root(folder) is None and _folder_problem(folder) is None:
            return folder / name
    return None


def save_or_keep(path, save: Callable[[Path], object], source: str = "out") -> Path:
    """`save(path)`; when that fails, `save(fallback)` and an InputError naming both files.

    For the end of a finished run: its results are never lost to an output
    that went away (a full disk, a folder removed, permissions changed).
    """
    path = Path(path)
    try:
        save(path)
        return path
    except (InputError, OSError) as exc:
        reason = exc.problem if isinstance(exc, InputError) else (exc.strerror or str(exc))
    fallback = _fallback(path)
    if fallback is not None:
        try:
            save(fallback)
        except (InputError, OSError):
            fallback = None
    if fallback is None:
        raise InputError(source, None, f"cannot write {path} ({reason}), nor a copy in the working or "
                                       "temporary folder: the results are lost")
    raise InputError(source, None, f"cannot write {path} ({reason}); the results are kept in {fallback}")


def quiet_stdout() -> None:
    """Point stdout at /dev/null once its reader has left (`| head`), so the interpreter's last flush
    to the closed pipe does not fail."""
    devnull = os.open(os.devnull, os.O_WRONLY)
    os.dup2(devnull, sys.stdout.fileno())
    os.close(devnull)
