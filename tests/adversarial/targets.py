"""The fuzz targets: every decoder of the project and the two protocol cores, each with its valid samples,
the exceptions it documents, and a check that valid traffic interleaved with the hostile inputs still gets
through.  Shared by ``tests/adversarial/test_fuzz.py`` (100k inputs each) and ``benchmarks/bench_fuzz.py``.

Each target's ``feed`` takes one hostile input; an exception of a class in ``allowed`` is what the module
documents (counted by class), any other is a failure.  ``valid`` feeds one valid input (a frame, a line, a
status, an update) and returns a problem (a string) if it was not decoded, delivered or replayed as it
must be, else None.  What the target's own counters say (drops, closes) goes to ``stats``.
"""

from __future__ import annotations

import datetime as dt
import gc
import time
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from odvd import Envelope, TimeStamp, decode_frame, default_message_set, encode_frame, iter_frames
from odvd.codec import _decode_envelope_first_wins
from odvd.errors import EncodeError, FrameError
from services.can_proxy.core import CanDecoder
from services.comm_5g.config import Comm5GConfig
from services.comm_5g.core import Comm5GCore
from services.common.canbus.mapping import CanMapping
from services.common.geometry import Intersection
from services.common.hermes_protocol import ack_frame, subscribe_frame
from services.common.nmea import Fix, checksum, receiver_sentences
from services.common.wsframe import (
    OP_BINARY,
    OP_CONT,
    OP_PING,
    OP_PONG,
    OP_TEXT,
    DataMessage,
    FrameParser,
    WebSocketProtocolError,
    encode_close,
)
from services.common.wsframe import encode_frame as ws_frame
from services.gnss_proxy.core import NmeaDecoder, Position, Speed
from services.hermes.hub import CLOSING, Client, Hub, HubLimits
from tests.adversarial.mutate import Field, Mutator, Sample, walk_frames, walk_message
from tests.support.hermes import plausible_status

__all__ = ["TARGETS", "FuzzResult", "Target", "run_target"]

MS = default_message_set()


ID_STATUS = MS.id_of("cic.VehicleStatus")
ID_TU = MS.id_of("cic.TrafficUpdate")
ID_NEIGHBOUR = MS.id_of("cic.NeighbourState")
ID_LINK = MS.id_of("cic.LinkStatus")
ID_ACK = MS.id_of("cic.SubscribeAck")
_REPO = Path(__file__).resolve().parents[2]
INTERSECTION = Intersection.load(_REPO / "scenarios" / "astazero-intersection.yaml")

#: the largest VehicleStatus frame the schema allows (a 64-character whoami of 4-byte characters, every
#: varint at its widest): what a vehicle sends may never make the others' copy larger
MAX_STATUS_FRAME = 512


# --- values for every field of a message --------------------------------------------------------------
_INT_VALUES = {
    "int8": (-128, 0, 127),
    "int16": (-32768, -2, 32767),
    "int32": (-(2**31), 7, 2**31 - 1),
    "int64": (-(2**63), 1_700_000_000_000_000, 2**63 - 1),
    "uint8": (0, 1, 255),
    "uint16": (0, 3, 65535),
    "uint32": (0, 11, 2**32 - 1),
    "uint64": (0, 13, 2**64 - 1),
    "char": (0, 65, 255),
}


def field_values(name: str, variant: int) -> dict[str, Any]:
    """Values for every field of message ``name``: variant 0 the lowest, 1 ordinary, 2 the highest."""
    out: dict[str, Any] = {}
    for f in MS.spec(name).fields:
        t = f.type
        if f.is_message:
            out[f.name] = field_values(t, variant)
        elif t in _INT_VALUES:
            out[f.name] = _INT_VALUES[t][variant]
        elif t == "bool":
            out[f.name] = variant == 1
        elif t in ("float", "double"):
            out[f.name] = (-3.5e38, 57.78, 3.0e38)[variant] if t == "float" else (-1e308, 12.78, 1e308)[variant]
        elif t == "string":
            out[f.name] = ("", "XC90", "\u00e5" * 30)[variant]
        else:
            out[f.name] = (b"", b"\x01\x02", b"\xff" * 40)[variant]
    return out


def message_samples() -> list[tuple[str, Any]]:
    """(name, message) for every message type of the default set, in three variants."""
    return [(name, MS.from_dict(name, field_values(name, v))) for name in MS.names for v in range(3)]


# --- results ------------------------------------------------------------------------------------------
@dataclass
class FuzzResult:
    name: str
    inputs: int = 0
    seconds: float = 0.0
    max_s: float = 0.0
    max_kind: str = ""
    max_wall_s: float = 0.0
    exceptions: Counter[str] = field(default_factory=Counter)
    kinds: Counter[str] = field(default_factory=Counter)
    failures: list[str] = field(default_factory=list)  # inputs that raised what the module does not document
    valid: int = 0
    lost: list[str] = field(default_factory=list)  # valid inputs that did not get through, and why
    slow: list[str] = field(default_factory=list)
    stats: dict[str, int] = field(default_factory=dict)

    @property
    def rate(self) -> float:
        return self.inputs / self.seconds if self.seconds else 0.0


