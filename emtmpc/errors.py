"""One exception hierarchy. Every message names what is wrong, where, the value and the limit.

The CLI turns any :class:`EmtError` into one line on stderr and exit code 2.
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
