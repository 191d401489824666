"""Units of time shared by every layer (the model counts seconds; reports speak of hours)."""

from __future__ import annotations

__all__ = ["SECONDS_PER_HOUR", "SECONDS_PER_MINUTE"]

SECONDS_PER_HOUR = 3600.0
"""s per hour of robot time."""
SECONDS_PER_MINUTE = 60.0
"""s per minute of robot time."""
