"""Test doubles of Hermes' transport: a transport that records what the hub sends, for tests without sockets."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

from services.hermes.hub import Client


@dataclass
class RecordingTransport:
    """A transport that records what the hub sends: for tests of the core without sockets."""

    sent: list[tuple[Client, bytes | str]] = field(default_factory=list)
    closed: list[tuple[Client, int, str]] = field(default_factory=list)

    def fanout(self, clients: Sequence[Client], message: bytes | str) -> None:
        for c in clients:
            self.sent.append((c, message))

    def close(self, client: Client, code: int, reason: str) -> None:
        self.closed.append((client, code, reason))
