"""``cic hermes`` as a process: flags, CIC_* environment, open-mode warning, health record, clean stop."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import pytest

pytestmark = pytest.mark.timeout(60)
ROOT = Path(__file__).resolve().parents[3]


def start(args: list[str], env: dict[str, str] | None = None) -> tuple[subprocess.Popen[str], str]:
    p = subprocess.Popen(
        [sys.executable, "-m", "tools.cli", "hermes", "--host", "127.0.0.1", "--port", "0", *args],
        cwd=ROOT,
        env={**os.environ, **(env or {})},
        stderr=subprocess.PIPE,
        text=True,
    )
    assert p.stderr is not None
    lines = []
    deadline = time.monotonic() + 20
    while time.monotonic() < deadline:
        line = p.stderr.readline()
        if not line:
            break
        lines.append(line)
        m = re.search(r"Hermes listening on (wss?://\S+)", line)
        if m:
            return p, "".join(lines) + "\n" + m.group(1)
    p.kill()
    raise AssertionError("Hermes did not start:\n" + "".join(lines))


def test_cli_starts_warns_when_open_serves_and_stops_on_sigterm(tmp_path: Path) -> None:
    health = tmp_path / "health.json"
    log_file = tmp_path / "events.jsonl"
    p, out = start(
        [
            "--log",
            str(log_file),
            "--intersection",
            "scenarios/astazero-intersection.yaml",
            "--health-file",
            str(health),
        ],
        env={"CIC_RATE": "10", "CIC_STALE_MS": "300"},
    )
    try:
        url = out.rsplit("\n", 1)[1]
        assert "runs OPEN" in out and "rate 10.0 Hz, stale 300 ms" in out
        port = int(url.rsplit(":", 1)[1])
        doc = json.loads(urllib.request.urlopen(f"http://127.0.0.1:{port}/healthz", timeout=5).read())
        assert doc["ok"]
        inter = json.loads(urllib.request.urlopen(f"http://127.0.0.1:{port}/v1/intersections", timeout=5).read())
        assert inter["intersections"][0]["name"] == "astazero"
        deadline = time.monotonic() + 5
        while not health.exists() and time.monotonic() < deadline:
            time.sleep(0.1)
        assert json.loads(health.read_text())["ok"]
    finally:
        p.send_signal(signal.SIGTERM)
        rc = p.wait(timeout=15)
    assert rc == 0
    kinds = [json.loads(line)["event"] for line in log_file.read_text().splitlines()]
    assert kinds[0] == "start" and kinds[-1] == "stop"


def test_cli_config_errors_exit_2(tmp_path: Path) -> None:
    bad = tmp_path / "auth.yaml"
    bad.write_text("tokens: [{token: x, role: nobody}]")
    for args in (["--auth", str(bad)], ["--tls-cert", str(bad)], ["--intersection", str(tmp_path / "none.yaml")]):
        r = subprocess.run(
            [sys.executable, "-m", "tools.cli", "hermes", "--port", "0", *args],
            cwd=ROOT,
            capture_output=True,
            text=True,
            timeout=30,
        )
        assert r.returncode == 2, (args, r.stderr)
        assert "configuration error" in r.stderr
    r = subprocess.run(
        [sys.executable, "-m", "tools.cli", "hermes", "--relay", "sometimes"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=30,
    )
    assert r.returncode == 2 and "invalid choice" in r.stderr