class Target:
    name = ""
    allowed: tuple[type[BaseException], ...] = ()
    valid_every = 10

    def __init__(self, seed: int) -> None:
        self.mut = Mutator(seed)
        self.inline_valid = 0  # valid inputs checked inside feed (carried with the hostile ones)
        self.inline_lost: list[str] = []  # and the ones that did not get through

    def lose(self, why: str) -> None:
        self.inline_lost.append(why)

    def next_input(self) -> tuple[str, Any]:
        raise NotImplementedError

    def feed(self, data: Any) -> None:
        raise NotImplementedError

    def valid(self) -> str | None:
        return None

    def stats(self) -> dict[str, int]:
        return {}

    def describe(self, data: Any) -> str:
        return data.hex() if isinstance(data, bytes | bytearray) else repr(data)


def run_target(target: Target, n: int, *, slow_s: float = 0.050, keep: int = 5) -> FuzzResult:
    """``n`` hostile inputs through ``target`` (its valid inputs interleaved every ``valid_every``).

    The time of an input is the CPU time this thread spent on it (a machine busy with other work does not
    make an input slow); the cyclic garbage collector runs between inputs, every ``GC_EVERY`` of them, not
    inside one (a pass over everything a target holds is not the cost of the input it happens to land on);
    the wall-clock maximum is kept beside it."""
    gc.collect()
    gc.freeze()  # what the process holds for good (message sets, protobuf classes, the DBC) is not rescanned
    gc.disable()
    try:
        return _run(target, n, slow_s, keep)
    finally:
        gc.enable()
        gc.collect()


GC_EVERY = 1000
# An input over the limit is timed again, after the run, RETIMES times, and its time is the least of them: on
# a virtual machine a vCPU the host takes away still runs the guest's thread clock, so one measurement of
# 100 ms CPU on a 30-byte Envelope is the host's doing, while an input that is slow every time stays slow.
RETIMES = 3
RETIME_AT_MOST = 50  # beyond that, the target is slow: the rest stand as measured


def _time_one(target: Target, data: Any) -> float:
    t0 = time.thread_time()
    try:
        target.feed(data)
    except Exception:  # counted in the run; here only the time matters
        pass
    return time.thread_time() - t0


def _run(target: Target, n: int, slow_s: float, keep: int) -> FuzzResult:
    r = FuzzResult(target.name)
    allowed = target.allowed
    total = 0.0
    over: list[tuple[str, Any, float]] = []  # inputs over slow_s, to be timed again
    cpu = time.thread_time
    wall = time.perf_counter
    for i in range(n):
        if i % GC_EVERY == 0:
            gc.collect(2 if i % (50 * GC_EVERY) == 0 else 1)
        kind, data = target.next_input()
        r.kinds[kind] += 1
        w0 = wall()
        t0 = cpu()
        try:
            target.feed(data)
        except allowed as exc:
            r.exceptions[type(exc).__name__] += 1
        except Exception as exc:  # what the module does not document: a finding
            r.exceptions[type(exc).__name__] += 1
            if len(r.failures) < keep:
                r.failures.append(f"{kind}: {type(exc).__name__}: {exc} on {target.describe(data)[:400]}")
        dt_s = cpu() - t0
        w = wall() - w0
        total += w
        if w > r.max_wall_s:
            r.max_wall_s = w
        if dt_s > slow_s and len(over) < RETIME_AT_MOST:
            over.append((kind, data, dt_s))
        elif dt_s > r.max_s:
            r.max_s, r.max_kind = dt_s, kind
        if i % target.valid_every == 0:
            r.valid += 1
            try:
                problem = target.valid()
            except Exception as exc:  # a valid input, or the hostile one beside it, broke the target
                problem = f"{type(exc).__name__}: {exc}"
                r.exceptions[f"{type(exc).__name__} (valid input)"] += 1
                if len(r.failures) < keep:
                    r.failures.append(f"valid input after {kind}: {problem}")
            if problem is not None and len(r.lost) < keep:
                r.lost.append(f"after input {i} ({kind}): {problem}")
            elif problem is not None:
                r.lost.append("...")
    for kind, data, first_s in over:
        dt_s = min(first_s, *(_time_one(target, data) for _ in range(RETIMES)))
        if dt_s > r.max_s:
            r.max_s, r.max_kind = dt_s, kind
        if dt_s > slow_s and len(r.slow) < keep:
            shown = target.describe(data)[:200]
            r.slow.append(f"{kind}: {dt_s * 1e3:.1f} ms (first {first_s * 1e3:.1f} ms) on {shown}")
    r.inputs = n
    r.seconds = total
    r.valid += target.inline_valid
    r.lost += target.inline_lost[:keep] + (["..."] * (len(target.inline_lost) - keep))
    r.stats = target.stats()
    return r


# --- odvd ---------------------------------------------------------------------------------------------
class _FrameSamples(Target):
    def __init__(self, seed: int) -> None:
        super().__init__(seed)
        self.messages = message_samples()
        self.frames = [
            MS.frame(msg, sender_stamp=7 + i, sent=TimeStamp(1_700_000_000 + i, 5), sample=TimeStamp(-3, 999_999))
            for i, (_, msg) in enumerate(self.messages)
        ]
        self.samples = [walk_frames(f) for f in self.frames]
        self._k = 0

    def next_input(self) -> tuple[str, bytes]:
        s = self.samples[self.mut.rng.randrange(len(self.samples))]
        return self.mut.mutate(s, self.samples)

    def _next_valid(self) -> tuple[int, bytes]:
        self._k = (self._k + 1) % len(self.frames)
        return self._k, self.frames[self._k]


