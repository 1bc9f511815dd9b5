"""The vehicle's CAN signals (pure, I/O-free): a DBC (cantools) plus the mapping YAML that names its signals.

The mapping says which message / signal carries ground speed, acceleration, pedals and the driver switches
(``readings``) and which message the actuation writes (``command``), with units (``cic = scale * dbc +
offset``), alive counter and checksum.  :class:`CanMapping` decodes frames into readings and encodes readings
and commands into frames, so can_proxy, actuation and the vehicle simulator share one definition of the
bus.  As in cantools, nothing here opens a bus; only :meth:`CanMapping.load` reads files.

The packaged DBC and mapping live in ``services/common/dbc/`` (:data:`DEFAULT_MAPPING`).
"""

from __future__ import annotations

import math
import statistics
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, NamedTuple

import yaml

if TYPE_CHECKING:
    import cantools.database

__all__ = [
    "DEFAULT_MAPPING",
    "CanMapping",
    "CommandFrame",
    "CommandSpec",
    "DecodeFailure",
    "MappingError",
    "READING_KINDS",
    "ReadingSpec",
    "checksum8",
    "crc8_sae_j1850",
]

DBC_DIR = Path(__file__).resolve().parent.parent / "dbc"
DEFAULT_MAPPING = DBC_DIR / "cic-mapping.yaml"

READING_KINDS = (
    "ground_speed",
    "acceleration",
    "accelerator_pedal",
    "brake_pedal",
    "driver_override",
    "automation_enable",
)
DRIVER_KINDS = ("driver_override", "automation_enable")  # the switches actuation reads from CAN


class MappingError(ValueError):
    """The DBC or the mapping YAML is invalid (names the file and the key)."""


class DecodeFailure(ValueError):
    """A frame of a mapped message that does not decode (wrong length, bad values)."""


# --- checksums ---------------------------------------------------------------------------------------


def _crc8_table(poly: int) -> tuple[int, ...]:
    table = []
    for i in range(256):
        c = i
        for _ in range(8):
            c = ((c << 1) ^ poly) & 0xFF if c & 0x80 else (c << 1) & 0xFF
        table.append(c)
    return tuple(table)


_J1850 = _crc8_table(0x1D)


def crc8_sae_j1850(data: bytes) -> int:
    """CRC-8/SAE-J1850: poly 0x1D, init 0xFF, no reflection, xorout 0xFF (check value 0x4B for b"123456789")."""
    c = 0xFF
    for b in data:
        c = _J1850[c ^ b]
    return c ^ 0xFF


def checksum8(data: bytes, algorithm: str) -> int:
    if algorithm == "crc8-sae-j1850":
        return crc8_sae_j1850(data)
    if algorithm == "xor8":
        x = 0
        for b in data:
            x ^= b
        return x
    if algorithm == "sum8":
        return sum(data) & 0xFF
    raise MappingError(f"unknown checksum algorithm {algorithm!r} (known: crc8-sae-j1850, xor8, sum8)")


CHECKSUMS = ("crc8-sae-j1850", "xor8", "sum8")
_MEMO_SIZE = 512  # entries of each of CanMapping's memos of cantools' results


def _remember(memo: dict[Any, Any], key: Any, value: Any) -> None:
    if len(memo) >= _MEMO_SIZE:
        memo.clear()  # a new set of frames (another run, a changing value): start again
    memo[key] = value


_COMBINE: dict[str, Callable[[list[float]], float]] = {
    "mean": statistics.fmean,
    "min": min,
    "max": max,
    "median": statistics.median,
}


# --- the mapping ----------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ReadingSpec:
    kind: str
    message: str
    signals: tuple[str, ...]
    combine: str = "mean"
    scale: float = 1.0
    offset: float = 0.0

    def to_cic(self, values: list[float]) -> float:
        v = values[0] if len(values) == 1 else _COMBINE[self.combine](values)
        return self.scale * v + self.offset

    def to_dbc(self, value: float) -> float:
        return (value - self.offset) / self.scale


