"""Errors meant for people: each message is one line naming the field or file and what is allowed."""


class HiqcError(Exception):
    """Bad input (a config value, a dataset file, a command-line argument).

    The CLI prints the message as one line and exits with status 2, before anything is started
    or written.
    """


def fail(message: str) -> None:
    """Raise a :class:`HiqcError`; a one-line message is enforced so that CLIs print it as is."""
    raise HiqcError(" ".join(message.split()))
