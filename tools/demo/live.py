"""The demo's live view: each vehicle's OD4 session (its own CID) read on 127.0.0.1, drawn as a small table.

:class:`VehicleView` keeps what the table shows of one vehicle, fed by :meth:`LiveView.attach` callbacks:
the path position from gnss_proxy's ``GeodeticWgs84Reading`` (projected on the vehicle's path), the speed
from ``GroundSpeedReading``, the controller's mode and spacing error from ``cic.ControllerState`` and the
state RTT from comm_5g's ``cic.LinkStatus``.  :func:`phase_of` and :func:`render` are pure.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from odvd import Envelope
    from odvd.session import OD4Session
    from services.common.geometry import Intersection

__all__ = ["MODE_NAMES", "LiveView", "VehicleView", "phase_of", "render"]

MODE_NAMES = {0: "idle", 1: "cooperative", 2: "fallback", 3: "fallback-go", 4: "passive", 5: "crossed"}
SETTLED_SPACING_M = 0.5  # as the simulator's settling metric
FRESH_S = 1.0  # a vehicle with no position for this long shows "no data"


def phase_of(
    p: float | None,
    length: float,
    ca_entry: float,
    ca_exit: float,
    r_cz: float,
    mode: int | None,
    spacing_error: float | None,
) -> str:
    """approaching / cooperating / settled / crossing / crossed (or fallback) for one vehicle."""
    if p is None:
        return "no data"
    if p - length > ca_exit:
        return "crossed"
    if p > ca_entry:
        return "crossing"
    if mode in (2, 3):
        return "fallback"
    if -p > r_cz or mode in (None, 0):
        return "approaching"
    if spacing_error is not None and abs(spacing_error) < SETTLED_SPACING_M:
        return "settled"
    return "cooperating"


@dataclass
class VehicleView:
    whoami: str
    cid: int
    path: str
    length: float
    human: bool
    gnss_id: int = 0
    p: float | None = None
    speed: float | None = None
    mode: int | None = None
    rank: int | None = None
    spacing_error: float | None = None
    rtt_ms: float | None = None
    link: int | None = None
    last_position: float = 0.0  # time.monotonic() of the last position
    ca_enter_t: float | None = None  # scenario time of the front entering the conflict area
    ca_exit_t: float | None = None  # ... of the rear leaving it
    messages: int = 0


@dataclass
class LiveView:
    intersection: Intersection
    r_cz: float
    vehicles: list[VehicleView]
    time_scale: float = 1.0
    t_start: float | None = None  # time.time() of the scenario start (warped clock of the fleet)
    events: list[str] = field(default_factory=list)

    def ca_bounds(self, v: VehicleView) -> tuple[float, float]:
        path = self.intersection.path(v.path)
        return float(path.ca_entry), float(path.ca_exit)

    def scenario_time(self, now_wall: float | None = None) -> float:
        if self.t_start is None:
            return 0.0
        real = (time.time() if now_wall is None else now_wall) - self.t_start
        return real * self.time_scale

    def attach(self, od4: OD4Session, v: VehicleView) -> None:
        """Subscribe ``v`` to its vehicle's session."""

        def on_wgs84(msg: Any, env: Envelope) -> None:
            if env.sender_stamp != v.gnss_id:
                return
            v.messages += 1
            p = float(self.intersection.path_position(v.path, float(msg.latitude), float(msg.longitude)))
            v.p = p
            v.last_position = time.monotonic()
            self._crossing(v, p)

        def on_speed(msg: Any, env: Envelope) -> None:
            v.speed = float(msg.groundSpeed)

        def on_state(msg: Any, env: Envelope) -> None:
            v.mode, v.rank = int(msg.mode), int(msg.platoonRank)
            v.spacing_error = float(msg.spacingError)

        def on_link(msg: Any, env: Envelope) -> None:
            v.link = int(msg.status)
            rtt = float(msg.stateRtt)
            v.rtt_ms = rtt if math.isfinite(rtt) else None  # on comm_5g's (warped) clock: scenario ms

        od4.on("opendlv.proxy.GeodeticWgs84Reading", on_wgs84)
        od4.on("opendlv.proxy.GroundSpeedReading", on_speed)
        od4.on("cic.ControllerState", on_state)
        od4.on("cic.LinkStatus", on_link)

    def _crossing(self, v: VehicleView, p: float) -> None:
        entry, exit_ = self.ca_bounds(v)
        t = self.scenario_time()
        if v.ca_enter_t is None and p > entry:
            v.ca_enter_t = t
            self.events.append(f"{t:5.1f} s  {v.whoami} enters the conflict area")
        if v.ca_exit_t is None and p - v.length > exit_:
            v.ca_exit_t = t
            self.events.append(f"{t:5.1f} s  {v.whoami} has crossed")

    def phase(self, v: VehicleView) -> str:
        if v.p is not None and time.monotonic() - v.last_position > FRESH_S and v.ca_exit_t is None:
            return "no data"
        entry, exit_ = self.ca_bounds(v)
        return phase_of(v.p, v.length, entry, exit_, self.r_cz, v.mode, v.spacing_error)

    def crossing_order(self) -> list[str]:
        entered = [v for v in self.vehicles if v.ca_enter_t is not None]
        return [v.whoami for v in sorted(entered, key=lambda v: v.ca_enter_t or 0.0)]

    def conflicts(self) -> int:
        """Pairs whose conflict-area occupancy overlapped (so far)."""
        n = 0
        vs = [v for v in self.vehicles if v.ca_enter_t is not None]
        for i, a in enumerate(vs):
            for b in vs[i + 1 :]:
                a_out = a.ca_exit_t if a.ca_exit_t is not None else math.inf
                b_out = b.ca_exit_t if b.ca_exit_t is not None else math.inf
                if (a.ca_enter_t or 0.0) < b_out and (b.ca_enter_t or 0.0) < a_out:
                    n += 1
        return n

    def all_crossed(self) -> bool:
        return all(v.ca_exit_t is not None for v in self.vehicles)

    def rows(self) -> list[dict[str, Any]]:
        out = []
        for v in self.vehicles:
            out.append(
                {
                    "whoami": v.whoami,
                    "cid": v.cid,
                    "distance": None if v.p is None else -v.p,
                    "speed": v.speed,
                    "mode": MODE_NAMES.get(v.mode, str(v.mode)) if v.mode is not None else None,
                    "rank": v.rank,
                    "rtt_ms": v.rtt_ms,
                    "link": v.link,
                    "phase": self.phase(v),
                }
            )
        return out


