"""The one error type that dronecast raises for bad input.

The CLI prints it as a single line (no traceback); library users can catch it.
"""

from __future__ import annotations

from pathlib import Path


class DronecastError(Exception):
    """Bad input or configuration, with the file (and line or byte offset) where it applies."""

    def __init__(self, message: str, path: str | Path | None = None, line: int | None = None):
        self.path = None if path is None else Path(path)
        self.line = line
        self.reason = message
        where = ""
        if path is not None:
            where = f"{path}:{line}: " if line is not None else f"{path}: "
        super().__init__(where + message)


NOT_A_RUN = "not a training run folder (no run.json); run 'dronecast train' first"
