"""The one exception type of the package.

Every problem a user can fix (a bad scene key, a missing file, a malformed CSV
row) is raised as :class:`NightbakeError` with the file, key or line it
concerns. Only the CLI catches it, prints the message and exits with code 2.
"""

from __future__ import annotations

from pathlib import Path


class NightbakeError(Exception):
    """A user-facing error: ``where`` names the file (and line or key)."""

    exit_code = 2

    def __init__(self, message: str, where: str | Path | None = None, line: int | None = None):
        self.message = message
        self.where = None if where is None else str(where)
        self.line = line
        super().__init__(str(self))

    def __str__(self) -> str:
        if self.where is None:
            return self.message
        loc = self.where if self.line is None else f"{self.where}:{self.line}"
        return f"{loc}: {self.message}"


class NightbakeWarning(UserWarning):
    """Something the user should know about the result (an input clamped, an estimate coarsened):
    stage modules warn with it, the CLI prints it as a warning line."""
