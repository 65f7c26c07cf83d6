"""Errors users see: each names what was wrong and where, or what to install."""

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


class MissingExtraError(ModuleNotFoundError):
    """An optional dependency is not installed: the message names the extra that installs it.

    A plain install carries what ``vmci serve`` needs; figures (matplotlib, the ``plots`` extra) and the
    paper's batch baselines (scipy, the ``baselines`` extra) are extras.

    Examples
    --------
    >>> print(MissingExtraError("matplotlib", "plots", "the figures"))
    the figures need matplotlib, which is not installed: pip install 'vmci-stream[plots]'
    """

    def __init__(self, module: str, extra: str, needed_for: str) -> None:
        super().__init__(f"{needed_for} need {module}, which is not installed: pip install 'vmci-stream[{extra}]'",
                         name=module)
        self.extra = extra