@dataclass(frozen=True)
class CommandSpec:
    message: str
    acceleration: str
    scale: float = 1.0
    offset: float = 0.0
    enable: str | None = None
    mode: str | None = None
    counter: str | None = None
    checksum: str | None = None
    checksum_algorithm: str = "crc8-sae-j1850"
    constants: Mapping[str, float] = field(default_factory=dict)


class _EncodePlan(NamedTuple):
    """What encoding a message needs, looked up once: its cantools message, name and id, each signal's range,
    its alive counter (signal, modulus), and whether its encodings may be remembered."""

    message: Any
    name: str
    frame_id: int
    ranges: tuple[tuple[str, float, float], ...]
    counter: tuple[str, int] | None
    memo: bool


@dataclass(frozen=True)
class CommandFrame:
    """A decoded acceleration request (what the vehicle reads)."""

    acceleration: float  # m/s^2
    enable: bool
    mode: int
    counter: int | None
    checksum_ok: bool


def _num(source: str, key: str, value: Any, *, nonzero: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise MappingError(f"{source}: {key}: expected a finite number, got {value!r}")
    if nonzero and value == 0:
        raise MappingError(f"{source}: {key}: must not be 0")
    return float(value)


class CanMapping:
    """A DBC plus the signal mapping; see the module doc and ``services/common/dbc/cic-mapping.yaml``."""

    def __init__(
        self,
        db: cantools.database.Database,
        readings: Mapping[str, ReadingSpec],
        command: CommandSpec | None,
        counters: Mapping[str, str] | None = None,
        *,
        source: str = "<mapping>",
        dbc_path: str = "<dbc>",
    ) -> None:
        self.db = db
        self.readings = dict(readings)
        self.command = command
        self.counters = dict(counters or {})
        self.source = source
        self.dbc_path = dbc_path
        self._by_id: dict[tuple[int, bool], Any] = {}
        self._range_cache: dict[str, tuple[tuple[str, float, float], ...]] = {}
        self._signal_cache: dict[tuple[str, str, str], int] = {}
        # cantools' results remembered per input (it is a pure function of the message and the bytes or the
        # values; frames repeat: the switches, the pedals, a steady speed); see _remember
        self._readings_memo: dict[tuple[int, bool, bytes], dict[str, float]] = {}
        self._command_memo: dict[tuple[int, bool, bytes], CommandFrame] = {}
        self._encode_memo: dict[tuple[str, tuple[float, ...]], bytes] = {}
        self._plans: dict[str, _EncodePlan] = {}  # message name -> what encoding it needs, looked up once
        self._readings_by_msg: dict[str, list[ReadingSpec]] = {}
        for spec in self.readings.values():
            self._readings_by_msg.setdefault(spec.message, []).append(spec)
        for name in list(self._readings_by_msg) + ([command.message] if command else []):
            m = self._message(name, "message")
            self._by_id[(m.frame_id, bool(m.is_extended_frame))] = m
        self._driver_ids = frozenset(
            (int(m.frame_id), bool(m.is_extended_frame))
            for kind in DRIVER_KINDS
            if kind in self.readings
            for m in [self._message(self.readings[kind].message, "message")]
        )
        self._validate()

    # -- loading ---------------------------------------------------------------------------------------
    @classmethod
    def load(cls, path: str | Path | None = None, *, dbc: str | Path | None = None) -> CanMapping:
        """Load a mapping YAML (default: the packaged one); ``dbc`` overrides its ``dbc:`` key."""
        path = Path(path) if path is not None else DEFAULT_MAPPING
        source = str(path)
        try:
            with open(path, encoding="utf-8") as fh:
                d = yaml.safe_load(fh)
        except OSError as exc:
            raise MappingError(f"{source}: cannot read: {exc}") from exc
        except yaml.YAMLError as exc:
            raise MappingError(f"{source}: invalid YAML: {exc}") from exc
        return cls.from_dict(d, base_dir=path.parent, source=source, dbc=dbc)

    @classmethod
    def from_dict(
        cls, d: Any, *, base_dir: str | Path = ".", source: str = "<dict>", dbc: str | Path | None = None
    ) -> CanMapping:
        import cantools

        if not isinstance(d, Mapping):
            raise MappingError(f"{source}: expected a mapping at the top level")
        unknown = set(d) - {"dbc", "readings", "command", "counters"}
        if unknown:
            raise MappingError(f"{source}: {sorted(unknown)[0]}: unknown key")
        dbc_ref = dbc if dbc is not None else d.get("dbc")
        if not dbc_ref:
            raise MappingError(f"{source}: dbc: missing (and no --dbc given)")
        dbc_path = Path(dbc_ref) if dbc is not None else Path(base_dir) / str(dbc_ref)
        try:
            db = cantools.database.load_file(str(dbc_path), database_format="dbc", strict=True)
            if not isinstance(db, cantools.database.can.Database):
                raise MappingError(f"{dbc_path}: not a CAN database")
        except MappingError:
            raise
        except OSError as exc:
            raise MappingError(f"{dbc_path}: cannot read: {exc}") from exc
        except Exception as exc:  # cantools raises its own parse errors and ValueErrors
            raise MappingError(f"{dbc_path}: not a valid DBC: {exc}") from exc
        readings: dict[str, ReadingSpec] = {}
        raw_r = d.get("readings") or {}
        if not isinstance(raw_r, Mapping):
            raise MappingError(f"{source}: readings: expected a mapping")
        for kind, spec in raw_r.items():
            key = f"readings.{kind}"
            if kind not in READING_KINDS:
                raise MappingError(f"{source}: {key}: unknown reading (known: {', '.join(READING_KINDS)})")
            if not isinstance(spec, Mapping):
                raise MappingError(f"{source}: {key}: expected a mapping")
            bad = set(spec) - {"message", "signals", "signal", "combine", "scale", "offset"}
            if bad:
                raise MappingError(f"{source}: {key}.{sorted(bad)[0]}: unknown key")
            sigs = spec.get("signals", [spec["signal"]] if "signal" in spec else None)
            if isinstance(sigs, str):
                sigs = [sigs]
            if not isinstance(sigs, list) or not sigs or not all(isinstance(s, str) for s in sigs):
                raise MappingError(f"{source}: {key}.signals: expected a non-empty list of signal names")
            combine = spec.get("combine", "mean")
            if combine not in _COMBINE:
                raise MappingError(f"{source}: {key}.combine: expected one of {sorted(_COMBINE)}")
            if "message" not in spec:
                raise MappingError(f"{source}: {key}.message: missing")
            readings[kind] = ReadingSpec(
                kind=kind,
                message=str(spec["message"]),
                signals=tuple(sigs),
                combine=combine,
                scale=_num(source, f"{key}.scale", spec.get("scale", 1.0), nonzero=True),
                offset=_num(source, f"{key}.offset", spec.get("offset", 0.0)),
            )
        command = None
        raw_c = d.get("command")
        if raw_c is not None:
            key = "command"
            if not isinstance(raw_c, Mapping):
                raise MappingError(f"{source}: command: expected a mapping")
            bad = set(raw_c) - {"message", "acceleration", "enable", "mode", "counter", "checksum", "constants"}
            if bad:
                raise MappingError(f"{source}: command.{sorted(bad)[0]}: unknown key")
            acc = raw_c.get("acceleration")
            if isinstance(acc, str):
                acc = {"signal": acc}
            if not isinstance(acc, Mapping) or "signal" not in acc:
                raise MappingError(f"{source}: command.acceleration: expected {{signal: NAME, scale: .., offset: ..}}")
            cks = raw_c.get("checksum")
            cks_sig, cks_alg = None, "crc8-sae-j1850"
            if isinstance(cks, str):
                cks_sig = cks
            elif isinstance(cks, Mapping):
                cks_sig = cks.get("signal")
                cks_alg = str(cks.get("algorithm", cks_alg))
                if cks_alg not in CHECKSUMS:
                    raise MappingError(f"{source}: command.checksum.algorithm: expected one of {list(CHECKSUMS)}")
            elif cks is not None:
                raise MappingError(f"{source}: command.checksum: expected a signal name or {{signal, algorithm}}")
            consts = raw_c.get("constants") or {}
            if not isinstance(consts, Mapping):
                raise MappingError(f"{source}: command.constants: expected a mapping")
            if "message" not in raw_c:
                raise MappingError(f"{source}: {key}.message: missing")
            command = CommandSpec(
                message=str(raw_c["message"]),
                acceleration=str(acc["signal"]),
                scale=_num(source, "command.acceleration.scale", acc.get("scale", 1.0), nonzero=True),
                offset=_num(source, "command.acceleration.offset", acc.get("offset", 0.0)),
                enable=raw_c.get("enable"),
                mode=raw_c.get("mode"),
                counter=raw_c.get("counter"),
                checksum=cks_sig,
                checksum_algorithm=cks_alg,
                constants={str(k): _num(source, f"command.constants.{k}", v) for k, v in consts.items()},
            )
        counters = d.get("counters") or {}
        if not isinstance(counters, Mapping):
            raise MappingError(f"{source}: counters: expected a mapping of message to signal")
        return cls(
            db, readings, command, {str(k): str(v) for k, v in counters.items()}, source=source, dbc_path=str(dbc_path)
        )

    def _message(self, name: str, key: str) -> Any:
        try:
            return self.db.get_message_by_name(name)
        except KeyError:
            raise MappingError(f"{self.source}: {key}: no message {name!r} in {self.dbc_path}") from None

    def _signal(self, msg: Any, name: str, key: str) -> Any:
        try:
            return msg.get_signal_by_name(name)
        except KeyError:
            raise MappingError(f"{self.source}: {key}: no signal {name!r} in message {msg.name}") from None

    def _validate(self) -> None:
        for spec in self.readings.values():
            m = self._message(spec.message, f"readings.{spec.kind}.message")
            for s in spec.signals:
                self._signal(m, s, f"readings.{spec.kind}.signals")
        for mname, sname in self.counters.items():
            self._signal(self._message(mname, f"counters.{mname}"), sname, f"counters.{mname}")
        c = self.command
        if c is None:
            return
        m = self._message(c.message, "command.message")
        self._signal(m, c.acceleration, "command.acceleration.signal")
        for k in ("enable", "mode", "counter", "checksum"):
            name = getattr(c, k)
            if name is not None:
                self._signal(m, name, f"command.{k}")
        for name in c.constants:
            self._signal(m, name, "command.constants")
        if c.checksum is not None:
            s = self._signal(m, c.checksum, "command.checksum")
            if s.length != 8 or s.start % 8 != 0 or s.scale != 1 or s.offset != 0:
                raise MappingError(
                    f"{self.source}: command.checksum: {c.checksum} must be a raw, byte-aligned 8-bit signal"
                )

    # -- properties ------------------------------------------------------------------------------------
    def frame_id_of(self, message: str) -> int:
        return int(self._message(message, "message").frame_id)

    @property
    def command_frame_id(self) -> int | None:
        return None if self.command is None else self.frame_id_of(self.command.message)

    @property
    def reading_messages(self) -> list[str]:
        return list(self._readings_by_msg)

    def knows(self, frame_id: int, is_extended: bool = False) -> bool:
        return (frame_id, is_extended) in self._by_id

    # -- decoding (can_proxy, actuation) ---------------------------------------------------------------
    def decode_readings(self, frame_id: int, data: bytes, is_extended: bool = False) -> dict[str, float] | None:
        """Readings carried by one frame (``{kind: value}``), None if the id is not a mapped reading message.

        Raises :class:`DecodeFailure` if the frame does not decode or a value is not finite.
        """
        key = (frame_id, is_extended, data if data.__class__ is bytes else bytes(data))
        hit = self._readings_memo.get(key)
        if hit is not None:
            return dict(hit)
        m = self._by_id.get((frame_id, is_extended))
        if m is None:
            return None
        specs = self._readings_by_msg.get(m.name)
        if not specs:
            return None
        sig = self._decode(m, data)
        out: dict[str, float] = {}
        for spec in specs:
            try:
                v = spec.to_cic([float(sig[s]) for s in spec.signals])
            except (KeyError, TypeError, ValueError) as exc:
                raise DecodeFailure(f"{m.name}: {exc}") from exc
            if not math.isfinite(v):
                raise DecodeFailure(f"{m.name}: {spec.kind} is not finite")
            out[spec.kind] = v
        _remember(self._readings_memo, key, dict(out))
        return out

    def decode_driver(
        self, frame_id: int, data: bytes, is_extended: bool = False
    ) -> tuple[bool | None, bool | None] | None:
        """The driver switches in a frame, ``(override, automation_enable)`` (None: not in this frame), or
        None if the frame carries neither; a cheap id check first, so actuation can see every frame.

        Raises :class:`DecodeFailure` as :meth:`decode_readings`.
        """
        if (frame_id, is_extended) not in self._driver_ids:
            return None
        r = self.decode_readings(frame_id, data, is_extended) or {}
        ov, en = r.get("driver_override"), r.get("automation_enable")
        return None if ov is None else ov >= 0.5, None if en is None else en >= 0.5

    def _decode(self, m: Any, data: bytes) -> dict[str, Any]:
        if len(data) < m.length:
            raise DecodeFailure(f"{m.name}: {len(data)} bytes, expected {m.length}")
        try:
            return dict(m.decode(bytes(data[: m.length]), decode_choices=False, scaling=True))
        except Exception as exc:  # cantools' DecodeError and friends
            raise DecodeFailure(f"{m.name}: {exc}") from exc

    def decode_command(self, frame_id: int, data: bytes, is_extended: bool = False) -> CommandFrame | None:
        """The acceleration request in a frame, None if the frame is not the command message."""
        c = self.command
        if c is None:
            return None
        key = (frame_id, is_extended, data if data.__class__ is bytes else bytes(data))
        hit = self._command_memo.get(key)
        if hit is not None:
            return hit  # frozen
        m = self._by_id.get((frame_id, is_extended))
        if m is None or m.name != c.message:
            return None
        sig = self._decode(m, data)
        ok = True
        if c.checksum is not None:
            i = self._byte_of(m, c.checksum)
            raw = bytes(data[: m.length])
            ok = checksum8(raw[:i] + raw[i + 1 :], c.checksum_algorithm) == raw[i]
        a = c.scale * float(sig[c.acceleration]) + c.offset
        if not math.isfinite(a):
            raise DecodeFailure(f"{m.name}: acceleration is not finite")
        frame = CommandFrame(
            acceleration=a,
            enable=bool(int(sig[c.enable])) if c.enable else True,
            mode=int(sig[c.mode]) if c.mode else 1,
            counter=int(sig[c.counter]) if c.counter else None,
            checksum_ok=ok,
        )
        _remember(self._command_memo, key, frame)
        return frame

    def _byte_of(self, m: Any, signal: str) -> int:
        key = (m.name, signal, "byte")
        v = self._signal_cache.get(key)
        if v is None:
            v = self._signal_cache[key] = int(m.get_signal_by_name(signal).start // 8)
        return v

    def _bits_of(self, m: Any, signal: str) -> int:
        key = (m.name, signal, "bits")
        v = self._signal_cache.get(key)
        if v is None:
            v = self._signal_cache[key] = int(m.get_signal_by_name(signal).length)
        return v

    # -- encoding (actuation, vehicle_sim) -------------------------------------------------------------
    @staticmethod
    def _clamp(sig: Any, value: float) -> float:
        lo = sig.minimum
        hi = sig.maximum
        if lo is None or hi is None:  # the raw range of the signal
            bits = sig.length
            rlo, rhi = (-(1 << (bits - 1)), (1 << (bits - 1)) - 1) if sig.is_signed else (0, (1 << bits) - 1)
            lo_p, hi_p = rlo * sig.scale + sig.offset, rhi * sig.scale + sig.offset
            lo = min(lo_p, hi_p) if lo is None else lo
            hi = max(lo_p, hi_p) if hi is None else hi
        return float(min(max(value, lo), hi))

    def _ranges(self, m: Any) -> tuple[tuple[str, float, float], ...]:
        """(signal, lowest, highest) of every signal of a message, computed once."""
        r = self._range_cache.get(m.name)
        if r is None:
            r = tuple((sg.name, self._clamp(sg, -math.inf), self._clamp(sg, math.inf)) for sg in m.signals)
            self._range_cache[m.name] = r
        return r

    def _plan(self, name: str) -> _EncodePlan:
        plan = self._plans.get(name)
        if plan is None:
            m = self._message(name, "message")
            cname = self.counters.get(name)
            plan = self._plans[name] = _EncodePlan(
                m,
                name,
                int(m.frame_id),
                self._ranges(m),
                (cname, 1 << m.get_signal_by_name(cname).length) if cname else None,
                # 0.0 and -0.0 are one key of the memo: only integer signals encode them alike
                not any(sg.conversion.is_float for sg in m.signals),
            )
        return plan

    def _encode(self, m: Any, values: Mapping[str, float]) -> bytes:
        return self._encode_plan(self._plan(m.name), values)

    def _encode_plan(self, plan: _EncodePlan, values: Mapping[str, float], *, remember: bool = True) -> bytes:
        """The frame of ``values`` (clamped to the signals' ranges), from the memo when these values were
        encoded before (``remember``: use the memo)."""
        full: dict[str, float] = {}
        get = values.get
        for name, lo, hi in plan.ranges:
            v = float(get(name, 0.0))
            if v - v != 0.0:  # NaN or infinite: 0, as if absent
                v = 0.0
            full[name] = lo if v < lo else (hi if v > hi else v)
        memo = remember and plan.memo
        if memo:
            key = (plan.name, tuple(full.values()))
            hit = self._encode_memo.get(key)
            if hit is not None:
                return hit
        # every value is clamped to its signal's range above: cantools' own range check (strict) would only
        # repeat it, at a third of the encoding's cost
        data = bytes(plan.message.encode(full, scaling=True, strict=False))
        if memo:
            _remember(self._encode_memo, key, data)
        return data

    def encode_command(
        self, acceleration: float, *, enable: bool, mode: int = 1, counter: int = 0
    ) -> tuple[int, bytes]:
        """The command frame ``(frame_id, data)``: acceleration in m/s^2, alive counter and checksum filled in."""
        c = self.command
        if c is None:
            raise MappingError(f"{self.source}: no command message in the mapping")
        plan = self._plan(c.message)
        m = plan.message
        values: dict[str, float] = dict(c.constants)
        values[c.acceleration] = (acceleration - c.offset) / c.scale
        if c.enable:
            values[c.enable] = 1.0 if enable else 0.0
        if c.mode:
            values[c.mode] = float(mode)
        if c.counter:
            values[c.counter] = float(counter % (1 << self._bits_of(m, c.counter)))
        if c.checksum:
            values[c.checksum] = 0.0
        # not remembered: the alive counter changes every frame and a controller's request is continuous, so
        # on a vehicle the memo would cost more than it saves
        data = bytearray(self._encode_plan(plan, values, remember=False))
        if c.checksum:
            i = self._byte_of(m, c.checksum)
            data[i] = checksum8(bytes(data[:i] + data[i + 1 :]), c.checksum_algorithm)
        return plan.frame_id, bytes(data)

    def encode_readings(self, values: Mapping[str, float], counter: int = 0) -> list[tuple[int, bytes]]:
        """Frames carrying the given readings (``{kind: cic value}``), one per message; for the vehicle side.

        Signals of a message that no given reading covers are 0; every signal of a multi-signal reading gets
        the same value (e.g. all four wheel speeds).  Alive counters in ``counters`` get ``counter``.
        """
        per_msg: dict[str, dict[str, float]] = {}
        readings = self.readings
        for kind, value in values.items():
            spec = readings.get(kind)
            if spec is None:
                continue
            d = per_msg.get(spec.message)
            if d is None:
                d = per_msg[spec.message] = {}
            raw = spec.to_dbc(value)
            for s in spec.signals:
                d[s] = raw
        out = []
        for name, sigvals in per_msg.items():
            plan = self._plan(name)
            alive = plan.counter
            if alive is not None:
                sigvals[alive[0]] = float(counter % alive[1])
            out.append((plan.frame_id, self._encode_plan(plan, sigvals)))
        return out

    def message_of(self, kind: str) -> str | None:
        spec = self.readings.get(kind)
        return None if spec is None else spec.message
