"""The one exception type that the command line turns into a one-sentence message and exit code 2."""


class InputError(ValueError):
    """Bad user input (a file, an option, a volume): the message is one sentence a user can act on."""
