"""Hermes' monitor as a test reads it: ``/v1/monitor`` (WebSocket, one JSON document per traffic update).

From each vehicle's ``pathPosition`` and ``length`` and the intersection's conflict-area bounds on its path,
:func:`watch` derives when each vehicle's front entered the conflict area and its rear left it (Hermes'
``globalTimestamp``), so the crossing order and any overlap come from the edge server's own view.
"""

from __future__ import annotations

import asyncio
import json
import time
from dataclasses import dataclass, field
from typing import Any

from websockets.asyncio.client import connect


@dataclass
class MonitorView:
    seen: dict[str, dict[str, Any]] = field(default_factory=dict)  # whoami -> latest entry
    first_seen: dict[str, float] = field(default_factory=dict)
    enter: dict[str, float] = field(default_factory=dict)
    exit: dict[str, float] = field(default_factory=dict)
    documents: int = 0

    def order(self) -> list[str]:
        return sorted(self.enter, key=lambda w: self.enter[w])

    def overlaps(self) -> list[tuple[str, str]]:
        out = []
        names = self.order()
        for i, a in enumerate(names):
            for b in names[i + 1 :]:
                a_out = self.exit.get(a, float("inf"))
                b_out = self.exit.get(b, float("inf"))
                if self.enter[a] < b_out and self.enter[b] < a_out:
                    out.append((a, b))
        return out


async def watch(
    url: str,
    bounds: dict[str, tuple[float, float]],
    *,
    until: str = "crossed",
    timeout: float = 120.0,
    seconds: float | None = None,
) -> MonitorView:
    """Follow the monitor until every vehicle of ``bounds`` (whoami -> (ca_entry, ca_exit)) has crossed
    (``until="crossed"``) or for ``seconds``; TimeoutError after ``timeout`` s."""
    view = MonitorView()
    t0 = time.monotonic()
    async with connect(url, open_timeout=20, max_size=2**22) as ws:
        while True:
            left = timeout - (time.monotonic() - t0)
            if seconds is not None and time.monotonic() - t0 >= seconds:
                return view
            if left <= 0:
                raise TimeoutError(f"after {timeout:.0f} s: entered {view.enter}, left {view.exit}")
            doc = json.loads(await asyncio.wait_for(ws.recv(), timeout=left))
            view.documents += 1
            t = doc["globalTimestamp"] * 1e-6
            for v in doc.get("vehicles", []):
                w = v["whoami"]
                view.seen[w] = v
                view.first_seen.setdefault(w, t)
                if w not in bounds or v.get("pathPosition") is None:
                    continue
                entry, exit_ = bounds[w]
                p, length = float(v["pathPosition"]), float(v["length"])
                if w not in view.enter and p > entry:
                    view.enter[w] = t
                if w not in view.exit and p - length > exit_:
                    view.exit[w] = t
            if until == "crossed" and seconds is None and all(w in view.exit for w in bounds):
                return view
