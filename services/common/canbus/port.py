"""One python-can bus for an asyncio service (:class:`CanPort`), and its configuration.

:class:`CanPort` owns one ``can.Bus`` (any python-can interface: ``socketcan``, ``udp_multicast``,
``virtual``, ``pcan``, ...; imported lazily by python-can).  A reader thread receives frames (python-can's
receive blocks) and hands them to the asyncio loop; error frames and receive errors are counted; a bus that
goes off (bus-off error frame) or away (closed device, ENODEV/ENETDOWN) is reopened with exponential
backoff.  A bus with a file descriptor (``socketcan``, ``udp_multicast``, ``udp_loopback``) is read on the
event loop itself (``add_reader``) and the thread only opens and reopens it: a frame then costs one wake-up
of the service, not a thread's and the loop's.  Sending happens on the caller's thread with a short
timeout.  What the frames mean is the mapping's business (:mod:`services.common.canbus.mapping`).
"""

from __future__ import annotations

import asyncio
import contextlib
import errno
import logging
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    import can
from services.common.backoff import Backoff
from services.common.counters import Counters
from services.common.logs import LogOnce

__all__ = ["CAN_ERR_BUSOFF", "CanBusConfig", "CanConfigError", "CanCounters", "CanPort", "parse_can_options"]

log = logging.getLogger(__name__)

# linux/can/error.h: error class bits in the identifier of an error frame
CAN_ERR_TX_TIMEOUT = 0x001
CAN_ERR_CRTL = 0x004
CAN_ERR_BUSOFF = 0x040
CAN_ERR_RESTARTED = 0x100


class CanConfigError(ValueError):
    """The CAN bus configuration cannot work (unknown interface, missing back-end package)."""


def _parse_value(text: str) -> Any:
    low = text.lower()
    if low in ("true", "yes", "on"):
        return True
    if low in ("false", "no", "off"):
        return False
    for conv in (int, float):
        try:
            return conv(text)
        except ValueError:
            pass
    return text


def parse_can_options(items: list[str] | None) -> dict[str, Any]:
    """``["port=43114", "fd=false"]`` -> ``{"port": 43114, "fd": False}`` (python-can bus keyword arguments)."""
    out: dict[str, Any] = {}
    for item in items or []:
        k, sep, v = item.partition("=")
        if not sep or not k.strip():
            raise CanConfigError(f"CAN option {item!r}: expected KEY=VALUE")
        out[k.strip().replace("-", "_")] = _parse_value(v.strip())
    return out


@dataclass(frozen=True)
class CanBusConfig:
    """A python-can bus: ``interface`` (socketcan, udp_multicast, virtual, pcan, ...), ``channel``, ``bitrate``,
    and any other keyword arguments of that interface in ``options``."""

    interface: str = "virtual"
    channel: str = "cic"
    bitrate: int | None = None
    options: Mapping[str, Any] = field(default_factory=dict)

    def describe(self) -> str:
        return f"{self.interface}:{self.channel}"

    @classmethod
    def parse(cls, spec: CanBusConfig | str) -> CanBusConfig:
        """``"virtual:cic"``, ``"socketcan:vcan0"``, ``"udp_multicast:239.74.163.2"`` (or a config, unchanged)."""
        if isinstance(spec, CanBusConfig):
            return spec
        interface, sep, channel = spec.partition(":")
        if not sep or not interface or not channel:
            raise CanConfigError(f"CAN bus {spec!r}: expected INTERFACE:CHANNEL, e.g. socketcan:can0")
        return cls(interface=interface, channel=channel)

    def kwargs(self) -> dict[str, Any]:
        kw: dict[str, Any] = {"interface": self.interface, "channel": self.channel}
        if self.bitrate:
            kw["bitrate"] = self.bitrate
        if self.interface == "udp_multicast":
            kw.setdefault("fd", False)  # classic CAN unless asked otherwise
        kw.update(self.options)
        return kw


@dataclass
class CanCounters(Counters):
    PREFIX = "can_"

    rx_frames: int = 0
    tx_frames: int = 0
    error_frames: int = 0
    bus_off: int = 0
    receive_errors: int = 0
    send_errors: int = 0
    opens: int = 0
    open_failures: int = 0
    reopens: int = 0
    dropped_closed: int = 0  # sends while the bus was down
    dropped_overload: int = 0  # received frames dropped because the event loop fell behind by MAX_PENDING
    callback_errors: int = 0  # frame callbacks that raised