class EnvelopeTarget(_FrameSamples):
    """odvd.codec: an OD4 frame and its Envelope, by the fast path (protobuf's parser, then first-wins when it
    is not exact) and by the first-wins decoder alone; both document FrameError only."""

    name = "odvd.codec envelope (fast + first-wins)"
    allowed = (FrameError,)

    def __init__(self, seed: int) -> None:
        super().__init__(seed)
        self.expected = [decode_frame(f) for f in self.frames]
        self.disagree = 0
        self.first_wins_errors = 0

    def feed(self, data: bytes) -> None:
        try:
            first = _decode_envelope_first_wins(data[5:])
        except FrameError:
            first = None
            self.first_wins_errors += 1
        env = decode_frame(data)
        if not isinstance(env, Envelope):
            raise TypeError(f"decode_frame returned {type(env).__name__}")
        n = data[2] | (data[3] << 8) | (data[4] << 16)
        if first is not None and len(data) == n + 5 and first != env:
            self.disagree += 1

    def valid(self) -> str | None:
        k, frame = self._next_valid()
        env = decode_frame(frame)
        if env != self.expected[k] or encode_frame(env) != frame:
            return f"frame {k} decoded as {env!r}"
        return None

    def stats(self) -> dict[str, int]:
        return {"fast_vs_first_wins_disagree": self.disagree, "first_wins_frame_errors": self.first_wins_errors}


def _strings_are_text(msg: Any, name: str) -> bool:
    for f in MS.spec(name).fields:
        v = getattr(msg, f.name)
        if f.type == "string" and not isinstance(v, str):
            return False
        if f.is_message and not _strings_are_text(v, f.type):
            return False
    return True


class MessageFrameTarget(_FrameSamples):
    """odvd.messages.MessageSet.decode_frame: Envelope and payload in one parse (documented: FrameError, and
    PayloadError for a good Envelope with a bad payload)."""

    name = "odvd MessageSet.decode_frame"
    allowed = (FrameError,)

    def __init__(self, seed: int) -> None:
        super().__init__(seed)
        self.expected = [MS.to_dict(m) for _, m in self.messages]
        self.bytes_strings = 0

    def feed(self, data: bytes) -> None:
        env, msg = MS.decode_frame(data)
        if msg is not None and not _strings_are_text(msg, MS.name_of(env.data_type)):
            self.bytes_strings += 1

    def valid(self) -> str | None:
        k, frame = self._next_valid()
        _, msg = MS.decode_frame(frame)
        if msg is None or MS.to_dict(msg) != self.expected[k]:
            return f"frame {k} decoded as {msg!r}"
        return None

    def stats(self) -> dict[str, int]:
        return {"string_fields_not_text": self.bytes_strings}


class PayloadTarget(Target):
    """The payload decoder of every message type of the default set (round robin): MessageSet.decode (fast,
    then first-wins) and the first-wins decoder alone.  Documented: FrameError."""

    name = "odvd payload decoders (all message types)"
    allowed = (FrameError,)

    def __init__(self, seed: int) -> None:
        super().__init__(seed)
        self.messages = message_samples()
        self.payloads = [MS.encode(m) for _, m in self.messages]
        self.samples = [self._walk(p) for p in self.payloads]
        self.codecs = [MS._codec(name) for name, _ in self.messages]
        self._i = 0
        self._k = 0
        self.bytes_strings = 0
        self.first_wins_bytes_strings = 0

    @staticmethod
    def _walk(payload: bytes) -> Sample:
        fields: list[Field] = []
        walk_message(payload, 0, len(payload), (), fields)
        return Sample(payload, tuple(fields))

    def next_input(self) -> tuple[str, tuple[int, bytes]]:
        self._i = (self._i + 1) % len(self.samples)
        kind, data = self.mut.mutate(self.samples[self._i], self.samples)
        return kind, (self._i, data)

    def feed(self, data: tuple[int, bytes]) -> None:
        i, payload = data
        name = self.messages[i][0]
        try:
            first = MS._decode_first_wins(self.codecs[i], payload, 0, len(payload))
        except FrameError:
            first = None
        if first is not None and not _strings_are_text(first, name):
            self.first_wins_bytes_strings += 1
        msg = MS.decode(name, payload)
        if not _strings_are_text(msg, name):
            self.bytes_strings += 1

    def valid(self) -> str | None:
        self._k = (self._k + 1) % len(self.payloads)
        name, expected = self.messages[self._k]
        msg = MS.decode(name, self.payloads[self._k])
        if MS.encode(msg) != self.payloads[self._k] or MS.to_dict(msg) != MS.to_dict(expected):
            return f"{name} decoded as {msg!r}"
        return None

    def describe(self, data: Any) -> str:
        i, payload = data
        return f"{self.messages[i][0]} {payload.hex()}"

    def stats(self) -> dict[str, int]:
        return {
            "string_fields_not_text": self.bytes_strings,
            "first_wins_string_fields_not_text": self.first_wins_bytes_strings,
        }


# --- gnss_proxy ---------------------------------------------------------------------------------------
_NMEA_VALUES = ("", "-1", "0", "nan", "inf", "-inf", "1e999", "99999999", "9" * 40, "A", "V", "N", "S", "W", "T", "*")


