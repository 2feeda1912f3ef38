"""The project's own error types. Every user-facing failure is one of these."""

from __future__ import annotations

from pathlib import Path


class PlanarReconError(Exception):
    """Base class of every error the engine raises on purpose."""


class InputError(PlanarReconError):
    """Bad input data. The message names the file (when there is one) and the problem."""

    def __init__(self, message: str, path: str | Path | None = None):
        self.path = None if path is None else Path(path)
        self.problem = message
        super().__init__(f"{path}: {message}" if path is not None else message)


class CancelledError(PlanarReconError):
    """The caller asked the reconstruction to stop; what was built so far is kept."""
