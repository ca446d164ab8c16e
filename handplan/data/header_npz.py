"""`.npz` archives of plain arrays: how datasets, models and classifiers are stored.

`open_npz` is the one way handplan opens an `.npz`: a regular file of at
most `handplan.files.MAX_DATA_BYTES`, read with `allow_pickle=False` (so
opening one cannot run code), and every member's `.npy` header checked
before numpy allocates anything: a plain dtype (bool, int, uint, float,
complex, or unicode text), and a declared shape whose bytes are what the
member holds (a 200-byte member cannot declare a terabyte array).

Models and classifiers hold a `__header__` string (JSON) beside their named
arrays; `read_header_npz` reads them. Every problem becomes a one-line
`InputError` naming the file and saying what kind of file was expected.
"""

from __future__ import annotations

import contextlib
import json
import math
import tokenize
import zipfile
import zlib
from typing import Iterator

import numpy as np

from handplan.errors import InputError
from handplan.files import MAX_DATA_BYTES, open_regular

HEADER = "__header__"
_ZIP_MAGICS = (b"PK\x03\x04", b"PK\x05\x06")
#: dtype kinds an archived array may have: plain numbers, and unicode text (JSON headers)
_MEMBER_KINDS = "biufcU"
_MAX_NPY_HEADER = 10_000
#: what reading a damaged archive raises (numpy parses .npy headers with the tokenizer; zlib inflates members)
_DAMAGED = (OSError, EOFError, ValueError, SyntaxError, tokenize.TokenError, zipfile.BadZipFile, zlib.error,
            NotImplementedError)


def _check_member(zf: zipfile.ZipFile, info: zipfile.ZipInfo, source: str, what: str) -> None:
    if not info.filename.endswith(".npy"):
        raise InputError(source, None, f"not a {what} file ({info.filename[:60]!r} is not an .npy array)")
    name = info.filename[:-4]
    with zf.open(info) as member:
        try:
            version = np.lib.format.read_magic(member)
            if version == (1, 0):
                shape, fortran, dtype = np.lib.format.read_array_header_1_0(member, max_header_size=_MAX_NPY_HEADER)
            elif version == (2, 0):
                shape, fortran, dtype = np.lib.format.read_array_header_2_0(member, max_header_size=_MAX_NPY_HEADER)
            else:
                raise ValueError(f"unsupported .npy format version {version}")
        except _DAMAGED as exc:
            raise InputError(source, name, f"not a readable array ({type(exc).__name__}: {str(exc)[:120]})") from None
        header_bytes = member.tell()
    if dtype.hasobject:
        raise InputError(source, name, f"holds pickled objects; {what} files hold plain arrays only")
    if dtype.kind not in _MEMBER_KINDS or dtype.fields is not None or dtype.subdtype is not None:
        raise InputError(source, name, f"has dtype {str(dtype)[:40]}; expected plain numbers or text")
    declared = math.prod(shape) * dtype.itemsize
    if declared != info.file_size - header_bytes:
        raise InputError(source, name, f"declares shape {shape} of {dtype} ({declared:,} bytes) but holds "
                                       f"{info.file_size - header_bytes:,} bytes")


@contextlib.contextmanager
def open_npz(path, what: str) -> Iterator[np.lib.npyio.NpzFile]:
    """The checked `.npz` at `path` (see the module docstring), open for
    reading; `what` names the expected kind in messages ("handplan model")."""
    source = str(path)
    with open_regular(path, max_bytes=MAX_DATA_BYTES, what=f"{what} file") as f:
        if f.read(4) not in _ZIP_MAGICS:
            raise InputError(source, None, f"not a {what} file (not an .npz archive)")
        f.seek(0)
        try:
            with zipfile.ZipFile(f) as zf:
                members = zf.infolist()
                total = sum(info.file_size for info in members)
                if total > MAX_DATA_BYTES:
                    raise InputError(source, None, f"unpacks to {total:,} bytes, more than the "
                                                   f"{MAX_DATA_BYTES:,} a {what} file may hold")
                for info in members:
                    _check_member(zf, info, source, what)
            f.seek(0)
            npz = np.load(f, allow_pickle=False)
        except InputError:
            raise
        except _DAMAGED as exc:
            raise InputError(source, None, f"not a {what} file (not a readable .npz: {type(exc).__name__})") from None
        with npz:
            yield npz


def read_member(npz: np.lib.npyio.NpzFile, source: str, name: str) -> np.ndarray:
    """One member of an archive from `open_npz`; a damaged one is an `InputError` naming it."""
    try:
        return npz[name]
    except ValueError as exc:
        if "pickle" in str(exc):
            raise InputError(source, name, "holds pickled objects; handplan files hold plain arrays only") from None
        raise InputError(source, name, f"cannot be read ({' '.join(str(exc).split())[:120]})") from None
    except _DAMAGED as exc:
        raise InputError(source, name, f"cannot be read ({type(exc).__name__}: {str(exc)[:120]})") from None


def check_finite(arrays: dict[str, np.ndarray], source: str, *, infinite_ok: tuple[str, ...] = ()) -> None:
    """Every array numeric with no NaN, and infinite only in arrays whose name
    ends with one of `infinite_ok` (a tree's leaf thresholds, an open bound)."""
    for name, arr in arrays.items():
        if arr.dtype.kind not in "biuf":
            raise InputError(source, name, f"expected a numeric array, got dtype {arr.dtype}")
        if arr.dtype.kind == "f":
            bad = np.isnan(arr) if name.endswith(infinite_ok) else ~np.isfinite(arr)
            if bad.any():
                raise InputError(source, name, f"holds {int(bad.sum())} NaN or infinite value(s); "
                                               "expected finite numbers")


def read_header_npz(path, what: str) -> tuple[dict, dict[str, np.ndarray]]:
    """(header, arrays) of a header-npz file; `what` names the expected kind ("handplan model")."""
    source = str(path)
    with open_npz(path, what) as npz:
        names = set(npz.files)
        if HEADER not in names:
            found = "a handplan dataset" if {"states", "actions"} <= names else "an .npz of unknown content"
            raise InputError(source, None, f"not a {what} file ({found})")
        text = read_member(npz, source, HEADER)
        if text.ndim != 0 or text.dtype.kind != "U":
            raise InputError(source, HEADER, f"expected a JSON string in a {what} file")
        try:
            header = json.loads(str(text))
        except (ValueError, RecursionError):
            raise InputError(source, HEADER, f"not valid JSON in a {what} file") from None
        arrays = {k: read_member(npz, source, k) for k in names if k != HEADER}
    if not isinstance(header, dict):
        raise InputError(source, HEADER, f"expected a JSON mapping in a {what} file")
    return header, arrays
