"""Exception hierarchy shared by every quad2d package (one base class)."""


class Quad2dError(Exception):
    """Base class of every error quad2d raises on purpose."""


class InvalidParameterError(Quad2dError, ValueError):
    """A parameter value was refused; ``field`` names the offending parameter."""

    def __init__(self, field: str, message: str):
        self.field = field
        super().__init__(f"invalid parameter '{field}': {message}")


class InvalidInputError(Quad2dError, ValueError):
    """A runtime input (state, command, disturbance) was malformed or non-finite."""
