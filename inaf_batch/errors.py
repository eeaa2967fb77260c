"""The exception tree. The CLI maps InputError to exit 2 and a one-line message; anything else is
an internal error (exit 1)."""

from __future__ import annotations


class InafError(Exception):
    """Base of every error the package raises on purpose."""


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
