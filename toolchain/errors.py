"""Errors the CLI turns into one clear line and an exit code.

`InputError` is bad input: a damaged or foreign file, a schema violation, NaN, an unknown style.
The CLI prints `sddt: error: <path>: <message>` and exits 2 without a traceback. Anything else that
escapes is an internal error (exit 3) whose traceback goes to a log file.
"""

from __future__ import annotations

from pathlib import Path

EXIT_OK = 0
EXIT_GATE_FAILED = 1
EXIT_BAD_INPUT = 2
EXIT_INTERNAL = 3


class InputError(Exception):
    """Bad input, reported as one line naming the file (when there is one) and the problem."""

    def __init__(self, path: str | Path | None, message: str):
        self.path = None if path is None else str(path)
        self.message = message
        super().__init__(self.line())

    def __reduce__(self):
        # Pickle by the constructor's arguments: the default (self.args == (line,)) cannot be
        # unpickled, which turned every bad log in a `data build` worker into BrokenProcessPool.
        return (type(self), (self.path, self.message))

    def line(self) -> str:
        return f"{self.path}: {self.message}" if self.path else self.message
