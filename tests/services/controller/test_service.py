"""``cic controller`` as a process: flags, the scenario file, the health record, signals, bad configuration.

The controller runs as ``python -m tools.cli controller ...`` on loopback (CIDs 140-159); a
:class:`LanStandIn` on the same CID stands in for gnss_proxy, can_proxy and comm_5g (it publishes their
messages; the controller process is the real one).
"""

from __future__ import annotations

import asyncio
import json
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest

from odvd.session import OD4Session
from services.common.geometry import Intersection
from services.controller.safety import Mode
from services.controller.service import build_parser, resolve_config
from tests.services.controller.lan import INTERSECTION_FILE, REPO, SCENARIO_FILE, LanStandIn, paper_vehicles

CLI = [sys.executable, "-m", "tools.cli", "controller"]


def test_main_runs_publishes_and_fills_the_health_record(cid: int, run: Any, tmp_path: Path) -> None:
    health = tmp_path / "health.json"
    argv = CLI + [
        f"--cid={cid}",
        "--mcast-if",
        "127.0.0.1",
        "--id",
        "9",
        "--scenario",
        str(SCENARIO_FILE),
        "--whoami",
        "XC90",
        "--stale_ms=250",
        "--health-file",
        str(health),
    ]
    proc = subprocess.Popen(argv, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)

    async def body() -> dict[str, Any]:
        inter = Intersection.load(INTERSECTION_FILE)
        own, nbs = paper_vehicles()
        async with OD4Session(cid, mcast_if="127.0.0.1") as od4:
            lan = LanStandIn(od4, inter, own, nbs, moving=True).start()
            try:
                st = await lan.wait_state(lambda m: m.mode == Mode.COOPERATIVE and m.platoonRank == 1, timeout=15)
                assert st.env.sender_stamp == 9 and st.msg.platoonSize == 3
                doc: dict[str, Any] = {}
                deadline = time.monotonic() + 10.0
                while time.monotonic() < deadline:  # written every second; a starved machine may need more
                    await asyncio.sleep(0.2)
                    try:
                        doc = json.loads(health.read_text())
                    except (OSError, ValueError):
                        continue
                    if doc["ts"] > st.t and doc["counters"].get("mode") == "cooperative":
                        break
                reqs = lan.requests(st.t)
                assert reqs and all(r.env.sender_stamp == 9 for r in reqs)
                lan.link_status = 0
                await lan.wait_state(lambda m: m.mode == Mode.FALLBACK, since=time.time())
                return doc
            finally:
                await lan.stop()

    try:
        doc = run(body(), timeout=40)
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 0, err
    assert doc["service"] == "controller" and doc["ok"] is True
    c = doc["counters"]
    assert c["mode"] == "cooperative" and c["rank"] == 1 and c["platoon_size"] == 3
    assert c["order"] == "FH16,XC90,S90" and c["path"] == "west_east"
    for key in ("gnss_age_ms", "speed_age_ms", "link_status_age_ms", "max_member_age_ms"):
        assert 0.0 <= c[key] < 250.0, (key, c[key])
    assert c["steps"] > 10 and c["requests_sent"] > 10 and c["od4_sent"] > 10
    assert c["dropped_out_of_sequence"] == 0 and c["tick_errors"] == 0
    # INFO lines: lifecycle and every mode change
    # (the first fix may come before the first LinkStatus: idle -> fallback -> cooperative is legitimate)
    assert "XC90: mode idle -> " in err and "-> cooperative: " in err
    assert "mode cooperative -> fallback: link inactive" in err, [ln for ln in err.splitlines() if " mode " in ln]
    assert "stopped" in err


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (["--path", "nowhere"], "no such path"),
        (["--alpha", "1.5"], "alpha must be in (0, 1)"),
        (["--b-max", "-1"], "b_max"),
        (["--gnss-id", "3", "--can-id", "3"], "must differ"),
    ],
)
def test_bad_configuration_exits_2(cid: int, extra: list[str], message: str) -> None:
    argv = (
        CLI
        + [f"--cid={cid}", "--mcast-if=127.0.0.1", "--intersection", str(INTERSECTION_FILE), "--whoami", "XC90"]
        + extra
    )
    res = subprocess.run(argv, cwd=REPO, capture_output=True, text=True, timeout=30)
    assert res.returncode == 2, res.stderr
    assert message in res.stderr


def test_missing_intersection_and_whoami() -> None:
    from services.common.runtime import ConfigError, parse_args

    p = build_parser()
    with pytest.raises(ConfigError, match="--intersection"):
        resolve_config(parse_args(p, ["--cid=140", "--whoami=XC90"], environ={}))
    with pytest.raises(ConfigError, match="--whoami"):
        resolve_config(parse_args(p, ["--cid=140", "--intersection", str(INTERSECTION_FILE)], environ={}))


def test_flags_override_the_scenario_and_env_works() -> None:
    from services.common.runtime import parse_args

    p = build_parser()
    args = parse_args(p, ["--cid=140", f"--scenario={SCENARIO_FILE}", "--whoami=FH16"], environ={})
    cfg, inter = resolve_config(args)
    assert (cfg.path, cfg.length, cfg.automation, cfg.a_max, cfg.b_max) == (
        "south_north",
        7.8,
        "human",
        1.0,
        4.0,
    )
    assert cfg.law.alpha == 0.1 and cfg.law.j_max is None and cfg.r_cz == 300.0 and inter.name == "astazero"
    args = parse_args(
        p,
        [
            "--cid=140",
            f"--scenario={SCENARIO_FILE}",
            "--whoami=FH16",
            "--automation=autonomous",
            "--alpha=0.5",
            "--no-include-length",
            "--jerk-max=4",
            "--eps_p=0.5",
            "--topology",
            "chain",
            "--exponents=homogeneous",
        ],
        environ={"CIC_PREDICT": "true", "CIC_B_MAX": "5"},
    )
    cfg, _ = resolve_config(args)
    assert cfg.automation == "autonomous" and cfg.b_max == 5.0 and cfg.law.exponents == "homogeneous"
    law = cfg.law
    assert (law.alpha, law.include_length, law.j_max, law.eps_p, law.topology, law.predict) == (
        0.5,
        False,
        4.0,
        0.5,
        "chain",
        True,
    )
    args = parse_args(
        p, ["--cid=140", f"--intersection={INTERSECTION_FILE}", "--whoami=X"], environ={"CIC_INCLUDE_LENGTH": "false"}
    )
    cfg, _ = resolve_config(args)
    assert cfg.law.include_length is False and cfg.path is None and cfg.freq == 50.0
