"""write_when_healthy: a service's record says ok as soon as the service is, not up to a second later."""

from __future__ import annotations

import asyncio
import json
from pathlib import Path

from services.common.health import check_health, write_when_healthy
from services.common.runtime import Health


async def test_written_the_moment_the_status_source_says_ok(tmp_path: Path) -> None:
    health = Health("svc", tmp_path / "h.json")
    state = {"ok": False}
    health.status_source = lambda: (state["ok"], "up" if state["ok"] else "starting")
    task = asyncio.create_task(write_when_healthy(health))
    await asyncio.sleep(0.05)
    assert not (tmp_path / "h.json").exists()
    state["ok"] = True
    assert await asyncio.wait_for(task, 1.0)
    doc = json.loads((tmp_path / "h.json").read_text())
    assert doc["ok"] and doc["detail"] == "up"
    assert check_health(tmp_path / "h.json")[0]


async def test_gives_up_after_the_timeout_and_survives_a_broken_source(tmp_path: Path) -> None:
    health = Health("svc", tmp_path / "h.json")

    def broken() -> tuple[bool, str]:
        raise RuntimeError("boom")

    health.status_source = broken
    assert not await write_when_healthy(health, timeout=0.05)
    assert not (tmp_path / "h.json").exists()
    health.status_source = None
    assert await write_when_healthy(health, timeout=0.05)  # no source: the record's own ok (True)
