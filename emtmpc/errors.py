"""One exception hierarchy. Every message names what is wrong, where, the value and the limit.

The CLI turns any :class:`EmtError` into one line on stderr and exit code 2, and so does an
``OSError`` on a path the user gave (:func:`os_error_message`).
"""


class EmtError(Exception):
    """Base of every error this package raises on bad input."""


class ConfigError(EmtError):
    """A configuration file or value is invalid."""


class CycleError(EmtError):
    """A drive-cycle file is invalid."""


class AHPError(EmtError):
    """A judgment matrix or weight set is invalid."""


class ArtifactError(EmtError):
    """A saved artifact (e.g. a DP value function) is missing, corrupt or does not match."""


class CANError(EmtError):
    """A CAN database or frame is invalid."""


class EstimationError(EmtError):
    """Bad input to the estimation code (profile, power beyond the battery, estimator kind)."""


def os_error_message(exc: OSError) -> str:
    """The one line of an ``OSError`` on a path the user gave (an unreadable input, an unwritable
    output): the path and the reason. The ``emt`` command and the benchmark scripts' entry print
    it after their ``<name>: error: ``."""
    return f"{exc.filename or ''}: {exc.strerror or exc}"
