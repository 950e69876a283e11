"""The project's exception types.

Every check of user input raises :class:`ParameterError`, which names the
offending parameter; command-line entry points and nodes turn it into exit
status 2.
"""

__all__ = ["HosmError", "ParameterError", "check_finite", "check_positive", "check_range"]


class HosmError(Exception):
    """Base class of every error hosm_ros raises on purpose."""


class ParameterError(HosmError, ValueError):
    """A parameter is invalid.

    Parameters
    ----------
    name : str
        The parameter's name, as the user spells it.
    message : str
        What is wrong with it (value found, range allowed).
    """

    def __init__(self, name: str, message: str):
        self.name = name
        self.message = message
        super().__init__(f"{name}: {message}")

    def __reduce__(self):
        # Exception pickles as type(self)(*self.args), one argument here: a worker's
        # ParameterError (a Dask or process-pool task) would not come back to the client.
        return type(self), (self.name, self.message)


def check_finite(name: str, value: float) -> float:
    """Return ``float(value)``; raise :class:`ParameterError` if it is not finite."""
    value = float(value)
    if value != value or value in (float("inf"), float("-inf")):
        raise ParameterError(name, f"must be finite, got {value}")
    return value


def check_positive(name: str, value: float) -> float:
    """Return ``float(value)``; raise :class:`ParameterError` unless ``value > 0``."""
    value = check_finite(name, value)
    if not value > 0.0:
        raise ParameterError(name, f"must be > 0, got {value}")
    return value


def check_range(name: str, value: float, low: float, high: float) -> float:
    """Return ``float(value)``; raise :class:`ParameterError` unless ``low <= value <= high``."""
    value = check_finite(name, value)
    if not low <= value <= high:
        raise ParameterError(name, f"must be in [{low}, {high}], got {value}")
    return value
