"""Opening the files a user names (recordings, exports, labels, configurations): only regular files, of a
bounded size, so that a FIFO hangs nothing, ``/dev/zero`` fills no memory and a huge file is refused by its size
before it is read."""

from __future__ import annotations

import json
import os
import re
import stat
import sys
from collections.abc import Callable
from pathlib import Path
from typing import BinaryIO

from vmci_stream.errors import FileFormatError
from vmci_stream.wire.messages import MAX_JSON_DEPTH, check_json_bounds
from vmci_stream.wire.rejections import PayloadError

_KINDS = ((stat.S_ISDIR, "a directory"), (stat.S_ISFIFO, "a FIFO"), (stat.S_ISCHR, "a character device"),
          (stat.S_ISBLK, "a block device"), (stat.S_ISSOCK, "a socket"))


def open_regular_file(path: str | Path, what: str, max_bytes: int | None = None) -> tuple[BinaryIO, int]:
    """``path`` open for reading and its size, if it is a regular file (of at most ``max_bytes``, if given);
    :class:`FileFormatError` naming the ``what`` (``"label file"``) otherwise.

    Opened without blocking: opening a FIFO for reading waits for a writer, forever if none comes. The checks
    are made on the open file, so what is read is what was checked (O_NONBLOCK changes nothing for a regular
    file's reads).
    """
    try:
        descriptor = os.open(path, os.O_RDONLY | os.O_NONBLOCK | os.O_CLOEXEC)
    except OSError as error:
        raise FileFormatError(path, f"cannot read: {error}") from None
    try:
        info = os.fstat(descriptor)
        if not stat.S_ISREG(info.st_mode):
            kind = next((name for test, name in _KINDS if test(info.st_mode)), "something else")
            raise FileFormatError(path, f"not a regular file but {kind}: a {what} is read from a file")
        if max_bytes is not None and info.st_size > max_bytes:
            raise FileFormatError(path, f"{info.st_size} bytes, more than the {max_bytes} a {what} may have")
        return os.fdopen(descriptor, "rb"), info.st_size
    except BaseException:
        os.close(descriptor)
        raise


def read_regular_file(path: str | Path, what: str, max_bytes: int) -> bytes:
    """The bytes of ``path``, checked as :func:`open_regular_file` does; a file that grew past ``max_bytes``
    since it was checked is refused too (one byte more than allowed is read to tell)."""
    file, _ = open_regular_file(path, what, max_bytes)
    with file:
        data = file.read(max_bytes + 1)
    if len(data) > max_bytes:
        raise FileFormatError(path, f"more than the {max_bytes} bytes a {what} may have")
    return data


def parse_problem(error: ValueError) -> str:
    """What a JSON or TOML parser's ValueError means for the file's author. Python refuses to convert an
    integer of more than ``sys.get_int_max_str_digits()`` digits (the conversion takes quadratic time) with
    advice for programmers; any other ValueError says what it says."""
    if str(error).startswith("Exceeds the limit"):
        return f"an integer of more than {sys.get_int_max_str_digits()} digits"
    return str(error)


def read_json_file(path: str | Path, what: str, max_bytes: int, *, max_depth: int = MAX_JSON_DEPTH,
                   parse_constant: Callable[[str], object] | None = None) -> object:
    """The JSON value of the UTF-8 file ``path``, read as :func:`read_regular_file` reads it and refused before
    parsing when it nests more than ``max_depth`` deep (the parser recurses once per level: 100 000 levels raise
    RecursionError). Every problem is a :class:`FileFormatError` naming the file (and the line, when known)."""
    raw = read_regular_file(path, what, max_bytes)
    try:
        return json.loads(check_json_bounds(raw, max_bytes, max_depth).decode("utf-8"), parse_constant=parse_constant)
    except PayloadError as error:
        raise FileFormatError(path, str(error).removeprefix("malformed: ")) from None
    except json.JSONDecodeError as error:
        raise FileFormatError(path, f"invalid JSON: {error.msg}", error.lineno) from None
    except UnicodeDecodeError as error:
        raise FileFormatError(path, f"not UTF-8: {error}") from None
    except ValueError as error:
        raise FileFormatError(path, f"invalid JSON: {parse_problem(error)}") from None


_JSON5_MARK = re.compile(r"""[{}\[\]"']|//|/\*""")
_JSON5_REST = {
    '"': re.compile(r'[^"\\]*(?:\\.[^"\\]*)*"', re.S), "'": re.compile(r"[^'\\]*(?:\\.[^'\\]*)*'", re.S),
    "//": re.compile(r"[^\n]*"), "/*": re.compile(r".*?\*/", re.S),
}
"""What ends a string or comment that a mark of ``_JSON5_MARK`` opens."""


def json5_nested_deeper_than(text: str, max_depth: int) -> bool:
    """Whether the objects and arrays of JSON5 ``text`` nest more than ``max_depth`` deep, brackets in strings
    (either quote) and comments ignored; found without parsing, in one pass. An unterminated string or comment
    ends the scan: a parser refuses that text anyway.

    >>> json5_nested_deeper_than("{a: [1, '[[['], /* {{{ */ b: {}}", 2)
    False
    >>> json5_nested_deeper_than("{a: [[1]]}", 2)
    True
    """
    depth = position = 0
    while (mark := _JSON5_MARK.search(text, position)) is not None:
        position = mark.end()
        if mark.group() in ("{", "["):
            depth += 1
            if depth > max_depth:
                return True
        elif mark.group() in ("}", "]"):
            depth -= 1
        else:
            rest = _JSON5_REST[mark.group()].match(text, position)
            if rest is None:
                return False
            position = rest.end()
    return False
