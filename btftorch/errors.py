"""The exception types for user mistakes, and how a console command reports them.

The CLI turns a :class:`BtfInputError` into a single message and exit status 2, without a
traceback; anything else is a bug and keeps its traceback.
"""

from __future__ import annotations

import sys
from collections.abc import Callable
from typing import TypeVar

#: Exit statuses of the console commands: a user mistake (one message, no traceback), a bug.
EXIT_INPUT_ERROR = 2
EXIT_BUG = 1

_Result = TypeVar("_Result")


class BtfInputError(ValueError):
    """Bad input from the user: the message names the file or key and what is wrong."""


class BtfOutputError(BtfInputError, OSError):
    """An output cannot be written (a read-only or full disk): the message names the path.

    Not a bug, so the CLI reports it as it reports a user mistake; still an OSError for the
    callers that catch those.
    """


def run_command(prog: str, action: Callable[[], _Result], done: Callable[[_Result], str]) -> int:
    """A small console command's exit status: ``action()``, then ``done(its result)`` printed
    and 0; a BtfInputError is the line ``prog: message`` on stderr and EXIT_INPUT_ERROR."""
    try:
        result = action()
    except BtfInputError as err:
        print(f"{prog}: {err}", file=sys.stderr)
        return EXIT_INPUT_ERROR
    print(done(result))
    return 0