class NmeaTarget(Target):
    """gnss_proxy's NmeaDecoder: it documents no exception at all (every bad line is counted and skipped)."""

    name = "gnss_proxy NmeaDecoder"
    allowed = ()

    def __init__(self, seed: int) -> None:
        super().__init__(seed)
        self.t0 = dt.datetime(2024, 5, 1, 12, 0, 0, 370000, tzinfo=dt.UTC)
        lines: list[str] = []
        for k, q in enumerate((1, 4, 0, 2)):
            f = self._fix(self.t0 - dt.timedelta(hours=3, seconds=k), quality=q)
            lines += receiver_sentences(f, with_gns=True)
        lines += ["$GPGSV,3,1,11,03,03,111,00,04,15,270,00,06,01,010,00,13,06,292,00*74", "!AIVDM,1,1,,A,15M,0*1C"]
        self.lines = [s.encode("ascii") for s in lines]
        self.samples = [Sample(b, ()) for b in self.lines]
        self.decoder = NmeaDecoder()
        self.now = self.t0.timestamp()
        self.epoch = 0

    @staticmethod
    def _fix(t: dt.datetime, **kw: Any) -> Fix:
        base: dict[str, Any] = dict(time=t, lat=57.7831, lon=12.7802, speed=9.7, course=1.57, heading=1.58)
        base.update(kw)
        return Fix(**base)

    def next_input(self) -> tuple[str, bytes]:
        rng = self.mut.rng
        line = rng.choice(self.lines)
        if rng.random() < 0.4:  # one field replaced by a hostile value
            body, _, _ = line[1:].partition(b"*")
            parts = body.split(b",")
            i = rng.randrange(len(parts))
            parts[i] = rng.choice(_NMEA_VALUES).encode()
            kind, data = "nmea_field", b"$" + b",".join(parts)
        else:
            kind, data = self.mut.blind(line, self.samples)
        if rng.random() < 0.8 and data[:1] in (b"$", b"!"):  # the checksum made right: the edit gets past it
            body = data[1:].partition(b"*")[0]
            try:
                data = data[:1] + body + b"*%02X" % checksum(body.decode("ascii"))
            except UnicodeDecodeError:
                pass
        return kind, data

    def feed(self, data: bytes) -> None:
        self.decoder.feed(data, self.now)

    def valid(self) -> str | None:
        self.epoch += 1
        t = self.t0 + dt.timedelta(seconds=self.epoch)
        current = self.decoder._epoch
        tod = t.time()
        if current is not None and current.key == (tod.hour * 3600 + tod.minute * 60 + tod.second) * 10**6 + 370000:
            # a hostile sentence opened the epoch of this very time of day (the valid times go round the
            # clock every 86400 epochs): a receiver's next epoch is another second
            self.epoch += 1
            t += dt.timedelta(seconds=1)
        lat = 57.7 + (self.epoch % 1000) * 1e-5
        out: list[Any] = []
        for s in receiver_sentences(self._fix(t, lat=lat)):
            out += self.decoder.feed(s.encode("ascii"), self.now + self.epoch)
        pos = [r for r in out if isinstance(r, Position)]
        spd = [r for r in out if isinstance(r, Speed)]
        if len(pos) != 1 or abs(pos[0].lat - lat) > 1e-7 or abs(pos[0].lon - 12.7802) > 1e-7:
            return f"epoch {t.time()}: positions {pos}"
        if len(spd) != 1 or abs(spd[0].speed - 9.7) > 1e-3:
            return f"epoch {t.time()}: speeds {spd}"
        return None

    def describe(self, data: Any) -> str:
        return repr(data)

    def stats(self) -> dict[str, int]:
        c = self.decoder.counters
        return {k: getattr(c, k) for k in ("bad_checksum", "garbage", "invalid_fields", "unsupported", "no_fix")}


# --- can_proxy ----------------------------------------------------------------------------------------
class CanTarget(Target):
    """can_proxy's CanDecoder over the packaged DBC mapping (cantools): no exception documented (a frame
    that does not decode is counted and dropped)."""

    name = "can_proxy CanDecoder (cantools DBC)"
    allowed = ()

    def __init__(self, seed: int) -> None:
        super().__init__(seed)
        self.mapping = CanMapping.load()
        self.decoder = CanDecoder(self.mapping, sender_id=3)
        values = {
            "ground_speed": 12.5,
            "acceleration": -1.25,
            "accelerator_pedal": 0.3,
            "brake_pedal": 0.0,
            "driver_override": 0.0,
            "automation_enable": 1.0,
        }
        self.frames = self.mapping.encode_readings(values, counter=3)
        self.frames.append(self.mapping.encode_command(0.5, enable=True, counter=1))
        self.ids = [fid for fid, _ in self.frames]
        self.samples = [Sample(d, ()) for _, d in self.frames]
        self.values = values
        self.k = 0

    def next_input(self) -> tuple[str, tuple[int, bytes, bool, bool, bool]]:
        rng = self.mut.rng
        fid, data = rng.choice(self.frames)
        kind, data = self.mut.blind(data, self.samples)
        data = data[:64]
        r = rng.random()
        if r < 0.1:
            fid = rng.randrange(1 << 11)
        elif r < 0.15:
            fid = rng.randrange(1 << 29)
        ext = rng.random() < 0.05
        return kind, (fid, data, ext, rng.random() < 0.01, rng.random() < 0.01)

    def feed(self, data: tuple[int, bytes, bool, bool, bool]) -> None:
        fid, payload, ext, err, remote = data
        self.decoder.frame(fid, payload, t=1.0, is_extended=ext, is_error=err, is_remote=remote)

    def valid(self) -> str | None:
        speed = 5.0 + (self.k % 50)
        self.k += 1
        ((fid, data),) = self.mapping.encode_readings({"ground_speed": speed}, counter=self.k)
        pubs = self.decoder.frame(fid, data, t=2.0)
        got = [p.fields["groundSpeed"] for p in pubs if p.message == "opendlv.proxy.GroundSpeedReading"]
        if len(got) != 1 or abs(got[0] - speed) > 0.05:
            return f"ground speed {speed} decoded as {got}"
        return None

    def describe(self, data: Any) -> str:
        fid, payload, ext, err, remote = data
        return f"id 0x{fid:x} ext={ext} err={err} rtr={remote} {payload.hex()}"

    def stats(self) -> dict[str, int]:
        c = self.decoder.counters
        return {k: getattr(c, k) for k in ("decode_errors", "unknown_ids", "other_frames", "error_frames")}


