"""Virtual platoon membership and order (pure logic, no I/O).

* **Members**: every connected vehicle inside the cooperation zone (proximity <= r_cz), human-driven
  vehicles included, until it has left the conflict area (its rear, ``p - length``, passed ``ca_exit``).
  A vehicle that crossed stays out until it has left the cooperation zone (then it is forgotten, so it can
  join again on a later lap of the test track).
* **Order** (:func:`virtual_platoon_order`): ascending distance to the centre along the own path, i.e.
  descending path position ``p`` (``p < 0`` while approaching); ties broken by ``whoami``.  Control-side
  information: a ``priority`` vehicle goes first; a ``forced_order`` list overrides everything (members
  not in it follow, by distance).
* :class:`VirtualPlatoon` freezes the order while the membership (and the control info) is unchanged, so
  that two vehicles at similar distances do not swap places back and forth.  A vehicle that leaves is
  removed without reordering the others; a vehicle that joins is inserted by its distance.  One exception:
  a member that is closer to the centre than the one ordered ahead of it by more than ``reorder_margin_m``
  takes its place.  Every vehicle freezes its own order at its own moments (when it first sees each
  member), so two near-equal vehicles, one of them faster, can freeze opposite orders: each then takes the
  first slot, and both speed away from the other to the conflict area.  That a member has passed the one
  ahead of it by metres is the same fact in every vehicle's view, so the swap brings the orders together
  again; the law itself never makes a follower pass its predecessor, so the swap follows only what it
  cannot control (a start like that, a driver who speeds past).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

__all__ = [
    "MemberInfo",
    "PlatoonControl",
    "VirtualPlatoon",
    "cooperation_members",
    "has_crossed",
    "in_cooperation_zone",
    "virtual_platoon_order",
]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class MemberInfo:
    """What the platoon logic needs to know about one vehicle."""

    whoami: str
    p: float  # path position of the front, m (negative while approaching)
    length: float = 0.0  # m
    ca_exit: float = math.inf  # path position where its path leaves the conflict area
    proximity: float | None = None  # straight-line distance to the centre, m (None: use |p|)
    connected: bool = True
    human: bool = False

    @property
    def distance(self) -> float:
        """Straight-line distance to the centre used for the cooperation-zone test."""
        return abs(self.p) if self.proximity is None else abs(self.proximity)


@dataclass(frozen=True)
class PlatoonControl:
    """Control-side information (from the traffic manager / operator)."""

    priority: str | None = None  # this whoami goes first
    forced_order: tuple[str, ...] | None = None  # overrides everything


def has_crossed(p: float, length: float, ca_exit: float) -> bool:
    """True once the rear of the vehicle (``p - length``) has passed ``ca_exit``."""
    return p - length > ca_exit


def in_cooperation_zone(info: MemberInfo, r_cz: float) -> bool:
    return info.distance <= r_cz


def cooperation_members(infos: Iterable[MemberInfo], r_cz: float) -> list[MemberInfo]:
    """Connected vehicles inside the cooperation zone that have not yet left the conflict area."""
    return [
        i for i in infos if i.connected and in_cooperation_zone(i, r_cz) and not has_crossed(i.p, i.length, i.ca_exit)
    ]


def _by_distance(infos: Iterable[MemberInfo]) -> list[MemberInfo]:
    return sorted(infos, key=lambda i: (-i.p, i.whoami))


def virtual_platoon_order(members: Sequence[MemberInfo], control: PlatoonControl | None = None) -> tuple[str, ...]:
    """Order of ``members`` (first to cross first): forced order, else priority, else by distance."""
    ctl = control or PlatoonControl()
    names = {m.whoami for m in members}
    if len(names) != len(members):
        raise ValueError("duplicate whoami among platoon members")
    rest = _by_distance(members)
    if ctl.forced_order is not None:
        head = [w for w in dict.fromkeys(ctl.forced_order) if w in names]
        return tuple(head + [m.whoami for m in rest if m.whoami not in head])
    if ctl.priority is not None and ctl.priority in names:
        return (ctl.priority,) + tuple(m.whoami for m in rest if m.whoami != ctl.priority)
    return tuple(m.whoami for m in rest)


class VirtualPlatoon:
    """Stateful membership and frozen order of the virtual platoon."""

    def __init__(self, r_cz: float, reorder_margin_m: float = 3.0) -> None:
        if r_cz <= 0:
            raise ValueError(f"r_cz must be > 0, got {r_cz}")
        if not reorder_margin_m > 0:
            raise ValueError(f"reorder_margin_m must be > 0, got {reorder_margin_m}")
        self.r_cz = float(r_cz)
        self.reorder_margin_m = float(reorder_margin_m)
        self._order: tuple[str, ...] = ()
        self._control: PlatoonControl = PlatoonControl()
        self._crossed: set[str] = set()
        self.changed = False  # did the last update change the order?

    @property
    def order(self) -> tuple[str, ...]:
        return self._order

    @property
    def crossed(self) -> frozenset[str]:
        return frozenset(self._crossed)

    def rank(self, whoami: str) -> int | None:
        """Slot of ``whoami`` in the order (0: first to cross), or None if not a member."""
        try:
            return self._order.index(whoami)
        except ValueError:
            return None

    def update(self, members_info: Iterable[MemberInfo], control: PlatoonControl | None = None) -> tuple[str, ...]:
        """Update membership from the latest vehicle information and return the order."""
        infos = list(members_info)
        ctl = control or PlatoonControl()
        for i in infos:
            if has_crossed(i.p, i.length, i.ca_exit) and in_cooperation_zone(i, self.r_cz):
                self._crossed.add(i.whoami)
            elif not in_cooperation_zone(i, self.r_cz) and i.whoami in self._crossed and i.p > i.ca_exit:
                self._crossed.discard(i.whoami)  # gone: may join again on a later approach
        members = [m for m in cooperation_members(infos, self.r_cz) if m.whoami not in self._crossed]
        names = {m.whoami for m in members}
        old = self._order
        if ctl != self._control or not old:
            new = virtual_platoon_order(members, ctl)
        elif names == set(old):
            new = old  # frozen
        else:
            kept = [w for w in old if w in names]
            joined = [m for m in _by_distance(members) if m.whoami not in set(old)]
            if ctl.forced_order is not None or ctl.priority is not None:
                new = virtual_platoon_order(members, ctl)
            else:
                by_name = {m.whoami: m for m in members}
                order = list(kept)
                for m in joined:
                    pos = next((k for k, w in enumerate(order) if by_name[w].p < m.p), len(order))
                    order.insert(pos, m.whoami)
                new = tuple(order)
        if ctl.forced_order is None and ctl.priority is None and len(new) > 1:
            new = self._passed(new, {m.whoami: m.p for m in members})
        self._control = ctl
        self.changed = new != old
        if self.changed:
            log.debug("virtual platoon order %s -> %s", old, new)
        self._order = new
        return new

    def _passed(self, order: tuple[str, ...], p: dict[str, float]) -> tuple[str, ...]:
        """``order`` with every member that is more than ``reorder_margin_m`` closer to the centre than the
        one ahead of it moved in front of it (repeated until none is)."""
        out = list(order)
        margin = self.reorder_margin_m
        swapped = True
        while swapped:
            swapped = False
            for k in range(1, len(out)):
                if p[out[k]] > p[out[k - 1]] + margin:
                    log.info("%s passed %s by %.1f m: it goes first", out[k], out[k - 1], p[out[k]] - p[out[k - 1]])
                    out[k - 1], out[k] = out[k], out[k - 1]
                    swapped = True
        return tuple(out)
