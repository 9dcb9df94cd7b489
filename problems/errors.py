"""The one error type for a mistake in what the user asked for (an unknown name, a bad
value, a damaged or missing file): the command line prints its message in one line and exits
with status 2; anything else is a bug and keeps its traceback."""


class UsageError(ValueError):
    """A user's mistake; the message names what and where."""


def one_line(message) -> str:
    """A message as the command line prints it: one line, whatever it quotes (a value the user gave
    may hold a newline or other control characters; they are shown escaped, as in a Python string)."""
    text = str(message).strip()
    return "".join(ch if ch.isprintable() or ch == " " else repr(ch)[1:-1] for ch in text)