# --- WebSocket frames ---------------------------------------------------------------------------------
_MASK = b"\x37\xfa\x21\x3d"


def _client_streams() -> list[bytes]:
    def m(op: int, payload: bytes, fin: bool = True) -> bytes:
        return ws_frame(op, payload, fin=fin, mask=_MASK)

    status = MS.frame(MS.new("cic.VehicleStatus", whoami="XC90", localSequence=3))
    return [
        m(OP_BINARY, status),
        m(OP_TEXT, "h\u00e5llo".encode()),
        m(OP_BINARY, status[:40], fin=False) + m(OP_CONT, status[40:80], fin=False) + m(OP_CONT, status[80:]),
        m(OP_TEXT, b"ab", fin=False) + m(OP_PING, b"p") + m(OP_CONT, b"cd"),
        m(OP_PING, b"x" * 125) + m(OP_PONG, b""),
        m(OP_BINARY, b"", fin=False) + m(OP_CONT, b"", fin=False) * 20 + m(OP_CONT, b"", fin=True),
        m(OP_BINARY, bytes(300)),
        m(OP_BINARY, bytes(70_000)),
        encode_close(1000, "bye", mask=_MASK),
        encode_close(4400, "", mask=_MASK) + m(OP_BINARY, b"after close"),
    ]


class WsFrameTarget(Target):
    """services.common.wsframe.FrameParser on a server (masked client frames).  Documented:
    WebSocketProtocolError only; the events before the faulty frame are not lost; the outcome does not depend
    on how the bytes are split into feeds; after a clean stop a valid message is still delivered."""

    name = "wsframe FrameParser"
    allowed = (WebSocketProtocolError,)
    valid_every = 1 << 30  # the valid traffic is in every input: a valid message before and after

    LEAD = ws_frame(OP_BINARY, b"lead message", mask=_MASK)
    TAIL = ws_frame(OP_BINARY, b"tail message", mask=_MASK)

    def __init__(self, seed: int) -> None:
        super().__init__(seed)
        self.streams = _client_streams()
        self.samples = [Sample(s, ()) for s in self.streams]
        self.lost_lead = 0
        self.lost_tail = 0
        self.split_differs = 0

    def next_input(self) -> tuple[str, bytes]:
        rng = self.mut.rng
        s = rng.choice(self.streams)
        if rng.random() < 0.35:  # a header that lies: opcode, FIN/RSV bits, mask bit, 7/16/64-bit length
            b = bytearray(s)
            which = rng.randrange(4)
            if which == 0:
                b[0] = (b[0] & 0xF0) | rng.randrange(16)
            elif which == 1:
                b[0] ^= rng.choice((0x80, 0x40, 0x20, 0x10))
            elif which == 2:
                b[1] ^= 0x80
            else:
                code = rng.choice((125, 126, 127))
                b[1] = (b[1] & 0x80) | code
                if code == 126:
                    b[2:2] = rng.randrange(1 << 16).to_bytes(2, "big")
                elif code == 127:
                    b[2:2] = rng.choice((1 << 63, (1 << 64) - 1, 1 << 20, 2**31, rng.randrange(1 << 17))).to_bytes(
                        8, "big"
                    )
            return "ws_header", bytes(b)
        return self.mut.blind(s, self.samples)

    @staticmethod
    def _run(chunks: Sequence[bytes]) -> tuple[list[Any], tuple[int, str] | None, FrameParser]:
        p = FrameParser(require_mask=True, max_message_size=1 << 16, max_fragments=64)
        events: list[Any] = []
        err = None
        for c in chunks:
            try:
                events += p.feed(c)
            except WebSocketProtocolError as exc:
                events += exc.events
                err = (exc.code, exc.reason)
                break
        return events, err, p

    def feed(self, data: bytes) -> None:
        stream = self.LEAD + data
        events, err, p = self._run([stream])
        self.inline_valid += 1
        if not events or events[0] != DataMessage(False, b"lead message"):
            self.lost_lead += 1
            self.lose(f"the message before the hostile bytes was lost: {events[:1]}")
        cut = self.mut.rng.randrange(len(stream) + 1)
        events2, err2, _ = self._run([stream[:cut], stream[cut:]])
        if (events2, err2) != (events, err):
            self.split_differs += 1
            self.lose(f"split at {cut} gives {err2} after {len(events2)} events, whole {err} after {len(events)}")
        if err is None and not p.closed and p.buffered == 0 and p._frag is None:
            self.inline_valid += 1
            if p.feed(self.TAIL) != [DataMessage(False, b"tail message")]:
                self.lost_tail += 1
                self.lose("a valid message after the hostile bytes was lost")
        if err is not None:
            raise WebSocketProtocolError(*err)

    def stats(self) -> dict[str, int]:
        return {"lost_lead": self.lost_lead, "lost_tail": self.lost_tail, "split_differs": self.split_differs}


