"""Errors a user can cause with a file or a value (one class, shared with the arm descriptions)."""
from arm_description import ConfigError

__all__ = ["ConfigError"]
