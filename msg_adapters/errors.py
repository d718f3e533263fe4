"""Typed errors for malformed messages (a node logs them and drops the message)."""


class AdapterError(ValueError):
    """A message cannot be converted: the text says which field and why."""


class EncodingError(AdapterError):
    """Unknown or unsupported image encoding."""


class SizeError(AdapterError):
    """Data length does not match step*height, or sizes disagree."""


class CameraInfoError(AdapterError):
    """CameraInfo is unusable (zero K, wrong lengths, ...)."""
