"""Hermes' other endpoints on a real server: control, monitor JSON, metrics, health, page, TLS, event log."""

from __future__ import annotations

import asyncio
import http.client
import json
import ssl
from typing import Any

import pytest
from prometheus_client.parser import text_string_to_metric_families
from websockets.asyncio.client import connect

from services.hermes.server import HermesConfig, HermesServer

from .helpers import VehicleLink, monitor_messages
from .test_protocol import arun, closed_code, hermes

pytestmark = pytest.mark.timeout(60)
INTERSECTION = "scenarios/astazero-intersection.yaml"


Reply = tuple[int, dict[str, str], bytes]


async def request(
    h: HermesServer,
    method: str,
    path: str,
    body: Any = None,
    *,
    token: str | None = None,
    raw: bytes | None = None,
    ctx: ssl.SSLContext | None = None,
) -> Reply:
    """One HTTP request from a real client (http.client, in a thread so the server's loop keeps running)."""

    def go() -> Reply:
        if ctx is not None:
            conn: http.client.HTTPConnection = http.client.HTTPSConnection("127.0.0.1", h.port, timeout=5, context=ctx)
        else:
            conn = http.client.HTTPConnection("127.0.0.1", h.port, timeout=5)
        headers = {"Authorization": f"Bearer {token}"} if token else {}
        data = raw if raw is not None else (json.dumps(body).encode() if body is not None else None)
        if data is not None:
            headers["Content-Type"] = "application/json"
        conn.request(method, path, body=data, headers=headers)
        r = conn.getresponse()
        out = (r.status, {k.lower(): v for k, v in r.getheaders()}, r.read())
        conn.close()
        return out

    return await asyncio.to_thread(go)


def test_control_round_trip_into_the_next_update() -> None:
    async def main() -> None:
        async with hermes(rate=50) as h:
            async with (
                VehicleLink(h.url, "XC90", intersection="astazero") as v,
                VehicleLink(h.url, "S90", intersection="other") as other,
            ):
                body = {"intersection": "astazero", "priorityVehicle": "S90", "forcedOrder": ["FH16", "XC90", "S90"]}
                status, _, data = await request(h, "POST", "/v1/control", body)
                assert status == 200
                assert json.loads(data) == body
                upd = await v.update_after()
                assert upd.tu.priorityVehicle == "S90" and upd.tu.forcedOrder == "FH16,XC90,S90"
                assert (await other.update_after()).tu.priorityVehicle == ""  # per intersection
                status, _, data = await request(
                    h, "POST", "/v1/control", {"intersection": "astazero", "forcedOrder": []}
                )
                assert status == 200 and json.loads(data)["priorityVehicle"] == "S90"  # a field left out stays
                upd = await v.update_after()
                assert upd.tu.priorityVehicle == "S90" and upd.tu.forcedOrder == ""
                status, _, data = await request(h, "GET", "/v1/control")
                assert json.loads(data)["controls"] == [
                    {"intersection": "astazero", "priorityVehicle": "S90", "forcedOrder": []}
                ]
                mon = await monitor_messages(h.url, 1, path="/v1/monitor?intersection=astazero")
                assert mon[0]["control"] == {"priorityVehicle": "S90", "forcedOrder": []}
                assert h.counters["controls_set"] == 2

    arun(main)


def test_control_rejects_bad_requests() -> None:
    async def main() -> None:
        async with hermes() as h:
            assert (await request(h, "POST", "/v1/control", raw=b"{not json"))[0] == 400
            assert (await request(h, "POST", "/v1/control", raw=b"\xff\xfe"))[0] == 400
            for bad in (
                [],
                {"forcedOrder": "x"},
                {"forcedOrder": [1]},
                {"priorityVehicle": 5},
                {"forcedOrder": ["a", "a"]},
                {"colour": "red"},
                {"intersection": "a b"},
            ):
                status, _, data = await request(h, "POST", "/v1/control", bad)
                assert status == 400, bad
                assert "error" in json.loads(data)
            assert (await request(h, "POST", "/nowhere", {}))[0] == 404
            assert (await request(h, "PUT", "/v1/control", {}))[0] == 405
            assert (await request(h, "POST", "/v1/control", raw=b"x" * 70000))[0] == 413
            assert h.counters["controls_set"] == 0
            assert (await request(h, "GET", "/healthz"))[0] == 200  # still serving

    arun(main)