# --- Hermes' hub --------------------------------------------------------------------------------------
class _Transport:
    """The hub's transport without sockets: keeps the last message to the healthy client, and the closes."""

    def __init__(self) -> None:
        self.healthy: Client | None = None
        self.last: bytes | str | None = None
        self.sent_healthy = 0
        self.closed: dict[Client, int] = {}
        self.codes: Counter[int] = Counter()

    def fanout(self, clients: Sequence[Client], message: bytes | str) -> None:
        for c in clients:
            if c is self.healthy:
                self.last = message
                self.sent_healthy += 1

    def close(self, client: Client, code: int, reason: str) -> None:
        self.closed[client] = code
        self.codes[code] += 1


class HubTarget(Target):
    """services.hermes.hub.Hub.on_message from hostile vehicle links (before and after Subscribe), beside one
    healthy vehicle that sends a status at 20 Hz.  Documented: on_message never raises for anything a peer
    sends.  Valid traffic: every tick brings the healthy vehicle an update with its latest status, every
    frame of it decodes, no status in it is larger than the schema allows, and it is never closed."""

    name = "hermes Hub.on_message"
    allowed = ()
    valid_every = 5

    def __init__(self, seed: int) -> None:
        super().__init__(seed)
        self.t = 1000.0
        self.tr = _Transport()
        self.hub = Hub(
            self.tr,
            mono=lambda: self.t,
            wall_us=lambda: int(self.t * 1e6),
            server_epoch=42,
            limits=HubLimits(),
        )
        self.healthy = Client("vehicle", None, peer="healthy")
        self.tr.healthy = self.healthy
        self.hub.connect(self.healthy)
        self.hub.on_message(self.healthy, subscribe_frame(MS, **self._sub("healthy")))
        assert self.healthy.vehicle is not None
        self.hseq = 0
        self.hostile: Client | None = None
        self.n_clients = 0
        sub = subscribe_frame(MS, **self._sub("hostile", token="t" * 20, link_session=5))
        statuses = [self._status("hostile", seq) for seq in (0, 1, 2**16, 2**31, 2**32 - 1)]
        others = [self._status("healthy", 9), self._status("XC90\u200b", 2)]
        self.frames = [sub, *statuses, *others, statuses[1] + statuses[2], statuses[3] + sub + statuses[4]]
        self.samples = [walk_frames(f) for f in self.frames]

    @staticmethod
    def _sub(whoami: str, **kw: Any) -> dict[str, Any]:
        return dict(whoami=whoami, vehicle_type=1, automation=1, length=4.6, intersection="", **kw)

    def _status(self, whoami: str, seq: int) -> bytes:
        msg = plausible_status(whoami, seq, int(self.t * 1e6), age_us=3000, speedLongitudinal=8.5)
        return MS.frame(msg, sent=TimeStamp.from_float(self.t), sender_stamp=0)

    def _new_hostile(self) -> Client:
        if self.hostile is not None:
            self.hub.disconnect(self.hostile, self.tr.closed.get(self.hostile))
        self.n_clients += 1
        c = Client("vehicle", None, peer=f"hostile#{self.n_clients}")
        self.hub.connect(c)
        if self.mut.rng.random() < 0.6:  # subscribed first: the hostile input reaches the status path
            self.hub.on_message(c, subscribe_frame(MS, **self._sub("hostile")))
        self.hostile = c
        return c

    def next_input(self) -> tuple[str, bytes | str]:
        rng = self.mut.rng
        r = rng.random()
        if r < 0.02:
            return "text", rng.choice(("", "{}", "\x00" * 50, "h\u00e5"))
        if r < 0.04:
            return "empty", b""
        return self.mut.mutate(rng.choice(self.samples), self.samples)

    def feed(self, data: bytes | str) -> None:
        c = self.hostile
        if c is None or c.state == CLOSING or self.mut.rng.random() < 0.01:
            c = self._new_hostile()
        self.t += 0.01
        self.hub.on_message(c, data)

    def valid(self) -> str | None:
        self.hseq += 1
        self.t += 0.05
        self.hub.on_message(self.healthy, self._status("healthy", self.hseq))
        before = self.tr.sent_healthy
        seq = self.hub.tick()
        if self.healthy in self.tr.closed:
            return f"the healthy vehicle was closed with {self.tr.closed[self.healthy]}"
        msg = self.tr.last
        if self.tr.sent_healthy != before + 1 or not isinstance(msg, bytes):
            return f"tick {seq}: no update for the healthy vehicle"
        try:
            envs = list(iter_frames(msg))
            tu = MS.unpack(envs[0])
            statuses = {e.sender_stamp: (len(encode_frame(e)), MS.unpack(e)) for e in envs[1:]}
        except (FrameError, IndexError) as exc:
            return f"tick {seq}: an update that does not decode: {exc}"
        if envs[0].data_type != ID_TU or tu.globalSequence != seq or tu.vehicleCount != len(envs) - 1:
            return f"tick {seq}: not a whole update ({tu})"
        v = self.healthy.vehicle
        assert v is not None
        own = statuses.get(v.node_id)
        if own is None or own[1].localSequence != self.hseq or own[1].whoami != "healthy":
            return f"tick {seq}: the healthy status {self.hseq} is not in it ({own})"
        big = [size for size, _ in statuses.values() if size > MAX_STATUS_FRAME]
        if big:
            return f"tick {seq}: a forwarded status of {big[0]} bytes"
        return None

    def describe(self, data: Any) -> str:
        return data.hex() if isinstance(data, bytes) else repr(data)

    def stats(self) -> dict[str, int]:
        out = {k: v for k, v in self.hub.counters.items() if v and (k.startswith(("dropped", "closed", "rejected")))}
        out["handler_errors"] = self.hub.counters["handler_errors"]
        out["hostile_connections"] = self.n_clients
        out.update({f"close_{code}": n for code, n in sorted(self.tr.codes.items())})
        return out


