"""Exception types raised by torchmi.

Every error names the argument that was wrong, what was received and what was expected.
They subclass the built-in exception a user would catch anyway (``ValueError``), so
``except ValueError`` keeps working.
"""

from __future__ import annotations


class TorchmiError(Exception):
    """Base class of all torchmi errors."""


class ShapeError(TorchmiError, ValueError):
    """A tensor argument has the wrong shape (names the argument, the shape got and expected)."""


class NonFiniteError(TorchmiError, ValueError):
    """A tensor argument holds NaN or Inf."""


class UnreachableError(TorchmiError, ValueError):
    """A task-space target lies outside the arm's reachable workspace."""


class FitError(TorchmiError, RuntimeError):
    """A fit degenerated beyond what regularisation can repair."""


class CheckpointError(TorchmiError, ValueError):
    """A checkpoint file is missing, truncated, foreign or unsafe to load."""


class DataFormatError(TorchmiError, ValueError):
    """A data file is malformed (names the file and the line)."""


class RankError(TorchmiError, RuntimeError):
    """A process of a distributed run failed; raised on every rank so that none hangs.

    ``failures`` maps each failed rank to its message."""

    def __init__(self, message: str, failures: dict[int, str]) -> None:
        super().__init__(message)
        self.failures = failures
