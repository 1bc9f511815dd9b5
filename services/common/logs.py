"""Logging helpers of the services: a fault that repeats is logged once per kind, and counted."""

from __future__ import annotations

import logging

__all__ = ["LogOnce"]


class LogOnce:
    """Log a message the first time its key is seen (a repeating fault: its counter says how often).

    ``warn = LogOnce(log)``; ``warn("connect", logging.WARNING, "cannot connect: %s", err)``; after the fault
    has cleared, :meth:`forget` lets the next occurrence be logged again.  At most ``max_keys`` keys are
    remembered, so keys built from peer data cannot grow memory without bound.
    """

    def __init__(self, logger: logging.Logger, *, max_keys: int = 1024) -> None:
        self.logger = logger
        self.max_keys = max_keys
        self._seen: set[str] = set()

    def __call__(self, key: str, level: int, msg: str, *args: object, exc_info: bool = False) -> bool:
        """Log ``msg % args`` at ``level`` unless ``key`` was logged before; True if it was logged now."""
        if key in self._seen:
            return False
        if len(self._seen) >= self.max_keys:
            self._seen.clear()
        self._seen.add(key)
        self.logger.log(level, msg + " (logged once; see the counters)", *args, exc_info=exc_info)
        return True

    def forget(self, key: str) -> None:
        self._seen.discard(key)

    def __contains__(self, key: str) -> bool:
        return key in self._seen
