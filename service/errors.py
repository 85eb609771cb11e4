"""The one exception tree of the project, split by phase.

Every error the project raises on purpose derives from :class:`RolloverError`,
so that the CLI can turn it into one clear line and exit code 2.
"""


class RolloverError(Exception):
    """Root of all errors raised on purpose by this project."""


class ConfigError(RolloverError):
    """A configuration or parameter file is missing, malformed or out of range."""


class ScenarioError(RolloverError):
    """An unknown scenario name or an inconsistent scenario definition."""


class RoadError(RolloverError):
    """A road profile cannot be built or read (bad CSV, bad class, bad event)."""


class CanError(RolloverError):
    """Base of the CAN phase: database, encoding and decoding of frames."""


class DatabaseError(CanError):
    """The DBC file cannot be loaded or does not match the bus contract."""


class EncodeError(CanError):
    """A signal value cannot be encoded into its frame (out of range, missing)."""


class DecodeError(CanError):
    """A frame cannot be decoded (wrong DLC, unknown ID, failed E2E check)."""


class BusError(CanError):
    """The CAN bus cannot be opened or went down."""


class LogError(RolloverError):
    """A drive log cannot be written or read."""


class SimulationError(RolloverError):
    """The plant simulation failed (non-finite state, bad step)."""


class EstimationError(RolloverError):
    """An estimator was misconfigured or diverged."""
