"""The monitor page in headless Chromium against a real Hermes and a moving test fleet (screenshot kept)."""

from __future__ import annotations

import asyncio
import time
from pathlib import Path

import pytest

from tests.support.require import require_chromium

from .helpers import FLEET, run_fleet
from .test_protocol import arun, hermes

ROOT = Path(__file__).resolve().parents[3]
INTERSECTION = str(ROOT / "scenarios" / "astazero-intersection.yaml")
ARTIFACT = ROOT / "artifacts" / "hermes-monitor.png"
ARGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-quic",
    "--no-first-run",
    "--disable-component-update",
    "--disable-sync",
]

pytestmark = [
    pytest.mark.browser,
    pytest.mark.timeout(90),
]


def test_monitor_page_shows_the_fleet_within_two_seconds() -> None:
    from playwright.async_api import async_playwright

    chromium = require_chromium()

    async def main() -> None:
        async with hermes(intersections=(INTERSECTION,)) as h:
            stop = asyncio.Event()
            fleet = asyncio.create_task(run_fleet(h.url, INTERSECTION, stop, speedup=6.0))
            try:
                async with async_playwright() as pw:
                    browser = await pw.chromium.launch(executable_path=str(chromium), args=ARGS)
                    # Warm-up: the first page of a fresh browser profile pays one-off start-up costs (font
                    # cache, code caches) that are not the monitor's; the 2 s budget is measured on a second page.
                    warm = await browser.new_page()
                    await warm.goto(h.http_url + "/")
                    await warm.wait_for_selector(f'tr[data-whoami="{FLEET[0][0]}"]', timeout=20000)
                    await warm.close()
                    page = await browser.new_page(viewport={"width": 1400, "height": 900})
                    errors: list[str] = []
                    page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
                    page.on("pageerror", lambda e: errors.append(str(e)))
                    requests: list[str] = []
                    page.on("request", lambda r: requests.append(r.url))
                    await asyncio.sleep(0.3)  # the fleet is up and sending
                    t0 = time.monotonic()
                    await page.goto(h.http_url + "/")
                    for whoami, *_ in FLEET:
                        await page.wait_for_selector(f'tr[data-whoami="{whoami}"]', timeout=2000)
                    shown_after = time.monotonic() - t0
                    assert shown_after <= 2.0
                    await page.wait_for_function("document.getElementById('nodes').textContent === '3'", timeout=2000)
                    row = await page.inner_text('tr[data-whoami="FH16"]')
                    assert "truck" in row and "human" in row and "active" in row
                    await asyncio.sleep(2.5)  # let the chart and the rate fill in
                    rate = float(await page.inner_text("#rate"))
                    assert 18.0 <= rate <= 22.0
                    assert await page.inner_text("#link") == "up"
                    # the map is drawn: the canvas has coloured (vehicle / zone) pixels
                    coloured = await page.evaluate(
                        """() => { const c = document.getElementById('map'); const d = c.getContext('2d')
                              .getImageData(0, 0, c.width, c.height).data; let n = 0;
                              for (let i = 0; i < d.length; i += 4)
                                if (d[i+3] && (d[i] != d[i+1] || d[i+1] != d[i+2])) n++;
                              return n; }"""
                    )
                    assert coloured > 10000
                    ARTIFACT.parent.mkdir(exist_ok=True)
                    await page.screenshot(path=str(ARTIFACT))
                    await browser.close()
                assert not errors, errors
                assert all(u.startswith(h.http_url) or u.startswith(h.url) for u in requests), requests
            finally:
                stop.set()
                await fleet

    arun(main)
    assert ARTIFACT.stat().st_size > 10000
