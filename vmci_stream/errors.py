"""Errors users see: each names what was wrong and where."""

from __future__ import annotations


class InputError(ValueError):
    """Input the segmenter or a reader cannot use; the message says what and where."""


class FileFormatError(InputError):
    """A malformed file: the message names the file, the line (when known) and the problem."""

    def __init__(self, path: object, problem: str, line: int | None = None) -> None:
        where = f"{path}" if line is None else f"{path}, line {line}"
        super().__init__(f"{where}: {problem}")
        self.path = path
        self.line = line
        self.problem = problem
