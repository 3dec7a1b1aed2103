"""Errors a user can cause with a file or a value: each names where, what, and what is allowed."""
from __future__ import annotations

from pathlib import Path


class ConfigError(ValueError):
    """A bad scenario, robot or joint-parameter file (or value in it)."""

    def __init__(self, path: Path | str | None, key: str, value, allowed: str) -> None:
        self.path, self.key, self.value, self.allowed = path, key, value, allowed
        where = f"{path}" if path else "configuration"
        if key:
            where += f": {key}"
        got = "" if value is None else f" = {value!r}"
        super().__init__(f"{where}{got}: expected {allowed}")