def test_monitor_json_has_the_contract_fields() -> None:
    async def main() -> None:
        async with hermes(rate=50, intersections=(INTERSECTION,)) as h:
            async with (
                VehicleLink(h.url, "XC90", intersection="astazero", vehicle_type=1, automation=1) as v,
                VehicleLink(h.url, "FH16", intersection="road") as w,
            ):
                await v.send_status(
                    latitude=57.7825,
                    longitude=12.7795,
                    speedLongitudinal=9.5,
                    proximity=60.0,
                    pathPosition=-60.0,
                    length=4.6,
                    latency=17.0,
                    controlMode=1,
                    vehicleType=1,
                    automation=1,
                    heading=1.57,
                )
                await w.send_status()
                await asyncio.sleep(0.05)
                docs = await monitor_messages(h.url, 1, path="/v1/monitor?intersection=astazero")
                doc = docs[0]
                assert set(doc) >= {
                    "connectedNodes",
                    "globalSequence",
                    "globalTimestamp",
                    "serverEpoch",
                    "intersection",
                    "control",
                    "vehicles",
                }
                assert doc["serverEpoch"] == h.server_epoch and doc["intersection"] == "astazero"
                assert doc["connectedNodes"] == 1
                (veh,) = doc["vehicles"]
                expect = {
                    "nodeId": v.ack.nodeId,
                    "whoami": "XC90",
                    "vehicleType": 1,
                    "automation": 1,
                    "latitude": 57.7825,
                    "longitude": 12.7795,
                    "speed": 9.5,
                    "proximity": 60.0,
                    "pathPosition": -60.0,
                    "length": 4.6,
                    "active": True,
                    "latency": 17.0,
                    "localSequence": 0,
                    "controlMode": 1,
                }
                assert {k: veh[k] for k in expect} == expect
                assert abs(veh["heading"] - 1.57) < 1e-3
                alldocs = await monitor_messages(h.url, 15)  # default: every group, one object per group per tick
                assert {d["intersection"] for d in alldocs} == {"astazero", "road", "default"}
                seqs = [d["globalSequence"] for d in alldocs]
                assert seqs == sorted(seqs)

    arun(main)


def test_monitor_is_read_only() -> None:
    async def main() -> None:
        async with hermes(rate=50) as h:
            async with connect(h.url + "/v1/monitor") as mon:
                await mon.send("hello")
                await mon.send(b"\x0d\xa4\x00\x00\x00")
                json.loads(await mon.recv())
            assert h.counters["dropped_monitor_input"] == 2
            assert h.counters["statuses_accepted"] == 0

    arun(main)


def test_monitor_and_operator_tokens(auth_file: str) -> None:
    async def main() -> None:
        async with hermes(auth_file=auth_file, rate=50) as h:
            for q in ("", "?token=wrong", "?token=vehicle-xc90"):
                async with connect(h.url + "/v1/monitor" + q) as ws:
                    assert await closed_code(ws) == 4401
            assert len(await monitor_messages(h.url, 1, path="/v1/monitor?token=monitor-1")) == 1
            hdr = {"additional_headers": {"Authorization": "Bearer operator-1"}}
            assert len(await monitor_messages(h.url, 1, **hdr)) == 1
            body = {"priorityVehicle": "XC90"}
            assert (await request(h, "POST", "/v1/control", body))[0] == 401
            assert (await request(h, "POST", "/v1/control", body, token="monitor-1"))[0] == 401
            status, _, data = await request(h, "POST", "/v1/control", body, token="operator-1")
            assert status == 200 and json.loads(data)["intersection"] == "default"
            assert (await request(h, "POST", "/v1/control?token=operator-1", body))[0] == 200
            assert (await request(h, "GET", "/metrics"))[0] == 401
            assert (await request(h, "GET", "/metrics", token="monitor-1"))[0] == 200
            assert (await request(h, "GET", "/v1/intersections"))[0] == 401
            assert (await request(h, "GET", "/healthz"))[0] == 200  # health and the page stay open
            assert (await request(h, "GET", "/"))[0] == 200

    arun(main)


def test_metrics_report_connections_updates_drops_and_queue_depth() -> None:
    async def main() -> None:
        async with hermes(rate=50) as h:
            async with VehicleLink(h.url, "XC90") as v:
                assert v.ws is not None
                await v.send_status()
                await v.send_status()
                await v.ws.send(b"garbage")
                await asyncio.sleep(0.15)
                status, headers, data = await request(h, "GET", "/metrics")
                assert status == 200 and headers["content-type"].startswith("text/plain")
        fams = {f.name: f for f in text_string_to_metric_families(data.decode())}
        samples = {(s.name, tuple(sorted(s.labels.items()))): s.value for f in fams.values() for s in f.samples}
        assert samples[("hermes_connections_open", (("kind", "vehicle"),))] == 1
        assert samples[("hermes_updates_sent_total", (("kind", "traffic_update"),))] >= 3
        assert samples[("hermes_dropped_total", (("reason", "malformed"),))] == 1
        assert samples[("hermes_dropped_total", (("reason", "spoofed"),))] == 0
        assert samples[("hermes_statuses_accepted_total", ())] == 2
        assert ("hermes_client_queue_depth", (("client", "XC90"), ("kind", "vehicle"))) in samples

    arun(main)