# --- comm_5g ------------------------------------------------------------------------------------------
def comm_config(whoami: str) -> Comm5GConfig:
    return Comm5GConfig(
        cid=120,
        sender_stamp=4,
        hermes_urls=("ws://hermes/v1/vehicles",),
        whoami=whoami,
        vehicle_type="car",
        automation="autonomous",
        length=4.6,
        intersection=INTERSECTION,
        path_name="south_north",
    )


class Comm5GTarget(Target):
    """comm_5g's core (Comm5GCore.on_message) on hostile messages from Hermes: traffic updates (half of them
    built as the next of the stream before they are mutated, so that they get past the sequence filter),
    relays, acks.  Documented: on_message counts what it cannot use and never raises (a parser fault is
    counted in handler_errors: a bug).  Valid traffic: the next update of the stream Hermes is sending (the
    next globalSequence of the current serverEpoch) is replayed whole -- a NeighbourState per other vehicle,
    the TrafficUpdate, a LinkStatus -- and every Envelope put on the LAN fits an OD4 frame."""

    name = "comm_5g Comm5GCore.on_message"
    allowed = ()
    valid_every = 5
    EPOCH = 1_700_000_000_000_000
    VALID_NODES = (9001, 9002, 9003)

    def __init__(self, seed: int) -> None:
        super().__init__(seed)
        self.now = 100.0
        self.core = Comm5GCore(comm_config("ego"), message_set=MS, link_session=77)
        self.core.start(self.now, self.ts())
        self.core.link_connecting(0, self.now)
        self.core.link_open(0, self.now)
        ack = ack_frame(MS, accepted=True, node_id=1, server_epoch=self.EPOCH)
        out = self.core.on_message(0, ack, self.now, self.ts())
        assert self.core.links[0].state == "subscribed", out
        self.k = 0
        self.gts = 1_700_000_000_000_000
        self.unbuildable = 0
        self.unsendable = 0
        self.hostile_frames = [self._status_frame(n, f"v{n}", 5 + n) for n in (2, 3, 1)]
        self.hostile_frames.append(self._status_frame(1, "ego", 4))
        tu = self._tu_frame(self.EPOCH, 1, 3)
        msgs = [
            tu + b"".join(self.hostile_frames[:3]),
            self._tu_frame(self.EPOCH, 2, 2) + self.hostile_frames[0] + self.hostile_frames[3],
            self.hostile_frames[0],
            ack,
            tu + self.hostile_frames[1] + tu,
        ]
        self.samples = [walk_frames(m) for m in msgs]
        self.status_samples = [walk_frames(f) for f in self.hostile_frames[:3]]
        # the valid neighbours' statuses: a periodic update may repeat a status (it is replayed each time)
        ts = 1_800_000_000_000_000
        self.valid_frames = [self._status_frame(n, f"valid{n}", 7, ts) for n in self.VALID_NODES]

    def ts(self) -> TimeStamp:
        return TimeStamp.from_float(1.8e9 + self.now)

    def _status_frame(self, node: int, whoami: str, seq: int, ts: int = 1_700_000_000_000_000) -> bytes:
        st = plausible_status(whoami, seq, ts, age_us=2000, clockStatus=1, clockOffset=-1500, clockUncertainty=0.4)
        return MS.frame(st, sender_stamp=node, sent=TimeStamp.from_micros(ts), sample=TimeStamp.from_micros(ts))

    def _tu_frame(self, epoch: int, seq: int, count: int, gts: int = 1_700_000_000_000_000) -> bytes:
        tu = MS.new(
            "cic.TrafficUpdate",
            connectedNodes=count,
            globalSequence=seq,
            globalTimestamp=gts,
            serverEpoch=epoch,
            vehicleCount=count,
            intersection="astazero",
        )
        return MS.frame(tu, sent=TimeStamp(1_700_000_000, 0))

    def _next_update(self) -> tuple[int, int, int] | None:
        """(serverEpoch, globalSequence, globalTimestamp) of the next update of the current stream."""
        f = self.core.filter
        epoch = f.epoch if f.epoch is not None else self.EPOCH
        seq = f.sequence + 1
        if seq >= 2**64:
            epoch, seq = epoch + 1, 0  # what a restarted Hermes sends
            if epoch >= 2**64:
                return None
        self.gts += 50_000  # Hermes' clock: what the hostile updates said does not move it
        return epoch, seq, self.gts

    def next_input(self) -> tuple[str, bytes]:
        rng = self.mut.rng
        r = rng.random()
        if r < 0.02:
            return "random", self.mut.random_bytes(rng.randrange(400))
        if r < 0.5:  # the next update of the stream, then one of its frames mutated: it gets past the filter
            nxt = self._next_update()
            if nxt is not None:
                epoch, seq, gts = nxt
                tu = walk_frames(self._tu_frame(epoch, seq, 3, gts))
                i = rng.randrange(4)
                parts = list(self.hostile_frames[:3])
                if i == 0:
                    kind, head = self.mut.mutate(tu)
                    return kind, head + b"".join(parts)
                kind, parts[i - 1] = self.mut.mutate(self.status_samples[i - 1])
                return kind, tu.data + b"".join(parts)
        return self.mut.mutate(rng.choice(self.samples), self.samples)

    def _check_lan(self, lan: Sequence[Envelope]) -> int:
        bad = 0
        for env in lan:
            try:
                encode_frame(env)
            except EncodeError:
                bad += 1
        self.unsendable += bad
        return bad

    def feed(self, data: bytes) -> None:
        self.now += 0.01
        out = self.core.on_message(0, data, self.now, self.ts())
        self._check_lan(out.lan)

    def replay_valid(self, hostile: bytes | None = None) -> str | None:
        """The next update with three valid neighbours (and ``hostile``, one more status frame, among them):
        a problem if they are not all replayed with the summary and a LinkStatus, all sendable."""
        nxt = self._next_update()
        if nxt is None:
            self.unbuildable += 1
            return None
        epoch, seq, gts = nxt
        self.k += 1
        self.now += 0.05
        frames = list(self.valid_frames)
        if hostile is not None:
            frames.insert(1 + self.k % 3, hostile)
        message = self._tu_frame(epoch, seq, len(frames), gts) + b"".join(frames)
        out = self.core.on_message(0, message, self.now, self.ts())
        unsendable = self._check_lan(out.lan)
        kinds = Counter(e.data_type for e in out.lan)
        replayed = {e.sender_stamp for e in out.lan if e.data_type == ID_NEIGHBOUR and len(e.payload) < 65_000}
        missing = [n for n in self.VALID_NODES if n not in replayed]
        if missing or kinds[ID_TU] != 1 or kinds[ID_LINK] != 1 or unsendable:
            return (
                f"update ({epoch}, {seq}): valid neighbours {missing} not replayed, {kinds[ID_TU]} TrafficUpdate, "
                f"{kinds[ID_LINK]} LinkStatus, {unsendable} Envelopes too big for a frame"
                + (f" (beside {len(hostile)} hostile bytes {hostile[:80].hex()})" if hostile is not None else "")
            )
        return None

    def valid(self) -> str | None:
        return self.replay_valid()

    def stats(self) -> dict[str, int]:
        c = self.core.counters(self.now)
        keys = (
            "dropped_malformed",
            "dropped_unexpected",
            "dropped_unencodable_replay",
            "dropped_unreplayable_neighbour",
            "dropped_out_of_sequence",
            "dropped_implausible",
            "dropped_duplicate",
            "updates_replayed",
            "relays_replayed",
            "handler_errors",
        )
        out = {k: int(c.get(k, 0)) for k in keys if k in c}
        out["lan_envelopes_too_big"] = self.unsendable
        out["valid_unbuildable"] = self.unbuildable
        return out