_DEVICE_GONE = {
    errno.ENODEV,
    errno.ENETDOWN,
    errno.EBADF,
    errno.ENXIO,
    errno.EPIPE,
    errno.EIO,
    errno.ENOTCONN,
    errno.ENETUNREACH,
}
MAX_CONSECUTIVE_ERRORS = 20
MAX_PENDING = 10_000  # received frames handed to the event loop and not yet processed
MAX_READ_BATCH = 256  # frames read at one readiness of a bus on the event loop before others get a turn
SHUTDOWN_CHECK_S = 1.0  # how often the thread looks whether a bus read on the event loop was shut down


def _fileno(bus: Any) -> int | None:
    """The bus's file descriptor if the event loop can wait on it, else None (``virtual``, most vendors')."""
    try:
        fd = bus.fileno()
    except Exception:  # NotImplementedError for buses without one
        return None
    return fd if isinstance(fd, int) and fd >= 0 else None


def _device_gone(exc: BaseException, bus: Any) -> bool:
    if getattr(bus, "_is_shutdown", False) or getattr(bus, "_open", True) is False:
        return True
    e: BaseException | None = exc
    while e is not None:
        code = getattr(e, "errno", None) or getattr(e, "error_code", None)
        if code in _DEVICE_GONE:
            return True
        e = e.__cause__ or e.__context__
    return False