def test_health_page_assets_and_intersections() -> None:
    async def main() -> None:
        async with hermes(intersections=(INTERSECTION,)) as h:
            await asyncio.sleep(0.1)
            status, _, data = await request(h, "GET", "/healthz")
            doc = json.loads(data)
            assert status == 200 and doc["ok"] and doc["serverEpoch"] == h.server_epoch
            status, headers, page = await request(h, "GET", "/")
            assert status == 200 and headers["content-type"].startswith("text/html")
            assert b"Hermes Traffic Monitor" in page and b"//cdn" not in page and b"https://" not in page
            assert "default-src 'self'" in headers["content-security-policy"]
            for asset in (b"/static/monitor.js", b"/static/monitor.css"):
                assert asset in page
                status, _, body = await request(h, "GET", asset.decode())
                assert status == 200 and b"http://" not in body and b"https://" not in body
            assert (await request(h, "GET", "/static/../server.py"))[0] == 404
            assert (await request(h, "GET", "/nothing"))[0] == 404
            status, _, data = await request(h, "GET", "/v1/intersections")
            (inter,) = json.loads(data)["intersections"]
            assert inter["name"] == "astazero" and inter["cooperationZoneRadius"] == 300.0
            assert inter["centre"] == {"lat": 57.783, "lon": 12.78, "alt": 0.0}
            xs = [e for e, _ in inter["conflictArea"]]
            assert max(xs) == pytest.approx(15.33 / 2, abs=1e-3)
            assert set(inter["paths"]) == {"south_north", "west_east", "north_south"}

    arun(main)


def test_tls_serves_wss_and_https(tls_files: tuple[str, str]) -> None:
    cert, key = tls_files

    async def main() -> None:
        ctx = ssl.create_default_context(cafile=cert)
        async with hermes(tls_cert=cert, tls_key=key, rate=50) as h:
            assert h.url.startswith("wss://")
            v = VehicleLink(h.url, "XC90")
            assert (await v.open(ssl=ctx)).accepted
            await v.send_status()
            assert (await v.update_after()).tu.connectedNodes == 1
            await v.close()
            docs = await monitor_messages(h.url, 1, ssl=ctx)
            assert docs[0]["serverEpoch"] == h.server_epoch
            status, _, _ = await request(h, "GET", "/healthz", ctx=ctx)
            assert status == 200
            status, _, data = await request(h, "POST", "/v1/control", {"priorityVehicle": "XC90"}, ctx=ctx)
            assert status == 200 and json.loads(data)["priorityVehicle"] == "XC90"
            with pytest.raises(ssl.SSLCertVerificationError):  # a client that does not trust the cert
                await request(h, "GET", "/healthz", ctx=ssl.create_default_context())
            with pytest.raises(ssl.SSLCertVerificationError):
                await connect(h.url + "/v1/vehicles", ssl=ssl.create_default_context())

    arun(main)


def test_tls_config_errors(tmp_path: Any) -> None:
    from services.common.runtime import ConfigError

    with pytest.raises(ConfigError):
        HermesServer(HermesConfig(tls_cert="only-cert.pem"))
    bad = tmp_path / "bad.pem"
    bad.write_text("not a certificate")
    with pytest.raises(ConfigError):
        HermesServer(HermesConfig(tls_cert=str(bad), tls_key=str(bad)))


def test_event_log_records_lifecycle(tmp_path: Any) -> None:
    log_file = tmp_path / "hermes.jsonl"

    async def main() -> None:
        async with hermes(log_file=str(log_file)) as h:
            async with VehicleLink(h.url, "XC90"):
                pass
            dup_a = VehicleLink(h.url, "S90")
            await dup_a.open()
            dup_b = VehicleLink(h.url, "S90")
            await dup_b.open(expect_accept=False)
            await closed_code(dup_b.ws)
            await dup_a.close()
            await request(h, "POST", "/v1/control", {"priorityVehicle": "S90"})
            await asyncio.sleep(0.05)

    arun(main)
    events = [json.loads(line) for line in log_file.read_text().splitlines()]
    kinds = [e["event"] for e in events]
    assert kinds[0] == "start" and kinds[-1] == "stop"
    assert kinds.count("subscribe") == 2 and kinds.count("disconnect") == 2
    assert any(e["event"] == "reject" and e["code"] == 4409 for e in events)
    assert any(e["event"] == "control" and e["priorityVehicle"] == "S90" for e in events)
    assert all("ts" in e for e in events)


def test_metrics_tick_histogram_counts_every_tick() -> None:
    async def main() -> None:
        async with hermes(rate=50) as h:
            async with VehicleLink(h.url, "XC90") as v:
                await v.send_status()
                await v.update_after()
                _, _, data = await request(h, "GET", "/metrics")
                ticks = h.counters["ticks"]
        fams = {f.name: f for f in text_string_to_metric_families(data.decode())}
        counts = [s for s in fams["hermes_tick_seconds"].samples if s.name == "hermes_tick_seconds_count"]
        assert counts and abs(counts[0].value - ticks) <= 1

    arun(main)
