"""Errors that reach the user as one line (the CLI prints them and exits 2)."""

from __future__ import annotations

from pathlib import Path


class InputError(ValueError):
    """Bad user input: a missing or corrupt file, a bad field, an unknown layout.

    The message names the file (or field) and what is wrong, on one line.
    """

    def __init__(self, where: str | Path | None, what: str):
        self.where = str(where) if where is not None else None
        self.what = what
        super().__init__(f"{self.where}: {what}" if self.where else what)
