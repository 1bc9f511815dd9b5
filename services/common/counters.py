"""Counters of a service: named integers that start at 0, for the health record and the metrics.

Two forms, one helper: :class:`Counters` is the base of a dataclass whose int fields are the counters
(attribute access, so a typo is a type error), and :func:`counter_dict` is a plain dict of fixed names for
hot paths that bump counters by computed name.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable
from typing import ClassVar

__all__ = ["Counters", "counter_dict"]


@dataclasses.dataclass
class Counters:
    """Base class of a dataclass of counters (every field an int, default 0).

    ``PREFIX`` (a class attribute) goes in front of every name in :meth:`as_dict`, so that the counters of
    several parts of one service (``can_rx_frames``, ``source_bytes``) can share one health record.
    """

    PREFIX: ClassVar[str] = ""

    def as_dict(self) -> dict[str, int]:
        """Every counter by name (with the class's prefix), in declaration order."""
        prefix = self.PREFIX
        return {prefix + f.name: getattr(self, f.name) for f in dataclasses.fields(self)}

    def reset(self) -> None:
        for f in dataclasses.fields(self):
            setattr(self, f.name, 0)


def counter_dict(names: Iterable[str]) -> dict[str, int]:
    """A dict holding each name at 0 (the names a service's metrics export)."""
    return dict.fromkeys(names, 0)
