"""The errors a stage reports as one line naming the file, topic or key."""

from __future__ import annotations


class DataError(ValueError):
    """Input data is missing, corrupt or violates the contract (names the file/topic/key)."""
