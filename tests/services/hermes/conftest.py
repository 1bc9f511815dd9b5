"""Fixtures for the Hermes tests: a self-signed certificate and an auth file made at test time."""

from __future__ import annotations

import subprocess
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
