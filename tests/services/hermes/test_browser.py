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


def test_monitor_page_of_a_site_shows_all_sites_or_one(tmp_path: Path) -> None:
    """Three Hermes sites on a real nats-server, each vehicle of the paper's fleet at its own site; the page of
    e2 (not the owner) in headless Chromium: every site's vehicles by default, this site and the owner in
    the header, one site's vehicles only when it is selected (or named in ?site=), and the cut-off shown
    when e2 loses NATS."""
    from playwright.async_api import Page, async_playwright

    from services.hermes.server import HermesConfig, HermesServer
    from tests.support.nats import NatsServer, TcpProxy

    chromium = require_chromium()
    where = {"FH16": "e1", "XC90": "e2", "S90": "e3"}

    async def rows(page: Page) -> list[str]:
        got: list[str] = await page.eval_on_selector_all("#vehicles tbody tr", "rs => rs.map(r => r.dataset.whoami)")
        return got

    # polled from here: the page's Content-Security-Policy (script-src 'self') forbids wait_for_function's eval
    async def shows(page: Page, whoamis: list[str], timeout: float = 5.0) -> None:
        t0 = time.monotonic()
        while sorted(await rows(page)) != sorted(whoamis):
            assert time.monotonic() - t0 < timeout, f"rows {await rows(page)}, not {whoamis}"
            await asyncio.sleep(0.05)

    async def says(page: Page, selector: str, text: str, timeout: float = 5.0) -> None:
        t0 = time.monotonic()
        while (got := await page.inner_text(selector)) != text:
            assert time.monotonic() - t0 < timeout, f"{selector}: {got!r}, not {text!r}"
            await asyncio.sleep(0.05)

    async def main() -> None:
        with NatsServer(tmp_path / "nats") as nats:
            proxy = await TcpProxy(nats.port).start()  # e2 reaches NATS through it, to be cut off
            started: list[HermesServer] = []
            stop = asyncio.Event()
            fleet: asyncio.Task[None] | None = None
            try:
                for name in ("e1", "e2", "e3"):
                    server = proxy.url if name == "e2" else nats.url
                    cfg = HermesConfig(
                        host="127.0.0.1", port=0, nats=(server,), site=name, intersections=(INTERSECTION,)
                    )
                    started.append(HermesServer(cfg))
                    await started[-1].start()
                e1, e2, _e3 = started
                urls = {w: started[int(s[1]) - 1].url for w, s in where.items()}
                fleet = asyncio.create_task(run_fleet(urls, INTERSECTION, stop, speedup=6.0))
                async with async_playwright() as pw:
                    browser = await pw.chromium.launch(executable_path=str(chromium), args=ARGS)
                    page = await browser.new_page(viewport={"width": 1400, "height": 900})
                    errors: list[str] = []
                    page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
                    page.on("pageerror", lambda e: errors.append(str(e)))
                    await page.goto(e2.http_url + "/")
                    await shows(page, list(where))  # all sites
                    assert await page.is_visible("#site") and await page.inner_text("#here") == "e2"
                    await says(page, "#owner", "e1")
                    await says(page, "#nodes", "3")
                    options = await page.eval_on_selector_all("#site option", "os => os.map(o => o.value)")
                    assert options == ["", "e1", "e2", "e3"]
                    row = await page.inner_text('tr[data-whoami="S90"]')
                    assert "e3" in row and "active" in row
                    # one site: only its vehicle, its nodes
                    await page.select_option("#site", "e3")
                    await shows(page, ["S90"])
                    await says(page, "#nodes", "1")
                    await asyncio.sleep(0.6)  # a few redraws later, still only e3's
                    assert await rows(page) == ["S90"]
                    await page.select_option("#site", "")
                    await shows(page, list(where))
                    # named in the address: the owner's own vehicle only, on the owner's page
                    owner_page = await browser.new_page()
                    await owner_page.goto(e1.http_url + "/?site=e1")
                    await shows(owner_page, ["FH16"])
                    assert await owner_page.inner_text("#here") == "e1"
                    assert await owner_page.eval_on_selector("#site", "s => s.value") == "e1"
                    # e2 cut off from NATS: its page says so, and shows no vehicle active
                    assert await page.inner_text("#cutoff") == ""
                    await proxy.cut()
                    await says(page, "#cutoff", "cut off from NATS")
                    await says(page, "#nodes", "0")
                    assert await owner_page.inner_text("#cutoff") == ""
                    await page.screenshot(path=str(ARTIFACT.with_name("hermes-monitor-sites.png")))
                    await browser.close()
                assert not errors, errors
            finally:
                stop.set()
                if fleet is not None:
                    await fleet
                for h in reversed(started):
                    await h.close()
                await proxy.close()

    arun(main)


def test_monitor_page_of_a_single_hermes_has_no_site_controls() -> None:
    from playwright.async_api import async_playwright

    chromium = require_chromium()

    async def main() -> None:
        async with hermes(intersections=(INTERSECTION,)) as h:
            stop = asyncio.Event()
            fleet = asyncio.create_task(run_fleet(h.url, INTERSECTION, stop, speedup=6.0))
            try:
                async with async_playwright() as pw:
                    browser = await pw.chromium.launch(executable_path=str(chromium), args=ARGS)
                    page = await browser.new_page()
                    await page.goto(h.http_url + "/?site=e9")  # a site named to a single Hermes: nothing hidden
                    for whoami, *_ in FLEET:
                        await page.wait_for_selector(f'tr[data-whoami="{whoami}"]', timeout=5000)
                    assert not await page.is_visible("#site") and not await page.is_visible("#owner")
                    assert not await page.is_visible("#vehicles th.site-only")
                    await browser.close()
            finally:
                stop.set()
                await fleet

    arun(main)
