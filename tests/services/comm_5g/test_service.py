"""``cic comm-5g`` as a process: flags, config errors, health record, metrics, and its LAN output seen by
``cic od4 dump`` (all against the real Hermes on loopback)."""

from __future__ import annotations

import asyncio
import json
import logging
import os
import signal
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import pytest

from odvd import default_message_set
from services.comm_5g.config import Comm5GConfig, Comm5GError
from services.comm_5g.metrics import serve_metrics
from services.comm_5g.node import Comm5G
from services.comm_5g.service import build_parser, config_from_args
from services.common.runtime import ConfigError, parse_args

from .helpers import INTERSECTION, INTERSECTION_FILE, ROOT, Lan, comm_config, fleet, hermes, vehicles_url, wait_until

ms = default_message_set()
CIC = [sys.executable, "-m", "tools.cli"]
ENV = {k: v for k, v in os.environ.items() if not k.startswith("CIC_")}


def base_args(cid: int, url: str = "ws://127.0.0.1:9/v1/vehicles") -> list[str]:
    return [
        f"--cid={cid}",
        "--id=4",
        "--hermes",
        url,
        "--whoami",
        "XC90",
        "--vehicle-type",
        "car",
        "--automation",
        "autonomous",
        "--length",
        "4.6",
        "--intersection",
        str(INTERSECTION_FILE),
        "--mcast-if",
        "127.0.0.1",
    ]


def test_flags_make_the_config(cid) -> None:
    args = parse_args(
        build_parser(),
        base_args(cid)
        + [
            "--hermes",
            "wss://b:1/v1/vehicles",
            "--gnss_id=3",
            "--speed-id",
            "any",
            "--accel-id=5",
            "--path",
            "south_north",
            "--freq=10",
            "--input-max-age-ms",
            "300",
        ],
        environ={},
    )
    cfg = config_from_args(args)
    assert cfg.cid == cid and cfg.sender_stamp == 4 and cfg.freq == 10.0
    assert cfg.hermes_urls == ("ws://127.0.0.1:9/v1/vehicles", "wss://b:1/v1/vehicles")
    assert cfg.gnss_id == 3 and cfg.speed_id is None and cfg.accel_id == 5 and cfg.controller_id is None
    assert cfg.path_name == "south_north" and cfg.stale_input_ms == 300.0
    assert cfg.vehicle_type == "car" and cfg.automation == "autonomous"
    # the environment fills what the command line leaves out
    env_args = parse_args(build_parser(), base_args(cid), environ={"CIC_TOKEN": "t0k", "CIC_CONTROLLER_ID": "7"})
    cfg2 = config_from_args(env_args)
    assert cfg2.token == "t0k" and cfg2.controller_id == 7


@pytest.mark.parametrize(
    ("extra", "why"),
    [
        (["--path", "nowhere"], "no such path"),
        (["--intersection", "/nonexistent.yaml"], "cannot read"),
        (["--hermes", "http://x/v1/vehicles"], "ws:// or wss://"),
        (["--whoami", "two words"], "whoami"),
    ],
)
def test_bad_config_is_a_clear_error(cid, extra, why) -> None:
    args = parse_args(build_parser(), base_args(cid) + extra, environ={})
    with pytest.raises(ConfigError, match=why):
        config_from_args(args)


def test_bad_config_in_the_api() -> None:
    good = dict(
        cid=130,
        sender_stamp=0,
        hermes_urls=("ws://h/v1/vehicles",),
        whoami="A",
        vehicle_type="car",
        automation="human",
        length=4.0,
        intersection=INTERSECTION,
    )
    Comm5GConfig(**good).validate()  # type: ignore[arg-type]
    for bad in (
        {"hermes_urls": ()},
        {"vehicle_type": "tank"},
        {"vehicle_type": 9},
        {"automation": "robot"},
        {"length": -1.0},
        {"freq": 0.0},
        {"link_timeout_ms": 0.0},
        {"hermes_urls": ("ws://h/v1/vehicles", "ws://h/v1/vehicles")},
    ):
        with pytest.raises(Comm5GError):
            Comm5GConfig(**{**good, **bad}).validate()  # type: ignore[arg-type]


def test_exit_code_2_on_a_config_error(cid) -> None:
    r = subprocess.run(
        CIC + ["comm-5g"] + base_args(cid) + ["--path", "nowhere"],
        cwd=ROOT,
        env=ENV,
        capture_output=True,
        text=True,
        timeout=30,
    )
    assert r.returncode == 2 and "no such path" in r.stderr
    r = subprocess.run(CIC + ["comm-5g", "--cid=130"], cwd=ROOT, env=ENV, capture_output=True, text=True, timeout=30)
    assert r.returncode == 2 and "required" in r.stderr