class CanPort:
    """One python-can bus for an asyncio service; see the module doc.

    ``on_frame(msg)`` runs on the event loop for every data frame; ``on_error_frame(msg)`` for error frames.
    The bus is always read (frames nobody wants are dropped), so no back-end queue grows without bound.
    """

    def __init__(
        self,
        config: CanBusConfig,
        *,
        on_frame: Callable[[can.Message], None] | None = None,
        on_error_frame: Callable[[can.Message], None] | None = None,
        name: str = "can",
        backoff_min: float = 0.1,
        backoff_max: float = 5.0,
        recv_timeout: float = 0.05,
        send_timeout: float = 0.005,
    ) -> None:
        self.config = config
        self.on_frame = on_frame
        self.on_error_frame = on_error_frame
        self.name = name
        self._backoff = Backoff(backoff_min, backoff_max, jitter=0.0)
        self.recv_timeout = recv_timeout
        self.send_timeout = send_timeout
        self.counters = CanCounters()
        self._bus: Any = None
        self._lock = threading.Lock()
        self._halt = threading.Event()
        self._thread: threading.Thread | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._opened = asyncio.Event()
        self._config_error: BaseException | None = None
        self._warn = LogOnce(log)
        self._pending = 0
        self._pending_lock = threading.Lock()
        self.last_rx = 0.0
        self._wake = threading.Event()  # for the thread while the loop reads: halted, or the bus was lost
        self._reader_fd: int | None = None  # the fd the event loop reads, if any
        self._consecutive = 0  # receive errors in a row, on the event loop

    # -- lifecycle ---------------------------------------------------------------------------------------
    async def start(self, *, wait_open: float = 2.0) -> CanPort:
        """Start the bus thread; wait up to ``wait_open`` s for the first open (it keeps retrying after that).

        Raises :class:`CanConfigError` if the interface does not exist or its package is missing.
        """
        self._loop = asyncio.get_running_loop()
        self._halt.clear()
        self._thread = threading.Thread(target=self._main, name=f"{self.name} {self.config.describe()}", daemon=True)
        self._thread.start()
        deadline = time.monotonic() + wait_open
        while time.monotonic() < deadline and not self.is_open and self._config_error is None:
            await asyncio.sleep(0.01)
        if self._config_error is not None:
            await self.close()
            raise CanConfigError(str(self._config_error)) from self._config_error
        return self

    async def close(self) -> None:
        self._halt.set()
        self._wake.set()
        self._detach()
        t = self._thread
        if t is not None:
            await asyncio.to_thread(t.join, 3.0)
            self._thread = None
        self._close_bus()

    @property
    def is_open(self) -> bool:
        return self._bus is not None

    async def wait_open(self, timeout: float = 5.0) -> bool:
        deadline = time.monotonic() + timeout
        while not self.is_open:
            if time.monotonic() > deadline:
                return False
            await asyncio.sleep(0.01)
        return True

    def _open(self) -> Any:
        import can

        try:
            bus = can.Bus(**self.config.kwargs())
        except can.CanInterfaceNotImplementedError as exc:
            raise CanConfigError(f"CAN interface {self.config.interface!r}: {exc}") from exc
        except (ImportError, TypeError) as exc:
            raise CanConfigError(f"CAN interface {self.config.interface!r}: {exc}") from exc
        return bus

    def _close_bus(self) -> None:
        with self._lock:
            bus, self._bus = self._bus, None
        if bus is not None:
            with contextlib.suppress(Exception):
                bus.shutdown()

    def _main(self) -> None:
        first = True
        consecutive = 0
        while not self._halt.is_set():
            if self._bus is None:
                try:
                    bus = self._open()
                except CanConfigError as exc:
                    self._config_error = exc
                    log.error("%s: %s", self.name, exc)
                    return
                except Exception as exc:  # CanInitializationError, OSError (no such device), ...
                    self.counters.open_failures += 1
                    what = "%s: cannot open CAN bus %s: %s (retrying with backoff)"
                    self._warn("open", logging.WARNING, what, self.name, self.config.describe(), exc)
                    self._halt.wait(self._backoff.next())
                    continue
                with self._lock:
                    self._bus = bus
                self.counters.opens += 1
                if not first:
                    self.counters.reopens += 1
                    log.info("%s: CAN bus %s reopened", self.name, self.config.describe())
                else:
                    log.info("%s: CAN bus %s open", self.name, self.config.describe())
                first = False
                consecutive = 0
            bus = self._bus
            fd = _fileno(bus) if self._loop is not None else None
            if fd is not None:
                self._read_on_loop(bus, fd)
                continue
            try:
                msg = bus.recv(self.recv_timeout)
            except Exception as exc:
                self.counters.receive_errors += 1
                consecutive += 1
                gone = _device_gone(exc, bus)
                if gone or consecutive >= MAX_CONSECUTIVE_ERRORS:
                    self._warn(
                        "gone",
                        logging.WARNING,
                        "%s: CAN bus %s failed: %s (reopening with backoff)",
                        self.name,
                        self.config.describe(),
                        exc,
                    )
                    self._close_bus()
                    self._halt.wait(self._backoff.next())
                else:
                    what = "%s: CAN receive error on %s: %s"
                    self._warn("rx", logging.WARNING, what, self.name, self.config.describe(), exc)
                continue
            if msg is None:
                continue
            consecutive = 0
            if not self._received(msg, self._post):
                self._close_bus()
                self._halt.wait(self._backoff.next())

    def _received(self, msg: Any, deliver: Callable[[Callable[[Any], None] | None, Any], None]) -> bool:
        """Count one received frame and hand it to its callback with ``deliver`` (from the thread or on the
        event loop); False when it says the bus is off (the caller reopens it)."""
        self._backoff.reset()
        if msg.is_error_frame:
            self.counters.error_frames += 1
            deliver(self.on_error_frame, msg)
            if msg.arbitration_id & CAN_ERR_BUSOFF:
                self.counters.bus_off += 1
                what = "%s: CAN bus %s is bus-off (reopening with backoff)"
                self._warn("busoff", logging.WARNING, what, self.name, self.config.describe())
                return False
            return True
        self.counters.rx_frames += 1
        self.last_rx = time.time()
        deliver(self.on_frame, msg)
        return True

    # -- reading on the event loop (buses with a file descriptor) -----------------------------------------
    def _read_on_loop(self, bus: Any, fd: int) -> None:
        """In the thread: let the event loop read ``bus`` and sleep until it is lost or the port closes."""
        assert self._loop is not None
        self._wake.clear()
        try:
            self._loop.call_soon_threadsafe(self._attach, bus, fd)
        except RuntimeError:  # the loop is closed: the port is being torn down
            self._halt.set()
            return
        while not self._halt.is_set() and not self._wake.wait(SHUTDOWN_CHECK_S):
            if getattr(bus, "_is_shutdown", False):  # closed behind our back: its fd no longer wakes the loop
                self.counters.receive_errors += 1
                what = "%s: CAN bus %s was shut down (reopening with backoff)"
                self._warn("gone", logging.WARNING, what, self.name, self.config.describe())
                break
        with contextlib.suppress(RuntimeError):
            self._loop.call_soon_threadsafe(self._detach)
        if self._halt.is_set():
            return
        self._close_bus()
        self._halt.wait(self._backoff.next())

    def _attach(self, bus: Any, fd: int) -> None:
        if self._halt.is_set() or self._bus is not bus or self._loop is None:
            return
        self._detach()
        self._consecutive = 0
        self._loop.add_reader(fd, self._readable, bus)
        self._reader_fd = fd

    def _detach(self) -> None:
        fd, self._reader_fd = self._reader_fd, None
        if fd is not None and self._loop is not None and not self._loop.is_closed():
            with contextlib.suppress(Exception):  # an fd closed meanwhile
                self._loop.remove_reader(fd)

    def _lost(self) -> None:
        """On the event loop: stop reading and have the thread reopen the bus."""
        self._detach()
        self._wake.set()

    def _readable(self, bus: Any) -> None:
        """On the event loop: every frame the bus has ready (at most MAX_READ_BATCH), as the thread would."""
        if self._bus is not bus:  # the thread is reopening it
            self._detach()
            return
        for _ in range(MAX_READ_BATCH):
            try:
                msg = bus.recv(0.0)
            except Exception as exc:
                self.counters.receive_errors += 1
                self._consecutive += 1
                if _device_gone(exc, bus) or self._consecutive >= MAX_CONSECUTIVE_ERRORS:
                    what = "%s: CAN bus %s failed: %s (reopening with backoff)"
                    self._warn("gone", logging.WARNING, what, self.name, self.config.describe(), exc)
                    self._lost()
                else:
                    what = "%s: CAN receive error on %s: %s"
                    self._warn("rx", logging.WARNING, what, self.name, self.config.describe(), exc)
                return
            if msg is None:
                return
            self._consecutive = 0
            if not self._received(msg, self._call):
                self._lost()
                return

    # -- handing frames to the event loop (buses read in the thread) ---------------------------------------
    def _post(self, fn: Callable[[Any], None] | None, msg: Any) -> None:
        if fn is None or self._loop is None:
            return
        if self._pending >= MAX_PENDING:
            self.counters.dropped_overload += 1
            self._warn(
                "overload", logging.WARNING, "%s: event loop behind by %d frames; dropping", self.name, MAX_PENDING
            )
            return
        with self._pending_lock:
            self._pending += 1
        with contextlib.suppress(RuntimeError):  # loop closed during shutdown
            self._loop.call_soon_threadsafe(self._deliver, fn, msg)

    def _deliver(self, fn: Callable[[Any], None], msg: Any) -> None:
        with self._pending_lock:
            self._pending -= 1
        self._call(fn, msg)

    def _call(self, fn: Callable[[Any], None] | None, msg: Any) -> None:
        if fn is None:
            return
        try:
            fn(msg)
        except Exception:  # a broken callback must not stop the bus; count it and log it once
            self.counters.callback_errors += 1
            self._warn("cb", logging.WARNING, "%s: frame callback %r raised", self.name, fn)
            log.debug("frame callback failed", exc_info=True)

    # -- sending -----------------------------------------------------------------------------------------
    def send(self, frame_id: int, data: bytes, *, is_extended: bool = False) -> bool:
        """Send one data frame; False (and counted) if the bus is down or the send failed."""
        import can

        with self._lock:
            bus = self._bus
            if bus is None:
                self.counters.dropped_closed += 1
                return False
            msg = can.Message(arbitration_id=frame_id, data=data, is_extended_id=is_extended)
            try:
                bus.send(msg, timeout=self.send_timeout)
            except Exception as exc:
                self.counters.send_errors += 1
                self._warn(
                    "tx", logging.WARNING, "%s: CAN send failed on %s: %s", self.name, self.config.describe(), exc
                )
                return False
        self.counters.tx_frames += 1
        return True

    def send_message(self, msg: can.Message) -> bool:
        """Send an already built python-can message (tests use it for error frames)."""
        with self._lock:
            bus = self._bus
            if bus is None:
                self.counters.dropped_closed += 1
                return False
            try:
                bus.send(msg, timeout=self.send_timeout)
            except Exception as exc:
                self.counters.send_errors += 1
                self._warn(
                    "tx", logging.WARNING, "%s: CAN send failed on %s: %s", self.name, self.config.describe(), exc
                )
                return False
        self.counters.tx_frames += 1
        return True
