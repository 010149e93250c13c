"""Argument types and the error-line parser shared by every ``btd-qp`` command.

Each type is a callable for ``argparse``'s ``type=``: it converts the text and checks the
range, raising :class:`argparse.ArgumentTypeError` with a message that says what is
accepted. :class:`CommandParser` turns every parse error into one line on stderr,
``btd-qp <command>: error: <message>``, and exit status 2 (no usage block, no traceback).
"""

from __future__ import annotations

import argparse
import math
import os
import re
import sys
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import NoReturn

__all__ = [
    "CommandParser",
    "command_error",
    "dask_address",
    "float_range",
    "int_list",
    "int_range",
    "non_negative_int",
    "positive_int",
    "writable_dir",
]

#: Exit status of an interrupted command (128 + SIGINT, the shell convention).
EXIT_INTERRUPTED = 130


class CommandParser(argparse.ArgumentParser):
    """An ``ArgumentParser`` whose errors are one line: ``<prog>: error: <message>``."""

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def command_error(command: str, message: object, code: int = 2) -> int:
    """Print ``btd-qp <command>: error: <message>`` (one line) on stderr; return ``code``."""
    text = " ".join(str(message).split())  # one line, whatever the message holds
    print(f"btd-qp {command}: error: {text}", file=sys.stderr)
    return code


def _int(text: str) -> int:
    try:
        return int(text.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None


def int_range(lo: int | None = None, hi: int | None = None) -> Callable[[str], int]:
    """An integer type accepting ``lo <= n <= hi`` (``None``: unbounded)."""

    def parse(text: str) -> int:
        n = _int(text)
        if (lo is not None and n < lo) or (hi is not None and n > hi):
            if hi is None:
                want = f">= {lo}"
            elif lo is None:
                want = f"<= {hi}"
            else:
                want = f"between {lo} and {hi}"
            raise argparse.ArgumentTypeError(f"expected an integer {want}, got {n}")
        return n

    parse.__name__ = "integer"
    return parse


#: ``n >= 1``.
positive_int = int_range(1)
#: ``n >= 0``.
non_negative_int = int_range(0)


def float_range(
    lo: float | None = None,
    hi: float | None = None,
    *,
    lo_open: bool = False,
    unit: str = "",
) -> Callable[[str], float]:
    """A finite float type in ``[lo, hi]`` (``(lo, hi]`` with ``lo_open``)."""

    def parse(text: str) -> float:
        try:
            x = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
        low_bad = lo is not None and (x <= lo if lo_open else x < lo)
        if not math.isfinite(x) or low_bad or (hi is not None and x > hi):
            parts = []
            if lo is not None:
                parts.append(f"{'>' if lo_open else '>='} {lo:g}{unit}")
            if hi is not None:
                parts.append(f"<= {hi:g}{unit}")
            want = " and ".join(parts) if parts else "finite"
            raise argparse.ArgumentTypeError(f"expected a finite number {want}, got {text}")
        return x

    parse.__name__ = "number"
    return parse


def int_list(lo: int | None = None, hi: int | None = None) -> Callable[[str], list[int]]:
    """A non-empty comma-separated list of integers, each in ``[lo, hi]``."""
    one = int_range(lo, hi)

    def parse(text: str) -> list[int]:
        items = [t for t in text.split(",") if t.strip()]
        if not items:
            raise argparse.ArgumentTypeError(
                f"expected comma-separated integers, got {text!r} (nothing)"
            )
        return [one(t) for t in items]

    parse.__name__ = "integer list"
    return parse


def writable_dir(text: str) -> Path:
    """A directory that exists and is writable, or that can be created.

    Refused: a path that is a file, one below a file, and one whose nearest existing
    ancestor cannot be written to.
    """
    if not text.strip():
        raise argparse.ArgumentTypeError("expected a directory, got an empty path")
    path = Path(text).expanduser()
    if path.exists():
        if not path.is_dir():
            raise argparse.ArgumentTypeError(f"{text} is a file, not a directory")
        if not _can_write_in(path):
            raise argparse.ArgumentTypeError(f"directory {text} is not writable")
        return path
    parent = path.absolute().parent
    while not parent.exists():
        parent = parent.parent
    if not parent.is_dir():
        raise argparse.ArgumentTypeError(f"cannot create {text}: {parent} is a file")
    if not _can_write_in(parent):
        raise argparse.ArgumentTypeError(f"cannot create {text}: {parent} is not writable")
    return path


def _can_write_in(folder: Path) -> bool:
    """Create and remove a file in ``folder`` (permission bits do not tell for root, nor
    on read-only or virtual file systems)."""
    if not os.access(folder, os.W_OK | os.X_OK):
        return False
    try:
        fd, name = tempfile.mkstemp(prefix=".btd-qp-probe-", dir=folder)
    except OSError:
        return False
    os.close(fd)
    os.unlink(name)
    return True


_ADDRESS = re.compile(r"^(?:[a-z][a-z0-9+.-]*://)?(?:\[[0-9a-fA-F:.]+\]|[A-Za-z0-9_.-]+):\d{1,5}$")


def dask_address(text: str) -> str:
    """A Dask scheduler address ``[protocol://]host:port``, e.g. ``tcp://10.0.0.5:8786``."""
    text = text.strip()
    port = text.rsplit(":", 1)[-1]
    if not _ADDRESS.match(text) or not 0 < int(port) < 65536:
        raise argparse.ArgumentTypeError(
            f"expected a Dask scheduler address such as tcp://10.0.0.5:8786, got {text!r}"
        )
    return text
