"""One WebSocket link to Hermes (websockets' asyncio client): connect, subscribe, read, write, reconnect.

A thin adapter: every decision (what to send first, when the link is subscribed, what to do with each
message, when to give up on a silent link, how long to wait before the next attempt) is the core's
(:class:`~services.comm_5g.core.Comm5GCore`).  This class only moves bytes and sleeps.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import ssl
import time
from collections import deque
from collections.abc import Callable

from websockets.asyncio.client import ClientConnection, connect
from websockets.exceptions import ConnectionClosed, InvalidHandshake, InvalidURI
from websockets.protocol import State

from odvd.codec import TimeStamp
from services.comm_5g.core import Comm5GCore, LinkInfo, Output

__all__ = ["HermesLink"]

log = logging.getLogger(__name__)

#: how long to wait for Hermes' close after it refused the subscription
REJECT_CLOSE_WAIT_S = 1.0


class HermesLink:
    """Link ``index`` of the core, over a real WebSocket.  ``on_output`` carries out what the core returns."""

    def __init__(
        self,
        core: Comm5GCore,
        index: int,
        on_output: Callable[[Output], None],
        *,
        ssl_context: ssl.SSLContext | None = None,
    ) -> None:
        self.core = core
        self.index = index
        self.on_output = on_output
        self.ssl_context = ssl_context
        self.ws: ClientConnection | None = None
        self.queue: deque[bytes] = deque()
        self.wakeup = asyncio.Event()
        self.task: asyncio.Task[None] | None = None
        self._writer_idle = False  # the writer task is waiting for a status (nothing queued, socket writable)

    @property
    def info(self) -> LinkInfo:
        return self.core.links[self.index]

    # --- sending ----------------------------------------------------------------------------------
    def enqueue(self, frame: bytes) -> None:
        """Send a status now if the socket takes it, else queue it; while the socket is backed up the oldest
        queued one is dropped first (counted)."""
        if self._send_now(frame):
            return
        if len(self.queue) >= self.core.config.send_queue:
            self.queue.popleft()
            self.info.counters["dropped_send_backlog"] += 1
        self.queue.append(frame)
        self.wakeup.set()

    def _send_now(self, frame: bytes) -> bool:
        """Write one status straight to the socket, as ``ws.send()`` does for a binary frame, when nothing is
        queued before it and the socket is not backed up: the status leaves in the sender's own turn of the
        event loop, instead of after whatever else is ready (an update being replayed, LAN datagrams) when the
        writer task gets its turn.  False if it must go through the queue."""
        ws = self.ws
        if (
            ws is None
            or not self._writer_idle
            or self.queue
            or ws.paused
            or ws.send_in_progress is not None
            or ws.protocol.state is not State.OPEN
            or ws.transport.is_closing()
        ):
            return False
        try:
            ws.protocol.send_binary(frame)
            ws.send_data()
        except Exception as exc:  # the connection broke under us: the reader sees it closed and reconnects
            log.debug("link %s: direct send failed: %r", self.info.url, exc)
            self.abort()
            return True
        self.info.counters["statuses_sent"] += 1
        return True

    async def _writer(self, ws: ClientConnection) -> None:
        q = self.queue
        while True:
            while not q:
                self.wakeup.clear()
                self._writer_idle = True
                try:
                    await self.wakeup.wait()
                finally:
                    self._writer_idle = False
            frame = q.popleft()
            await ws.send(frame)
            self.info.counters["statuses_sent"] += 1

    # --- the connection loop ---------------------------------------------------------------------
    async def run(self) -> None:
        core, i = self.core, self.index
        while True:
            code: int | None = None
            error: str | None = None
            try:
                code = await self._session()
            except asyncio.CancelledError:
                raise
            except Exception as exc:  # every failure of one attempt: the core counts it; retry
                error = f"{type(exc).__name__}: {exc}"
                log.debug("link %s: %s", self.info.url, error, exc_info=True)
            finally:
                self.ws = None
                self.queue.clear()
            delay, out = core.link_down(i, time.monotonic(), TimeStamp.now(), close_code=code, error=error)
            self.on_output(out)
            await asyncio.sleep(delay)

    async def _session(self) -> int | None:
        """One connection: returns its close code (None if it never connected)."""
        core, info, cfg = self.core, self.info, self.core.config
        core.link_connecting(self.index, time.monotonic())
        try:
            async with asyncio.timeout(cfg.connect_timeout_s):
                ws = await connect(
                    info.url,
                    compression=None,
                    proxy=None,
                    open_timeout=None,  # the timeout around covers TCP, TLS and the handshake
                    ping_interval=None,  # the 20 Hz updates are the heartbeat (silence_timeout_s)
                    close_timeout=1.0,
                    max_size=cfg.max_message_size,
                    max_queue=64,
                    ssl=self.ssl_context if info.url.startswith("wss://") else None,
                    user_agent_header=f"cic-comm-5g ({cfg.whoami})",
                )
        except (OSError, TimeoutError, InvalidHandshake, InvalidURI) as exc:
            core.link_connect_failed(self.index, f"{type(exc).__name__}: {exc}")
            return None
        self.ws = ws
        writer: asyncio.Task[None] | None = None
        try:
            await ws.send(core.link_open(self.index, time.monotonic()))
            async for message in ws:
                out = core.on_message(self.index, message, time.monotonic(), TimeStamp.now())
                self.on_output(out)
                if out.close:  # refused: Hermes closes with its reason code right after the ack
                    with contextlib.suppress(TimeoutError, ConnectionClosed):
                        async with asyncio.timeout(REJECT_CLOSE_WAIT_S):
                            await ws.wait_closed()
                    break
                if writer is None and info.state == "subscribed":
                    writer = asyncio.create_task(self._writer(ws))
        except ConnectionClosed:
            pass
        finally:
            if writer is not None:
                writer.cancel()
                with contextlib.suppress(asyncio.CancelledError, ConnectionClosed):
                    await writer
            code = _close_code(ws)
            await self._drop(ws)
        return code

    async def _drop(self, ws: ClientConnection) -> None:
        """Close the connection (a short close handshake if it is still open), and always release it."""
        try:
            if ws.state.name in ("OPEN", "CLOSING"):
                with contextlib.suppress(Exception):
                    async with asyncio.timeout(0.5):
                        await ws.close()
        finally:
            with contextlib.suppress(Exception):
                ws.transport.abort()

    def abort(self) -> None:
        """Drop the connection now (a silent link): the reader sees it closed and the loop reconnects."""
        ws = self.ws
        if ws is not None:
            ws.transport.abort()


def _close_code(ws: ClientConnection) -> int:
    """The close code that ended a connection: Hermes' if it sent one, else ours, else 1006 (no close frame)."""
    p = ws.protocol
    if p.close_rcvd is not None:
        return int(p.close_rcvd.code)
    if p.close_sent is not None:
        return int(p.close_sent.code)
    return 1006