def _num(x: float | None, fmt: str) -> str:
    return "-" if x is None or not math.isfinite(x) else format(x, fmt)


def render(
    rows: Sequence[dict[str, Any]], *, t: float, order: Sequence[str], conflicts: int, note: str = ""
) -> list[str]:
    """The table as lines: one per vehicle, a header and a status line."""
    head = f"{'vehicle':<8} {'CID':>4} {'to centre':>10} {'speed':>9} {'mode':<12} {'rank':>4} {'state RTT':>10}  phase"
    lines = [
        f"t = {t:6.1f} s   crossing order so far: {' > '.join(order) or '-'}   conflicts: {conflicts}",
        head,
    ]
    for r in rows:
        rank = "-" if r["rank"] is None or r["rank"] < 0 else str(r["rank"])
        rtt = _num(r["rtt_ms"], ".1f") + " ms" if r["rtt_ms"] is not None else "-"
        if r["link"] == 0:
            rtt = "link down"
        lines.append(
            f"{r['whoami']:<8} {r['cid']:>4} {_num(r['distance'], '.1f') + ' m':>10} "
            f"{_num(r['speed'], '.2f') + ' m/s':>9} {r['mode'] or '-':<12} {rank:>4} {rtt:>10}  {r['phase']}"
        )
    if note:
        lines.append(note)
    return lines