def test_the_process_against_hermes_seen_by_od4_dump(run, cids, tmp_path: Path) -> None:
    """Two vehicles: one in-process, one the ``cic comm-5g`` process; ``cic od4 dump`` on the process' LAN
    sees the other vehicle's NeighbourState, the TrafficUpdate summary and the LinkStatus."""
    lan_cid, other_cid = cids(2)
    health = tmp_path / "health.json"

    async def main() -> None:
        async with hermes() as h:
            url = vehicles_url(h.url)
            proc = await asyncio.create_subprocess_exec(
                *CIC,
                "comm-5g",
                *base_args(lan_cid, url),
                "--health-file",
                str(health),
                "--speed-id=1",
                cwd=ROOT,
                env=ENV,
                stdout=subprocess.DEVNULL,
                stderr=subprocess.PIPE,
            )
            try:
                lan = await Lan(lan_cid, path="south_north", p0=-235.0).start()
                try:
                    async with fleet([("FH16", other_cid, "west_east", -220.0)], (url,)):
                        await wait_until(lambda: any(s.env.data_type == 7404 for s in lan.seen), 15)
                        dump = await asyncio.create_subprocess_exec(
                            *CIC,
                            "od4",
                            "dump",
                            f"--cid={lan_cid}",
                            "--mcast-if=127.0.0.1",
                            "--timeout=1.0",
                            cwd=ROOT,
                            env=ENV,
                            stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE,
                        )
                        out, err = await dump.communicate()
                        assert dump.returncode == 0, err
                        docs = [json.loads(line) for line in out.decode().splitlines() if line.strip()]
                        by_type: dict[str, list] = {}
                        for d in docs:
                            by_type.setdefault(d["type"], []).append(d)
                        neigh = by_type["cic.NeighbourState"]
                        assert len(neigh) >= 10
                        fh_node = h.hub.vehicles["FH16"].node_id
                        assert {d["senderStamp"] for d in neigh} == {fh_node}
                        m = neigh[-1]["message"]
                        assert m["status"]["whoami"] == "FH16" and m["nodeId"] == fh_node and m["active"]
                        assert m["connectedNodes"] == 2 and m["serverEpoch"] == h.server_epoch
                        assert m["status"]["pathPosition"] < 0 and m["status"]["speedLongitudinal"] == 10.0
                        tus = by_type["cic.TrafficUpdate"]
                        assert {d["senderStamp"] for d in tus} == {4}  # the --id
                        assert tus[-1]["message"]["connectedNodes"] == 2
                        ls = by_type["cic.LinkStatus"]
                        assert ls[-1]["message"]["status"] == 1 and ls[-1]["message"]["activeLinks"] == 1
                        # the process' own status reaches the other vehicle: Hermes has it
                        assert h.hub.vehicles["XC90"].msg.speedLongitudinal == 10.0
                        await wait_until(lambda: health.exists(), 3)
                        doc = json.loads(health.read_text())
                        assert doc["ok"] and doc["counters"]["updates_accepted"] > 0
                        assert doc["counters"]["state_rtt_p99_ms"] is not None
                finally:
                    await lan.close()
            finally:
                proc.send_signal(signal.SIGTERM)
                _, err = await asyncio.wait_for(proc.communicate(), 10)
            assert proc.returncode == 0, err.decode()[-2000:]

    run(main(), 60)


def test_metrics(run, cid) -> None:
    async def main() -> None:
        async with hermes() as h:
            comm = Comm5G(comm_config(cid, "XC90", (vehicles_url(h.url),)))
            async with comm:
                lan = await Lan(cid).start()
                try:
                    await wait_until(lambda: comm.rtt.count > 5, 5)
                    await asyncio.sleep(0.6)  # the next snapshot for other threads
                    server = serve_metrics(comm, "127.0.0.1", 0)
                    try:
                        url = f"http://127.0.0.1:{server.port}/metrics"
                        text = await asyncio.to_thread(lambda: urllib.request.urlopen(url, timeout=5).read().decode())
                    finally:
                        server.shutdown()
                finally:
                    await lan.close()
        assert 'comm5g_state_rtt_ms{stat="p99",whoami="XC90"}' in text
        assert 'comm5g_dropped_out_of_sequence_total{whoami="XC90"} 0.0' in text
        assert 'comm5g_active_links{whoami="XC90"} 1.0' in text
        assert "comm5g_reconnects_total" in text and "comm5g_dropped_malformed_total" in text
        # LinkStatus.status is a gauge (it goes back to 0), the drops of a hostile neighbour are counters
        assert 'comm5g_lan_active{whoami="XC90"} 1.0' in text and "comm5g_lan_active_total" not in text
        for name in ("dropped_unencodable_replay", "dropped_unreplayable_update", "dropped_relay_flood"):
            assert f'comm5g_{name}_total{{whoami="XC90"}} 0.0' in text, name

    run(main(), 30)


def test_no_status_until_a_position_and_close_says_inactive(run, cid) -> None:
    async def main() -> None:
        async with hermes() as h:
            lan = Lan(cid)
            lan.feeding = False
            await lan.start()
            try:
                comm = Comm5G(comm_config(cid, "XC90", (vehicles_url(h.url),)))
                async with comm:
                    await wait_until(lambda: comm.active_links() == 1, 5)
                    await asyncio.sleep(0.3)
                    assert comm.counters()["statuses_without_position"] > 0
                    assert h.hub.vehicles["XC90"].msg is None  # nothing claimed without a position
                    lan.feeding = True
                    await wait_until(lambda: h.hub.vehicles["XC90"].msg is not None, 2)
                    t_close = time.monotonic()
                await lan.wait_for(lambda s: s.env.data_type == 7405 and s.msg.status == 0, 1, since=t_close)
            finally:
                await lan.close()

    run(main(), 30)


def test_state_rtt_is_logged_periodically(run, cid, caplog) -> None:
    caplog.set_level(logging.INFO, logger="services.comm_5g")

    async def main() -> None:
        async with hermes() as h:
            lan = await Lan(cid).start()
            try:
                comm = Comm5G(comm_config(cid, "XC90", (vehicles_url(h.url),), rtt_log_period_s=0.5))
                async with comm:
                    await wait_until(lambda: any("state RTT over" in r.getMessage() for r in caplog.records), 5)
            finally:
                await lan.close()

    run(main(), 30)
    line = next(r.getMessage() for r in caplog.records if "state RTT over" in r.getMessage())
    assert "p50" in line and "p99" in line and "software share" in line
