"""The one error type for a mistake in what the user asked for (an unknown name, a bad
value, a damaged or missing file): the command line prints its message in one line and exits
with status 2; anything else is a bug and keeps its traceback."""


class UsageError(ValueError):
    """A user's mistake; the message names what and where."""
