"""Fixtures for the Hermes tests: a self-signed certificate and an auth file made at test time."""

from __future__ import annotations

import asyncio
import subprocess
from collections.abc import Iterator
from pathlib import Path

import pytest

TOKENS = {
    "vehicle-xc90": ("vehicle", "XC90"),
    "vehicle-s90": ("vehicle", "S90"),
    "monitor-1": ("monitor", ""),
    "operator-1": ("operator", ""),
}


@pytest.fixture
def auth_file(tmp_path: Path) -> str:
    lines = ["tokens:"]
    for token, (role, whoami) in TOKENS.items():
        entry = f'  - {{token: "{token}", role: {role}'
        if whoami:
            entry += f", whoami: {whoami}"
        lines.append(entry + "}")
    p = tmp_path / "auth.yaml"
    p.write_text("\n".join(lines) + "\n")
    return str(p)


@pytest.fixture(scope="session")
def tls_files(tmp_path_factory: pytest.TempPathFactory) -> tuple[str, str]:
    d = tmp_path_factory.mktemp("tls")
    cert, key = d / "cert.pem", d / "key.pem"
    subprocess.run(
        [
            "openssl",
            "req",
            "-x509",
            "-newkey",
            "rsa:2048",
            "-nodes",
            "-keyout",
            str(key),
            "-out",
            str(cert),
            "-days",
            "2",
            "-subj",
            "/CN=localhost",
            "-addext",
            "subjectAltName=IP:127.0.0.1,DNS:localhost",
        ],
        check=True,
        capture_output=True,
        timeout=60,
    )
    return str(cert), str(key)


@pytest.fixture(params=["asyncio", "uvloop"])
def both_event_loops(request: pytest.FixtureRequest) -> Iterator[str]:
    """Runs a test twice: on asyncio's own loop and on uvloop, which ``cic hermes --event-loop uvloop`` runs on.
    (The tests start their loops with asyncio.run, which takes the policy's loop.)"""
    if request.param == "uvloop":
        import uvloop

        asyncio.set_event_loop_policy(uvloop.EventLoopPolicy())
    try:
        yield request.param
    finally:
        asyncio.set_event_loop_policy(None)
