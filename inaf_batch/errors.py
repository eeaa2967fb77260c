"""The exception tree. The CLI maps InputError to exit 2 and a one-line message; anything else is
an internal error (exit 1)."""

from __future__ import annotations


_LINE_BREAKS = str.maketrans({c: repr(c)[1:-1] for c in "\n\r\v\f\x1c\x1d\x1e\x85\u2028\u2029"})


def one_line(text: str) -> str:
    """``text`` with its line breaks escaped: a name taken from a user's file (a topic, a field, a
    file name) must not split a one-line error in two."""
    return text.translate(_LINE_BREAKS)


class InafError(Exception):
    """Base of every error the package raises on purpose; its message is always one line."""

    def __str__(self) -> str:
        return one_line(super().__str__())


class InputError(InafError):
    """Bad input or usage: a file that cannot be read, a malformed line, an unknown option.

    The message names the file (and line, where there is one) and the problem in one line.
    """

    def __init__(self, path: object, problem: str, line: int | None = None) -> None:
        where = f"{path}:{line}" if line is not None else f"{path}"
        super().__init__(f"{where}: {problem}")
        self.path = path
        self.problem = problem
        self.line = line


class ConfigError(InputError):
    """A pipeline file or a --set override that does not fit the stage's config section."""


class SchemaError(InafError):
    """A table that does not match its declared Arrow schema."""


class CacheError(InafError):
    """A cache entry that cannot be written or read (disk full, read-only folder, lock held)."""
