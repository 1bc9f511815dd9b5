"""The service runtime: OpenDLV flags, environment overrides, health records, signals."""

from __future__ import annotations

import asyncio
import json
import logging
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from services.common.runtime import (
    ConfigError,
    add_od4_args,
    check_health,
    loop_factory,
    parse_args,
    service_parser,
)


def parser():
    p = service_parser("cic test", "test service")
    add_od4_args(p, freq=20.0)
    p.add_argument("--nmea-ip", default="x")
    p.add_argument("--flag", action="store_true")
    return p


def test_both_flag_forms_and_underscores() -> None:
    a = parse_args(parser(), ["--cid=111", "--id", "3", "--freq=50", "--nmea_ip=10.0.0.1", "--verbose"], environ={})
    assert (a.cid, a.id, a.freq, a.nmea_ip, a.verbose) == (111, 3, 50.0, "10.0.0.1", 1)
    b = parse_args(parser(), ["--cid", "112", "--verbose=2"], environ={})
    assert (b.cid, b.verbose, b.freq) == (112, 2, 20.0)


def test_environment_fills_flags_and_command_line_wins() -> None:
    env = {"CIC_CID": "120", "CIC_MCAST_IF": "127.0.0.1", "CIC_FREQ": "10", "CIC_FLAG": "true"}
    a = parse_args(parser(), [], environ=env)
    assert (a.cid, a.mcast_if, a.freq, a.flag) == (120, "127.0.0.1", 10.0, True)
    b = parse_args(parser(), ["--cid=5"], environ=env)
    assert b.cid == 5


@pytest.mark.parametrize(
    ("argv", "env"),
    [(["--cid=0"], {}), (["--cid=300"], {}), ([], {}), ([], {"CIC_CID": "abc"}), (["--cid=1", "--freq=-1"], {})],
)
def test_bad_configuration_is_a_clear_error(argv: list[str], env: dict[str, str], capsys) -> None:
    with pytest.raises(SystemExit) as e:
        parse_args(parser(), argv, environ=env)
    assert e.value.code == 2
    assert "error" in capsys.readouterr().err


SERVICE = textwrap.dedent("""
    import asyncio, sys
    from services.common.runtime import service_parser, add_od4_args, run_service
    async def run(args, stop, health):
        health.set(True, "looping")
        health.counters["ticks"] = 0
        while not stop.is_set():
            health.counters["ticks"] += 1
            await asyncio.sleep(0.05)
        print("clean stop", flush=True)
        return 0
    p = service_parser("cic dummy", "dummy")
    add_od4_args(p)
    sys.exit(run_service(p, run, sys.argv[1:]))
""")


def test_service_health_record_and_clean_sigterm(tmp_path: Path, cic: list[str]) -> None:
    script = tmp_path / "svc.py"
    script.write_text(SERVICE)
    health = tmp_path / "health.json"
    proc = subprocess.Popen(
        [sys.executable, str(script), "--cid=111", f"--health-file={health}"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        deadline = time.time() + 10
        while not health.exists() and time.time() < deadline:
            time.sleep(0.1)
        time.sleep(1.2)
        ok, why = check_health(health)
        assert ok, why
        r = subprocess.run([*cic, "health", "--file", str(health)], capture_output=True, text=True)
        assert r.returncode == 0 and "looping" in r.stdout
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=10)
    finally:
        proc.kill()
    assert proc.returncode == 0, err
    assert "clean stop" in out
    # once stopped, the record says so and the probe fails
    assert json.loads(health.read_text())["ok"] is False
    r = subprocess.run([*cic, "health", "--file", str(health)], capture_output=True, text=True)
    assert r.returncode == 1


def test_stale_or_missing_health_record_fails(tmp_path: Path) -> None:
    assert not check_health(tmp_path / "none.json")[0]
    p = tmp_path / "old.json"
    p.write_text(json.dumps({"service": "x", "ok": True, "ts": time.time() - 60}))
    ok, why = check_health(p, max_age=5)
    assert not ok and "old" in why


def test_cic_lists_commands_and_rejects_unknown(cic: list[str]) -> None:
    r = subprocess.run([*cic, "--help"], capture_output=True, text=True)
    assert r.returncode == 0 and "od4" in r.stdout and "hermes" in r.stdout
    r = subprocess.run([*cic, "nope"], capture_output=True, text=True)
    assert r.returncode == 2 and "unknown command" in r.stderr


LOOP_SERVICE = textwrap.dedent("""
    import asyncio, sys
    from services.common.runtime import service_parser, run_service
    async def run(args, stop, health):
        print("loop", type(asyncio.get_running_loop()).__module__, flush=True)
        return 0
    p = service_parser("cic dummy", "dummy", event_loop=sys.argv.pop(1))
    sys.exit(run_service(p, run, sys.argv[1:]))
""")


@pytest.mark.parametrize(
    ("default", "argv", "env", "module"),
    [
        ("asyncio", [], {}, "asyncio"),
        ("uvloop", [], {}, "uvloop"),
        ("uvloop", ["--event-loop", "asyncio"], {}, "asyncio"),
        ("uvloop", [], {"CIC_EVENT_LOOP": "asyncio"}, "asyncio"),
        ("asyncio", ["--event-loop=uvloop"], {}, "uvloop"),
    ],
)
def test_the_event_loop_is_the_services_default_or_the_flags(
    tmp_path: Path, default: str, argv: list[str], env: dict[str, str], module: str
) -> None:
    script = tmp_path / "svc.py"
    script.write_text(LOOP_SERVICE)
    r = subprocess.run(
        [sys.executable, str(script), default, *argv],
        capture_output=True,
        text=True,
        timeout=30,
        env={**os.environ, **env},
    )
    assert r.returncode == 0, r.stderr
    assert r.stdout.split()[1].split(".")[0] == module
    assert f"starting (event loop: {module})" in r.stderr


def test_an_installed_event_loop_policy_wins_over_a_uvloop_default() -> None:
    """The demo's clock warp installs a policy whose loop scales the selector's waits: uvloop would ignore it."""

    class Warp(asyncio.DefaultEventLoopPolicy):
        pass

    import uvloop

    assert loop_factory(None, "uvloop") is uvloop.new_event_loop
    asyncio.set_event_loop_policy(Warp())
    try:
        assert loop_factory(None, "uvloop") is None  # the policy's own loop
        assert loop_factory("uvloop", "asyncio") is uvloop.new_event_loop  # asked for by name: given
    finally:
        asyncio.set_event_loop_policy(None)


def test_uvloop_missing_is_a_config_error_when_asked_for_and_a_warning_when_default(
    monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    monkeypatch.setitem(sys.modules, "uvloop", None)  # what `import uvloop` sees where it is not installed
    with pytest.raises(ConfigError, match="uvloop package is not installed"):
        loop_factory("uvloop", "asyncio")
    with caplog.at_level(logging.WARNING):
        assert loop_factory(None, "uvloop") is None
    assert "uvloop is not installed" in caplog.text
