"""The simulator's fault-injection control socket: one command per line, one JSON reply per line.

Listens on 127.0.0.1 only (``--control-port``; 0 = ephemeral, the port is in the health record as
``control_port``).  Try it with ``nc 127.0.0.1 PORT``.  Commands::

    status                                   -> {"ok": true, "t": .., "p": .., "v": .., "faults": {..}, ...}
    fault gnss-dropout on [silent|nofix]     GNSS dropout: no sentences at all, or quality-0 / status-V sentences
    fault gnss-dropout off
    fault can-silence on|off                 no CAN frames out (command frames are still read)
    fault stuck-actuator on|off              the plant's command freezes at its current value
    fault nmea-corrupt on [FRACTION]|off     damage a fraction (default 0.2) of the NMEA sentences
    driver override on|off                   the driver overrides automation (DriverOverride = 1)
    driver enable on|off                     the automation enable switch (off -> on re-arms actuation)

A reply is ``{"ok": true, ...}`` or ``{"ok": false, "error": "..."}``.  Lines over :data:`MAX_LINE` bytes and
unknown commands get an error reply; at most :data:`MAX_CLIENTS` clients at once.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
from dataclasses import dataclass
from typing import Any, Protocol

__all__ = ["MAX_CLIENTS", "MAX_LINE", "ControlCommand", "ControlError", "ControlServer", "parse_control"]

log = logging.getLogger(__name__)

MAX_LINE = 256
MAX_CLIENTS = 8
_FAULTS = ("gnss-dropout", "can-silence", "stuck-actuator", "nmea-corrupt")


class ControlError(ValueError):
    """A control command that does not parse."""


@dataclass(frozen=True)
class ControlCommand:
    verb: str  # "status" or "fault"
    fault: str = ""
    on: bool = False
    arg: str | None = None


def _onoff(word: str, line: str) -> bool:
    if word in ("on", "1", "true"):
        return True
    if word in ("off", "0", "false"):
        return False
    raise ControlError(f"{line!r}: expected on or off, got {word!r}")


def parse_control(line: str) -> ControlCommand:
    """Parse one command line (see the module doc)."""
    words = line.strip().lower().split()
    if not words:
        raise ControlError("empty command")
    if words == ["status"]:
        return ControlCommand("status")
    if words[0] == "fault" and len(words) >= 3:
        name = words[1]
        if name not in _FAULTS:
            raise ControlError(f"unknown fault {name!r} (known: {', '.join(_FAULTS)})")
        on = _onoff(words[2], line)
        arg = words[3] if len(words) > 3 else None
        if len(words) > 4 or (not on and arg is not None):
            raise ControlError(f"{line.strip()!r}: too many words")
        if arg is not None and name in ("can-silence", "stuck-actuator"):
            raise ControlError(f"{name} takes no argument")
        if arg is not None and name == "gnss-dropout" and arg not in ("silent", "nofix"):
            raise ControlError("gnss-dropout takes silent or nofix")
        if arg is not None and name == "nmea-corrupt":
            try:
                frac = float(arg)
            except ValueError:
                raise ControlError(f"nmea-corrupt takes a fraction, got {arg!r}") from None
            if not 0 < frac <= 1:
                raise ControlError("nmea-corrupt fraction must be in (0, 1]")
        return ControlCommand("fault", name, on, arg)
    if words[0] == "driver" and len(words) == 3 and words[1] in ("override", "enable"):
        on = _onoff(words[2], line)
        if words[1] == "override":
            return ControlCommand("fault", "override", on)
        return ControlCommand("fault", "enable-off", not on)
    raise ControlError(f"unknown command {line.strip()[:40]!r} (status, fault ..., driver ...)")


class _Target(Protocol):
    def apply_control(self, line: str) -> dict[str, Any]: ...


class ControlServer:
    """The TCP control socket; ``target.apply_control(line)`` runs each command."""

    def __init__(self, target: _Target, host: str = "127.0.0.1", port: int = 0) -> None:
        if host not in ("127.0.0.1", "localhost", "::1"):
            raise ValueError("the control socket listens on loopback only")
        self.target, self.host, self.port = target, host, port
        self._server: asyncio.Server | None = None
        self._clients = 0
        self.commands = 0
        self.errors = 0

    async def start(self) -> None:
        self._server = await asyncio.start_server(self._client, self.host, self.port, limit=MAX_LINE)
        self.port = self._server.sockets[0].getsockname()[1]
        log.info("fault-injection control socket on %s:%d", self.host, self.port)

    async def _client(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        if self._clients >= MAX_CLIENTS:
            writer.write(b'{"ok": false, "error": "too many control clients"}\n')
            writer.close()
            return
        self._clients += 1
        try:
            while True:
                try:
                    raw = await reader.readline()
                except (asyncio.LimitOverrunError, ValueError):
                    self.errors += 1
                    writer.write(json.dumps({"ok": False, "error": f"line over {MAX_LINE} bytes"}).encode() + b"\n")
                    break
                if not raw:
                    break
                try:
                    line = raw.decode("utf-8")
                except UnicodeDecodeError:
                    reply: dict[str, Any] = {"ok": False, "error": "not UTF-8"}
                else:
                    reply = self.target.apply_control(line)
                self.commands += 1
                if not reply.get("ok"):
                    self.errors += 1
                writer.write(json.dumps(reply).encode() + b"\n")
                await writer.drain()
        except (OSError, ConnectionError):
            pass
        finally:
            self._clients -= 1
            writer.close()
            with contextlib.suppress(OSError, ConnectionError):
                await writer.wait_closed()

    async def close(self) -> None:
        if self._server is not None:
            self._server.close()
            await self._server.wait_closed()
            self._server = None
