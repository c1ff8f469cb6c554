"""The exception types for user mistakes.

The CLI turns a :class:`BtfInputError` into a single message and exit status 2, without a
traceback; anything else is a bug and keeps its traceback.
"""


class BtfInputError(ValueError):
    """Bad input from the user: the message names the file or key and what is wrong."""


class BtfOutputError(BtfInputError, OSError):
    """An output cannot be written (a read-only or full disk): the message names the path.

    Not a bug, so the CLI reports it as it reports a user mistake; still an OSError for the
    callers that catch those.
    """
