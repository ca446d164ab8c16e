"""Files of plain arrays plus a JSON header: how models and classifiers are stored.

An `.npz` holding a `__header__` string (JSON) and named arrays, read with
`allow_pickle=False`, so opening one cannot run code. `read_header_npz`
is the one reader; every problem becomes a one-line `InputError` naming
the file and saying what kind of file was expected.
"""

from __future__ import annotations

import json
import zipfile
from pathlib import Path

import numpy as np

from handplan.errors import InputError

HEADER = "__header__"


def read_header_npz(path, what: str) -> tuple[dict, dict[str, np.ndarray]]:
    """(header, arrays) of a header-npz file; `what` names the expected kind ("handplan model")."""
    path = Path(path)
    source = str(path)
    if not path.exists():
        raise InputError(source, None, f"no such file (expected a {what} file)")
    if path.is_dir():
        raise InputError(source, None, f"is a directory, expected a {what} file")
    try:
        with open(path, "rb") as f:
            magic = f.read(4)
    except OSError as exc:
        raise InputError(source, None, f"cannot read ({exc.strerror or exc})") from None
    if magic not in (b"PK\x03\x04", b"PK\x05\x06"):
        raise InputError(source, None, f"not a {what} file (not an .npz archive)")
    try:
        with np.load(path, allow_pickle=False) as npz:
            names = set(npz.files)
            if HEADER not in names:
                found = "a handplan dataset" if {"states", "actions"} <= names else "an .npz of unknown content"
                raise InputError(source, None, f"not a {what} file ({found})")
            header = json.loads(str(npz[HEADER]))
            arrays = {k: npz[k] for k in names if k != HEADER}
    except InputError:
        raise
    except ValueError as exc:
        if "pickle" in str(exc):
            raise InputError(source, None, f"holds pickled objects; {what} files hold plain arrays only") from None
        raise InputError(source, None, f"not a {what} file ({type(exc).__name__})") from None
    except (OSError, EOFError, zipfile.BadZipFile, AttributeError) as exc:
        raise InputError(source, None, f"not a {what} file (not a readable .npz: {type(exc).__name__})") from None
    if not isinstance(header, dict):
        raise InputError(source, HEADER, f"expected a JSON mapping in a {what} file")
    return header, arrays
