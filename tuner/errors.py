"""The one error type the command line turns into a one-line message and exit 2."""


class InputError(Exception):
    """Bad user input (a file, a field, a value); the message is the line shown."""
