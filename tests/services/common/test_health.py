"""Health.run: a service's record says ok as soon as the service is, not up to a period later."""

from __future__ import annotations

import asyncio
import json
from pathlib import Path

from services.common.health import check_health
from services.common.runtime import Health


def _doc(path: Path) -> dict[str, object]:
    return dict(json.loads(path.read_text()))


async def test_written_the_moment_the_status_source_says_ok(tmp_path: Path) -> None:
    health = Health("svc", tmp_path / "h.json")
    state = {"ok": False}
    task = asyncio.create_task(health.run(period=10.0))
    await asyncio.sleep(0.05)
    # the first record comes before the service has a status source (as run_service starts it)
    first = _doc(tmp_path / "h.json")
    health.status_source = lambda: (state["ok"], "up" if state["ok"] else "starting")
    await asyncio.sleep(0.05)
    assert _doc(tmp_path / "h.json")["ts"] == first["ts"]  # not ok yet: nothing new before the period
    state["ok"] = True
    await asyncio.sleep(0.05)  # far less than the 10 s period
    doc = _doc(tmp_path / "h.json")
    assert doc["ok"] and doc["detail"] == "up" and doc["ts"] != first["ts"]
    assert check_health(tmp_path / "h.json")[0]
    task.cancel()


async def test_keeps_the_period_after_the_start_and_survives_a_broken_source(tmp_path: Path) -> None:
    health = Health("svc", tmp_path / "h.json")

    def broken() -> tuple[bool, str]:
        raise RuntimeError("boom")

    health.status_source = broken
    task = asyncio.create_task(health.run(period=0.1, ready_timeout=0.05))
    await asyncio.sleep(0.03)
    doc = _doc(tmp_path / "h.json")
    assert not doc["ok"] and "boom" in str(doc["detail"])
    stamps = set()
    for _ in range(6):  # past the start: one record per period, still reporting the broken source
        await asyncio.sleep(0.05)
        stamps.add(_doc(tmp_path / "h.json")["ts"])
    assert 2 <= len(stamps) <= 4, stamps
    assert not task.done()
    task.cancel()
