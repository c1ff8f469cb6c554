"""The one exception type for user mistakes.

The CLI turns a :class:`BtfInputError` into a single message and a non-zero exit, without a
traceback; anything else is a bug and keeps its traceback.
"""


class BtfInputError(ValueError):
    """Bad input from the user: the message names the file or key and what is wrong."""
