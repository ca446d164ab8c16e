"""`get_object`: an object profile from a built-in name or a YAML file path."""

from __future__ import annotations

from pathlib import Path

from handplan.errors import InputError
from handplan.objects.files import load_object_yaml
from handplan.objects.profiles import ObjectProfile
from handplan.objects.shapes import OBJECT_NAMES, builtin_object


def _looks_like_path(s: str) -> bool:
    return s.lower().endswith((".yaml", ".yml")) or "/" in s or "\\" in s


def get_object(name_or_path, source: str = "object") -> ObjectProfile:
    """A built-in object by name, or a user object from a YAML file path.

    `source` names where the value came from (e.g. a CLI flag) for errors.
    """
    if isinstance(name_or_path, ObjectProfile):
        return name_or_path
    if isinstance(name_or_path, Path):
        return load_object_yaml(name_or_path)
    s = str(name_or_path).strip()
    if s in OBJECT_NAMES:
        return builtin_object(s)
    if _looks_like_path(s) or Path(s).is_file():
        return load_object_yaml(s)
    raise InputError(
        source,
        None,
        f"unknown object {s!r}; expected one of {', '.join(OBJECT_NAMES)} or a path to a YAML file",
    )