class Comm5GNeighbourTarget(Comm5GTarget):
    """comm_5g's core on valid updates that each carry one hostile status frame among three valid ones (the
    frame's OD4 header made right, so that the stream of frames stays readable): the hostile one is dropped
    or replayed, the three valid ones are always replayed and everything on the LAN can be sent (issue 12,
    item 1: one vehicle must not blank the others' LAN).  Documented: on_message never raises."""

    name = "comm_5g one hostile status in a valid update"
    valid_every = 1 << 30  # every input is a valid update

    def __init__(self, seed: int) -> None:
        super().__init__(seed)
        self.mut.pad_every = 20
        # a status whose Envelope does not decode (Hermes never forwards one: it re-encodes every status)
        # ends parse_server_message's reading of the message, so the neighbours after it are not replayed
        self.lost_after_bad_envelope = 0

    def next_input(self) -> tuple[str, bytes]:
        while True:
            kind, data = self.mut.mutate(self.mut.rng.choice(self.status_samples), self.status_samples)
            n = len(data) - 5
            if not 0 <= n <= 65502:
                continue
            data = b"\x0d\xa4" + n.to_bytes(3, "little") + data[5:]
            try:
                env = decode_frame(data)
                if env.sender_stamp in self.VALID_NODES:
                    continue  # another vehicle's nodeId: Hermes gives each vehicle its own
                if env.data_type in (ID_TU, ID_ACK):
                    continue  # not a status: a frame that opens another update (or ends this one)
            except FrameError:
                pass
            return kind, data

    def feed(self, data: bytes) -> None:
        try:
            decode_frame(data)
            readable = True
        except FrameError:
            readable = False
        problem = self.replay_valid(data)
        if readable:
            self.inline_valid += 1
            if problem is not None:
                self.lose(problem)
        elif problem is not None:
            self.lost_after_bad_envelope += 1

    def stats(self) -> dict[str, int]:
        out = super().stats()
        out["valid_lost_after_a_malformed_envelope"] = self.lost_after_bad_envelope
        return out


#: name -> factory (seed -> target), in the order they run
TARGETS: dict[str, Callable[[int], Target]] = {
    "envelope": EnvelopeTarget,
    "message_frame": MessageFrameTarget,
    "payloads": PayloadTarget,
    "nmea": NmeaTarget,
    "can": CanTarget,
    "wsframe": WsFrameTarget,
    "hub": HubTarget,
    "comm_5g": Comm5GTarget,
    "comm_5g_neighbour": Comm5GNeighbourTarget,
}
