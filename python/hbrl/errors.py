"""The package's exceptions, in one module that imports nothing from hbrl.

Bad input (the CLI's exit 2, one line naming the field, file or option): `ConfigError`,
`FileCheckError` and its `BufferFileError`, `ReportError`, `OutputError`. A run that stopped:
`TrainDiverged` (exit 1: a non-finite value), `TrainInterrupted` and `Interrupted` (Ctrl-C after
saving what was finished: exit 130, or 143 on SIGTERM), `SweepInterrupted` (Ctrl-C or SIGTERM
while a sweep's runs went). The modules that raise them re-export
them (``from hbrl.config import ConfigError`` keeps working).
"""

from __future__ import annotations

__all__ = [
    "INPUT_ERRORS", "BufferFileError", "ConfigError", "FileCheckError", "Interrupted",
    "OutputError", "ReportError", "SweepInterrupted", "TrainDiverged", "TrainInterrupted",
]


class ConfigError(ValueError):
    """An invalid configuration value or file; the message names the field or file."""


class FileCheckError(ValueError):
    """A file that fails its checks; the message (one line) names the file and the member,
    line or column."""


class BufferFileError(FileCheckError):
    """A warm-start buffer file that cannot be used; the message names the file and the problem."""


class ReportError(ValueError):
    """Bad input to the results tools: a missing, empty or foreign run or folder, or an unusable
    option or baseline; the message names it."""


class OutputError(OSError):
    """An output file or folder cannot be written; the message names it."""


class TrainDiverged(RuntimeError):
    """A non-finite loss, parameter or belief stopped training; the last good checkpoint stays."""


class TrainInterrupted(Exception):
    """Training stopped by Ctrl-C after writing a checkpoint; the message says how to resume."""


class Interrupted(Exception):
    """A command stopped by Ctrl-C after saving what was finished."""


#: The package's bad-input errors (the CLI's exit 2).
INPUT_ERRORS: tuple[type[Exception], ...] = (
    ConfigError, FileCheckError, ReportError, OutputError,
)


class SweepInterrupted(KeyboardInterrupt):
    """Ctrl-C or SIGTERM while the runs went: finished runs are kept; the message says so."""
