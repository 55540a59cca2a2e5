"""One error tree for the rig.

Every message names the object it is about and, where it applies, what was expected
against what was found. The CLI catches :class:`RigError`, prints ``error: ...`` and
exits with code 2.
"""


class RigError(Exception):
    """Base of every error the rig raises on purpose."""


class ConfigError(RigError, ValueError):
    """A configuration file is malformed: the message names the file and the dotted key."""


class DbcError(RigError, ValueError):
    """A DBC file, message or signal is missing or wrong."""


class ScheduleError(RigError, ValueError):
    """The time-triggered schedule is inconsistent with itself, the DBC or the bit rate."""


class NodeTimeout(RigError, TimeoutError):
    """A node or process did not answer in time."""


class BusError(RigError):
    """A bus could not be opened or was configured in a way the rig refuses."""


class DesignError(RigError, ValueError):
    """A control design cannot be computed for the given model: the message says which condition fails."""


class UsageError(RigError):
    """Bad command-line input (an unknown node, a bad frame syntax, a typo)."""
