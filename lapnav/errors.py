"""Typed errors of the core (a command turns them into a one-line message and exit code 2)."""


class LapnavError(Exception):
    """Base class: bad input that the user can fix (file, parameter, data)."""


class InputError(LapnavError):
    """An input (file, array, message) is malformed or missing."""


class MapFormatError(LapnavError):
    """A map directory is corrupt, of a foreign format or of an unsupported version."""
