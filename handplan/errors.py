"""Project exception types, in one place.

The CLI turns every `HandplanError` into a one-line message and exit code 2;
anything else is a bug and keeps its traceback.
"""

from __future__ import annotations

import reprlib

_SHORT = reprlib.Repr()
_SHORT.maxlevel, _SHORT.maxlist, _SHORT.maxtuple, _SHORT.maxdict = 2, 4, 4, 4
_SHORT.maxstring = _SHORT.maxother = 40


class HandplanError(Exception):
    """Base class for errors the user can fix (bad input, missing file...)."""


#: the longest `InputError.problem` shown: values quoted from a file stay short
MAX_PROBLEM_CHARS = 300


def one_line(text: str, limit: int = MAX_PROBLEM_CHARS) -> str:
    """`text` on one line (whitespace runs become one space), cut to `limit` characters."""
    text = " ".join(str(text).split())
    return text if len(text) <= limit else text[: limit - 3] + "..."


def short_repr(value, limit: int = 60) -> str:
    """repr() of a value quoted in a message, bounded however large the value is."""
    return one_line(_SHORT.repr(value), limit)


class InputError(HandplanError):
    """Bad input: names the source (a file, or the parameter: the library says `workers`, and the
    CLI shows the flag it came from, `--workers`), the field and what was expected. The message is
    one line, `problem` at most `MAX_PROBLEM_CHARS` long."""

    def __init__(self, source: str, field: str | None, problem: str):
        self.source = str(source).replace("\n", "\\n")
        self.field = None if field is None else one_line(field, 120)
        self.problem = problem = one_line(problem)
        field = self.field
        where = self.source if not field else f"{self.source}: {field}"
        super().__init__(f"{where}: {problem}")

    def with_source(self, source: str) -> "InputError":
        """The same error naming another source: the CLI names the flag a library parameter came from."""
        other = InputError(source, self.field, self.problem)
        other.__cause__, other.__traceback__ = self.__cause__, self.__traceback__
        return other


def shown(value, width: int = 60) -> str:
    """A bad value as an error message shows it: its repr, cut to `width`, and why YAML made a
    number-looking value a string (YAML 1.1 reads 1e9 as text; 1.0e+9 is the number)."""
    text = repr(value)
    text = text if len(text) <= width else text[:width - 3] + "..."
    if isinstance(value, str):
        try:
            float(value)
        except ValueError:
            return text
        text += " (a string: YAML reads exponents as numbers only in the form 1.0e+9)"
    return text


class UnsafePickleError(InputError):
    """A pickle tried to load something other than plain data."""


class DependencyNotInstalled(HandplanError):
    """An optional dependency is missing; the message names what to install."""
