"""The one exception type users see: a message that fits on one line and says what to do."""


class RuinkitError(Exception):
    """A problem with the user's input, parameters or environment (not a bug in ruinkit)."""


class ParameterError(RuinkitError):
    """An unknown, mistyped or out-of-range parameter."""
