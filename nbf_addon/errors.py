"""Errors that reach the user as one line: operators report them, the command line exits 2."""


class InputError(Exception):
    """Bad input with a one-line cause and remedy. Nothing already written has been touched."""


class Cancelled(Exception):
    """The user cancelled long work; earlier results are intact."""
