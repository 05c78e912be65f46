"""Named exceptions raised at torchdrift's public boundary.

Every error that a user can provoke with bad input is one of these, with a
message that says what is wrong and which value caused it.
"""


class TorchDriftError(Exception):
    """Base class of all torchdrift errors."""


class ParameterError(TorchDriftError, ValueError):
    """A physical or algorithmic parameter is out of its valid range."""


class ShapeError(TorchDriftError, ValueError):
    """A tensor argument does not have the documented shape."""


class StateError(TorchDriftError, ValueError):
    """A state is outside the domain of the model (e.g. zero speed, NaN)."""


class ConfigError(TorchDriftError, ValueError):
    """A configuration file or mapping names an unknown key or an impossible value."""


class CheckpointError(TorchDriftError):
    """A checkpoint is corrupt, truncated or incompatible with this version."""


class DataError(TorchDriftError, ValueError):
    """Logged data is malformed, non-finite or of the wrong layout."""


class SolverError(TorchDriftError, RuntimeError):
    """A numerical solver (e.g. a pluggable QP solver) returned no solution."""


class RunInterrupted(KeyboardInterrupt):
    """A closed-loop run stopped by Ctrl-C; ``result`` holds what it finished.

    A :class:`KeyboardInterrupt`, so code that does not look for it stops as before.
    """

    def __init__(self, result):
        super().__init__("run interrupted")
        self.result = result
