"""A loaded message set: protobuf classes built at run time from .odvd files, and libcluon's payload codec.

Classes are built in a private ``DescriptorPool`` from the proto2 form that ``cluon-msc --proto`` gives
(``opendlv.proxy.GroundSpeedReading`` becomes ``opendlv_proxy_GroundSpeedReading``); ODVD defaults become
proto2 defaults, so a field that is missing on the wire reads as its ODVD default.  No generated code is
checked in.

Payloads are encoded by a function compiled per message type at load time: every field is written, in
.odvd declaration order, as libcluon's ToProtoVisitor does.  Payloads are decoded by protobuf's C parser
when that is exact, and otherwise by a first-value-wins decoder that follows libcluon (od4-wire.md §2).

Errors: every decoding entry point (:meth:`MessageSet.decode`, :meth:`MessageSet.unpack`,
:meth:`MessageSet.decode_frame`, and :mod:`odvd.typed` on top of them) raises :class:`~odvd.FrameError` for
a payload it cannot decode -- :class:`~odvd.PayloadError`, its subclass carrying the Envelope, where an
Envelope was decoded first (``decode_frame``) -- and nothing else.  That includes a ``string`` field whose
bytes are not UTF-8, in any occurrence of the field: libcluon copies a string's bytes as they are (a
``std::string``), but a Python ``str`` must be text, so this decoder refuses the payload rather than hand
out ``bytes`` where ``str`` is declared.  For valid UTF-8 the bytes and values are libcluon's.
"""

from __future__ import annotations

import functools
import keyword
import struct
from collections.abc import Callable, Iterable, Mapping
from pathlib import Path
from types import SimpleNamespace
from typing import Any

from google.protobuf.message import Message

from odvd.codec import (
    HEADER_SIZE,
    Envelope,
    TimeStamp,
    _lazy_envelope,
    _raw_envelope,
    canonical_payload,
    canonical_tail,
    decode_frame,
    frame_bytes,
    frame_now,
    frame_payload,
)
from odvd.errors import EncodeError, FrameError, OdvdError, PayloadError, UnknownMessageError
from odvd.pool import CLUON_ODVD, build_classes
from odvd.schema import MessageSpec, Specification, load_odvd, parse_odvd
from odvd.varint import read_uvarint, skip_field, uvarint, zigzag

_new_object = object.__new__

__all__ = ["MessageSet", "cluon_message_set", "default_message_set", "DEFAULT_ODVD_FILES"]

_HERE = Path(__file__).resolve().parent
#: The project's message set: the OpenDLV Standard Message Set subset and the cic extension.
DEFAULT_ODVD_FILES: tuple[Path, ...] = (_HERE / "opendlv-standard.odvd", _HERE / "cic.odvd")

#: Wire width in bits of each integer type; libcluon truncates a varint to this width before zigzag-decoding.
_INT_BITS = {
    "int8": 8,
    "int16": 16,
    "int32": 32,
    "int64": 64,
    "char": 8,
    "uint8": 8,
    "uint16": 16,
    "uint32": 32,
    "uint64": 64,
}
_SIGNED = {"int8", "int16", "int32", "int64"}
_NARROW = {"int8": (-128, 127), "int16": (-32768, 32767), "uint8": (0, 255), "uint16": (0, 65535), "char": (0, 255)}
_WIRE_TYPE = {"bool": 0, "float": 5, "double": 1, "bytes": 2, "string": 2}


def _wire_type(ftype: str) -> int:
    if ftype in _INT_BITS:
        return 0
    return _WIRE_TYPE.get(ftype, 2)


def _tag(fid: int, wt: int) -> bytes:
    return uvarint((fid << 3) | wt)


def _not_compiled(msg: Any) -> bytes:
    raise EncodeError("the encoder of this message type is not compiled yet")


class _Codec:
    """Encoder and decoder of one message type."""

    __slots__ = (
        "spec",
        "cls",
        "framed",
        "encode",
        "table",
        "narrow",
        "nested",
        "names",
        "defaults",
        "native",
        "checked",
        "in_range",
        "fields_plan",
        "fixed",
    )

    def __init__(self, spec: MessageSpec, cls: type[Message], framed: type[Message]) -> None:
        self.spec = spec
        self.cls = cls
        self.framed = framed  # an Envelope whose serializedData is declared as this message: one parse for both
        self.encode: Callable[[Any], bytes] = _not_compiled  # compiled once every codec exists (nested types)
        self.table: dict[int, tuple[str, str, int]] = {f.id: (f.name, f.type, _wire_type(f.type)) for f in spec.fields}
        self.narrow = tuple((f.name, *_NARROW[f.type]) for f in spec.fields if f.type in _NARROW)
        self.names = tuple(f.name for f in spec.fields)
        # protobuf serializes in field-number order and zigzags char (libcluon: plain varint): its bytes are
        # libcluon's only for messages declared in id order without char (nested types checked when built)
        ids = [f.id for f in spec.fields]
        self.native = ids == sorted(ids) and all(f.type != "char" for f in spec.fields)
        proto = cls()
        self.defaults: dict[str, Any] = {f.name: getattr(proto, f.name) for f in spec.fields}
        self.nested: tuple[tuple[str, _Codec], ...] = ()  # nested fields whose type has narrow integers
        self.checked = False  # has narrow integers, here or nested: decoding and encoding check their range
        self.in_range: Callable[[Any], bool] = _always  # compiled once every codec exists
        self.fields_plan: _FieldsPlan | None = None  # MessageSet.encode_fields' fast path (set once native is known)
        self.fixed = _fixed_layout(spec)  # set: a fixed-size layout, encoded by struct, decoded by a mask


#: Wire sizes of the field types whose value takes the same number of bytes whatever it is.
_FIXED_SIZE = {"float": 4, "double": 8, "bool": 1}


def _fixed_layout(spec: MessageSpec) -> tuple[bytes, bytes] | None:
    """(mask, expected) of the payload libcluon writes for a message type whose fields all have a fixed size
    (float, double, bool): ``byte & mask == expected`` for every byte of it holds for those bytes and for
    no other encoding (every tag in declaration order, once; a bool is 0 or 1).  None for other types."""
    if not all(f.type in _FIXED_SIZE for f in spec.fields):
        return None
    mask, want = bytearray(), bytearray()
    for f in spec.fields:
        tag = _tag(f.id, _wire_type(f.type))
        mask += b"\xff" * len(tag)
        want += tag
        if f.type == "bool":
            mask.append(0xFE)
            want.append(0)
        else:
            mask += bytes(_FIXED_SIZE[f.type])
            want += bytes(_FIXED_SIZE[f.type])
    if len(mask) >= 0x80:  # the fast path of decode_frame reads a one-byte payload length
        return None
    return bytes(mask), bytes(want)


#: decode_frame's check of one layout: (mask, expected, spans of the TimeStamps, size of the senderStamp)
_TailCheck = tuple[int, int, tuple[tuple[int, int], ...], int]
#: (dataType, frame size, payload start and end, the checks of the layouts seen at this size, parser)
_FastFrame = tuple[int, int, int, int, list[_TailCheck], Callable[[bytes], Message]]


def _always(msg: Any) -> bool:
    return True


#: (leading nested fields: name and tag; then every other field: name and the one Python type it must have)
_FieldsPlan = tuple[tuple[tuple[str, bytes], ...], tuple[tuple[str, type], ...]]
#: ODVD types whose value protobuf writes exactly as the compiled encoder does when it has this Python type
#: (float is not here: protobuf narrows a double that overflows float32 to inf, the encoder refuses it)
_EXACT_TYPE: dict[str, type] = {t: int for t in _INT_BITS if t != "char"} | {
    "bool": bool,
    "double": float,
    "string": str,
    "bytes": bytes,
}


def _fields_plan(codec: _Codec) -> _FieldsPlan | None:
    """How :meth:`MessageSet.encode_fields` may let protobuf write a native message type from field values:
    its leading nested fields given as bytes are copied in, and protobuf serializes the rest, which must all
    be scalars of a type in :data:`_EXACT_TYPE`.  None: not a native type, or one of another shape."""
    if not codec.native:
        return None
    fields = codec.spec.fields
    k = 0
    while k < len(fields) and fields[k].is_message:
        k += 1
    rest = []
    for f in fields[k:]:
        t = _EXACT_TYPE.get(f.type)
        if t is None:
            return None
        rest.append((f.name, t))
    return tuple((f.name, _tag(f.id, 2)) for f in fields[:k]), tuple(rest)


def _encode_planned(codec: _Codec, plan: _FieldsPlan, values: Mapping[str, Any]) -> bytes | None:
    """The payload of ``values`` by :func:`_fields_plan`, or None if they do not fit it (the caller then runs
    the compiled encoder, which decides as it always has)."""
    lead, rest = plan
    parts: list[bytes] = []
    for name, tag in lead:
        v = values[name]
        if v.__class__ is not bytes:
            return None
        parts += (tag, uvarint(len(v)), v)
    kwargs = {}
    for name, t in rest:
        v = values[name]
        if v.__class__ is not t:
            return None
        kwargs[name] = v
    try:
        msg = codec.cls(**kwargs)  # every field given, so every one is present and written
    except (ValueError, TypeError):  # out of the field's range, or text that is not UTF-8
        return None
    if codec.checked and not codec.in_range(msg):
        return None
    parts.append(msg.SerializePartialToString())  # partial: the leading nested fields are not in it
    return b"".join(parts)


def _compile_range_check(codec: _Codec) -> Callable[[Any], bool]:
    """``in_range(msg)`` as straight-line code: every narrow integer, here and in nested messages, in range."""
    ns: dict[str, Any] = {}
    terms = []
    for name, lo, hi in codec.narrow:
        attr = f"getattr(m, {name!r})" if keyword.iskeyword(name) else f"m.{name}"
        terms.append(f"{lo} <= {attr} <= {hi}")
    for i, (name, sub) in enumerate(codec.nested):
        ns[f"_c{i}"] = sub.in_range
        attr = f"getattr(m, {name!r})" if keyword.iskeyword(name) else f"m.{name}"
        terms.append(f"_c{i}({attr})")
    if not terms:
        return _always
    src = "def in_range(m):\n    return " + " and ".join(terms) + "\n"
    exec(compile(src, f"<odvd range check {codec.spec.name}>", "exec"), ns)
    fn: Callable[[Any], bool] = ns["in_range"]
    return fn


def _range_checker(ftype: str) -> Any:
    lo, hi = _NARROW[ftype]

    def check(v: int) -> int:
        if not lo <= v <= hi:
            raise EncodeError(f"value {v} is out of range for {ftype}")
        return v

    return check


def _len_prefixed(b: bytes) -> bytes:
    return uvarint(len(b)) + b


def _enc_string(s: str) -> bytes:
    b = s.encode("utf-8")
    return uvarint(len(b)) + b


def _compile_encoder(codec: _Codec, codecs: Mapping[str, _Codec]) -> Any:
    """Build ``encode(msg) -> bytes`` for one message type as straight-line code."""
    ns: dict[str, Any] = {
        "_uv": uvarint,
        "_zz": zigzag,
        "_s": _enc_string,
        "_lp": _len_prefixed,
        "_T": b"\x01",
        "_F": b"\x00",
    }
    parts: list[str] = []
    fixed_fmt: list[str] = []
    fixed_args: list[str] = []

    def flush_fixed() -> None:
        if fixed_fmt:
            name = f"_S{len(ns)}"
            ns[name] = struct.Struct("<" + "".join(fixed_fmt))
            parts.append(f"{name}.pack({', '.join(fixed_args)})")
            fixed_fmt.clear()
            fixed_args.clear()

    for f in codec.spec.fields:
        attr = f"getattr(m, {f.name!r})" if keyword.iskeyword(f.name) else f"m.{f.name}"
        tag = _tag(f.id, _wire_type(f.type))
        tname = f"_t{f.id}"
        ns[tname] = tag
        if f.type in ("float", "double"):
            fixed_fmt.append(f"{len(tag)}s" + ("f" if f.type == "float" else "d"))
            fixed_args.extend((tname, attr))
            continue
        flush_fixed()
        parts.append(tname)
        if f.type == "bool":
            parts.append(f"(_T if {attr} else _F)")
        elif f.type in _INT_BITS:
            value = attr
            if f.type in _NARROW:
                cname = f"_r{f.id}"
                ns[cname] = _range_checker(f.type)
                value = f"{cname}({value})"
            parts.append(f"_uv(_zz({value}))" if f.type in _SIGNED else f"_uv({value})")
        elif f.type == "string":
            parts.append(f"_s({attr})")
        elif f.type == "bytes":
            parts.append(f"_lp({attr})")
        else:  # a nested message, or its bytes already encoded (MessageSet.encode_fields)
            sub = f"_e{f.id}"
            ns[sub] = codecs[f.type]
            parts.append(f"_lp({attr} if {attr}.__class__ is bytes else {sub}.encode({attr}))")
    flush_fixed()
    if not parts:
        src = "def encode(m):\n    return b''\n"
    elif len(parts) == 1:
        src = f"def encode(m):\n    return {parts[0]}\n"
    else:
        src = "def encode(m):\n    return b''.join((" + ", ".join(parts) + ",))\n"
    exec(compile(src, f"<odvd encoder {codec.spec.name}>", "exec"), ns)
    return ns["encode"]


class MessageSet:
    """Messages from one or more .odvd specifications, addressed by full name or message id."""

    def __init__(self, specs: Iterable[Specification], *, include_cluon: bool = True) -> None:
        all_specs = list(specs)
        if include_cluon:
            all_specs.insert(0, parse_odvd(CLUON_ODVD, "<cluon-data.odvd>"))
        self._specs: dict[str, MessageSpec] = {}
        self._by_id: dict[int, MessageSpec] = {}
        for spec in all_specs:
            for m in spec.messages:
                if m.name in self._specs:
                    other = self._specs[m.name]
                    where = f"{other.source}:{other.line}"
                    raise OdvdError(m.source, m.line, f"message {m.name} is also defined in {where}")
                if m.id in self._by_id:
                    other = self._by_id[m.id]
                    where = f"{other.name} ({other.source})"
                    raise OdvdError(m.source, m.line, f"message id {m.id} is also used by {where}")
                self._specs[m.name] = m
                self._by_id[m.id] = m
        self._codecs = self._build_classes()
        self._by_cls: dict[type, _Codec] = {c.cls: c for c in self._codecs.values()}
        self._codec_by_id: dict[int, _Codec] = {c.spec.id: c for c in self._codecs.values()}
        for c in self._codecs.values():
            c.encode = _compile_encoder(c, self._codecs)
            c.nested = tuple(
                (f.name, self._codecs[f.type]) for f in c.spec.fields if f.is_message and self._has_narrow(f.type)
            )
            c.checked = bool(c.narrow or c.nested)
        for c in self._in_dependency_order():
            c.in_range = _compile_range_check(c)
        changed = True
        while changed:  # a message is native only if every nested type is
            changed = False
            for c in self._codecs.values():
                if c.native and any(f.is_message and not self._codecs[f.type].native for f in c.spec.fields):
                    c.native = False
                    changed = True
        for c in self._codecs.values():
            c.fields_plan = _fields_plan(c)
        #: decode_frame's fast path: the first 8 bytes of a frame (header, field 1, the tag of field 2) of a
        #: fixed-layout type -> see _FastFrame
        self._fast_frames: dict[bytes, _FastFrame] = {}

    def _in_dependency_order(self) -> list[_Codec]:
        """Every codec after the codecs of its nested types (the message graph has no cycles)."""
        out: list[_Codec] = []
        done: set[str] = set()

        def visit(name: str) -> None:
            if name in done:
                return
            done.add(name)
            for f in self._codecs[name].spec.fields:
                if f.is_message:
                    visit(f.type)
            out.append(self._codecs[name])

        for name in self._codecs:
            visit(name)
        return out

    def _has_narrow(self, name: str, seen: frozenset[str] = frozenset()) -> bool:
        codec = self._codecs[name]
        if codec.narrow:
            return True
        return any(
            self._has_narrow(f.type, seen | {name}) for f in codec.spec.fields if f.is_message and f.type not in seen
        )

    @classmethod
    def from_files(cls, paths: Iterable[str | Path]) -> MessageSet:
        return cls([load_odvd(p) for p in paths])

    def _build_classes(self) -> dict[str, _Codec]:
        classes = build_classes(self._specs)
        return {name: _Codec(m, *classes[name]) for name, m in self._specs.items()}

    # --- look-up --------------------------------------------------------------------------------
    @property
    def names(self) -> list[str]:
        return sorted(self._specs)

    def _codec(self, key: str | int | Message | type) -> _Codec:
        codec = self._by_cls.get(type(key))  # the hot path: a message instance
        if codec is not None:
            return codec
        try:
            if isinstance(key, str):
                return self._codecs[key]
            if isinstance(key, int):
                return self._codec_by_id[key]
            if isinstance(key, type):
                return self._by_cls[key]
            return self._by_cls[type(key)]
        except KeyError:
            raise UnknownMessageError(f"message {key!r} is not in this message set") from None

    def spec(self, key: str | int | Message | type) -> MessageSpec:
        return self._codec(key).spec

    def cls(self, key: str | int) -> type[Message]:
        return self._codec(key).cls

    def id_of(self, key: str | Message | type) -> int:
        return self._codec(key).spec.id

    def name_of(self, key: int | Message | type) -> str:
        return self._codec(key).spec.name

    def __contains__(self, key: object) -> bool:
        return key in self._specs or key in self._codec_by_id

    def new(self, name: str, **fields: Any) -> Message:
        """A message with the given fields; nested fields may be given as dicts."""
        return self.from_dict(name, fields)

    # --- payload codec ----------------------------------------------------------------------------
    def encode(self, msg: Message) -> bytes:
        """The message's payload bytes exactly as libcluon encodes them.

        With every field present (a message decoded from libcluon's bytes, or built with every field),
        protobuf's serializer writes those very bytes for most message types, 10x faster than the compiled
        encoder (see :mod:`odvd.pool`); a test checks that the two agree for every message type.
        """
        return self._encode(self._codec(msg), msg)

    def _encode(self, codec: _Codec, msg: Message) -> bytes:
        if codec.fixed is not None:  # one struct.pack beats protobuf's checks and serializer here
            return self._encode_compiled(codec, msg)
        if codec.native and msg.IsInitialized() and (not codec.checked or codec.in_range(msg)):
            msg.DiscardUnknownFields()  # libcluon skips unknown ids when it decodes: they never come back
            out: bytes = msg.SerializeToString()
            return out
        return self._encode_compiled(codec, msg)

    def _encode_compiled(self, codec: _Codec, msg: Message) -> bytes:
        try:
            return codec.encode(msg)
        except EncodeError:
            raise
        except (struct.error, OverflowError, TypeError, ValueError, UnicodeError) as exc:
            raise EncodeError(f"cannot encode {self.name_of(msg)}: {exc}") from exc

    def framed_now(
        self, msg: Message, sender_stamp: int = 0, sample: TimeStamp | None = None
    ) -> tuple[bytes, Envelope]:
        """The frame ``od4.send(msg, sampleTs, stamp)`` sends now, and its Envelope: what :meth:`frame` and
        :meth:`envelope` give, in one step (the send path of :class:`~odvd.session.OD4Session`)."""
        codec = self._by_cls.get(type(msg)) or self._codec(msg)
        return frame_now(codec.spec.id, self._encode(codec, msg), sender_stamp, sample)

    def decode(self, key: str | int, payload: bytes) -> Message:
        """Decode a payload as libcluon does: first value wins, missing fields keep ODVD defaults.

        Raises FrameError for a payload that does not decode, a string field that is not UTF-8 included."""
        return self._decode(self._codec(key), payload)

    def _decode(self, codec: _Codec, payload: bytes) -> Message:
        try:
            msg = codec.cls.FromString(payload)
        except Exception:  # protobuf refused it (DecodeError): libcluon's rules below say what is wrong
            return self._decode_first_wins(codec, payload, 0, len(payload))
        if msg.ByteSize() == len(payload) and (not codec.checked or codec.in_range(msg)):
            return msg
        return self._decode_first_wins(codec, payload, 0, len(payload))

    def _decode_first_wins(self, codec: _Codec, data: bytes, pos: int, end: int) -> Message:
        kwargs: dict[str, Any] = {}
        table = codec.table
        while pos < end:
            key, pos = read_uvarint(data, pos, end)
            fid, wt = key >> 3, key & 7
            if fid == 0:
                raise FrameError(f"field number 0 in {codec.spec.name}")
            entry = table.get(fid)
            if entry is None or entry[2] != wt:
                pos = skip_field(data, pos, end, wt)
                continue
            name, ftype, _ = entry
            if wt == 0:
                v, pos = read_uvarint(data, pos, end)
                if ftype == "bool":
                    value: Any = v != 0
                else:
                    bits = _INT_BITS[ftype]
                    v &= (1 << bits) - 1
                    value = (v >> 1) ^ -(v & 1) if ftype in _SIGNED else v
            elif wt == 5:
                if pos + 4 > end:
                    raise FrameError(f"truncated float in {codec.spec.name}")
                value = struct.unpack_from("<f", data, pos)[0]
                pos += 4
            elif wt == 1:
                if pos + 8 > end:
                    raise FrameError(f"truncated double in {codec.spec.name}")
                value = struct.unpack_from("<d", data, pos)[0]
                pos += 8
            else:
                n, pos = read_uvarint(data, pos, end)
                if pos + n > end:
                    raise FrameError(f"truncated field {name} in {codec.spec.name}")
                raw = data[pos : pos + n]
                pos += n
                if ftype == "string":
                    try:
                        value = raw.decode("utf-8")
                    except UnicodeDecodeError as exc:
                        raise FrameError(f"field {name} of {codec.spec.name} is not UTF-8") from exc
                elif ftype == "bytes":
                    value = bytes(raw)
                else:
                    sub = self._codecs[ftype]
                    value = self._decode_first_wins(sub, data, pos - n, pos)
            if name not in kwargs:
                kwargs[name] = value
        return codec.cls(**kwargs)

    def decode_frame(self, data: bytes) -> tuple[Envelope, Message | None]:
        """Decode an OD4 frame and its payload together: ``(envelope, message)``.

        The message is None for a dataType not in this set.  Raises FrameError for a bad frame, and
        PayloadError (a FrameError carrying the envelope) for a good Envelope with a bad payload.

        Fast paths, both exact (the tests hold them to the general path): a frame of a message type with
        fixed-size fields (the sensor readings), laid out as libcluon sends it, is recognised by its first 8
        bytes and checked in one operation against a mask of its layout (see :func:`canonical_tail`); then
        only its payload goes through protobuf, and the timestamps are read when they are used.  Any other
        frame in libcluon's layout has its Envelope and payload parsed in one protobuf call.
        """
        try:
            entry = self._fast_frames.get(data[:8])
        except TypeError:  # a bytearray: not hashable
            entry = None
        if entry is not None and len(data) == entry[1]:
            data_type, end, start, stop, checks, parse = entry
            bits = int.from_bytes(data, "little")
            for mask, want, spans, n in checks:  # the layouts seen at this size: most often just one
                if bits & mask == want:
                    env = _new_object(Envelope)  # _raw_envelope, inlined
                    env.data_type = data_type
                    env.payload = payload = data[start:stop]
                    env.sender_stamp = data[end - 1] if n == 1 else read_uvarint(data, end - n, end)[0] & 0xFFFFFFFF
                    env._sent = env._received = env._sample = env._pb = None
                    env._raw = data
                    env._spans = spans
                    return env, parse(payload)
        return self._decode_frame(data)

    def _decode_learned(self, data: bytes) -> tuple[Envelope, Message]:
        """decode_frame's fast path for a frame whose layout :meth:`_learn_layout` has just checked."""
        data_type, end, start, stop, checks, parse = self._fast_frames[bytes(data[:8])]
        _, _, spans, n = checks[0]
        stamp = read_uvarint(data, end - n, end)[0] & 0xFFFFFFFF
        payload = data[start:stop]
        return _raw_envelope(data, spans, data_type, payload, stamp), parse(payload)

    def _learn_layout(self, data: bytes, codec: _Codec, start: int, stop: int, end: int) -> bool:
        """Add this frame's layout to the fast path of :meth:`decode_frame`, if it is one the fast path
        takes (see there) and this frame passes its check; True if it was added."""
        fixed = codec.fixed
        if fixed is None or end != len(data) or start not in (9, 10) or data[start - 2] != 0x12:
            return False  # key data[:8] must fix the payload's start: a 1- or 2-byte dataType, a 1-byte length
        pmask, pwant = fixed
        if stop - start != len(pmask):
            return False
        tail = canonical_tail(data, stop, end)
        if tail is None:
            return False
        tmask, twant, spans, n = tail
        mask = int.from_bytes(b"\xff" * start + pmask + tmask, "little")
        want = int.from_bytes(bytes(data[:start]) + pwant + twant, "little")
        if int.from_bytes(data, "little") & mask != want:
            return False
        key = bytes(data[:8])
        entry = self._fast_frames.get(key)
        if entry is None:
            if len(self._fast_frames) >= 4096:  # a bound against a flood of odd layouts: start again
                self._fast_frames.clear()
            entry = self._fast_frames[key] = (codec.spec.id, end, start, stop, [], codec.cls.FromString)
        checks = entry[4]
        checks.insert(0, (mask, want, spans, n))  # the newest first: _decode_learned takes it from there
        del checks[8:]  # a bound: at one frame size, a handful of layouts (widths of the three varints)
        return True

    def _decode_frame(self, data: bytes) -> tuple[Envelope, Message | None]:
        head = canonical_payload(data)
        if head is not None:
            data_type, start, stop, end = head
            codec = self._codec_by_id.get(data_type)
            if codec is not None:
                if codec.fixed is not None and self._learn_layout(data, codec, start, stop, end):
                    return self._decode_learned(data)
                try:
                    e = codec.framed.FromString(data[HEADER_SIZE:end])
                except Exception:  # malformed: the general path below says what is wrong
                    e = None
                if e is not None and e.ByteSize() == end - HEADER_SIZE:
                    msg = e.serializedData
                    if not codec.checked or codec.in_range(msg):
                        return _lazy_envelope(e, e.dataType, data[start:stop], e.senderStamp), msg
        env = decode_frame(data)
        codec = self._codec_by_id.get(env.data_type)
        if codec is None:
            return env, None
        try:
            return env, self._decode(codec, env.payload)
        except FrameError as exc:
            raise PayloadError(str(exc), env) from exc

    def reframe(
        self,
        env: Envelope,
        msg: Message,
        *,
        sender_stamp: int | None = None,
        received: TimeStamp | None = None,
    ) -> bytes:
        """The OD4 frame of a message decoded by :meth:`decode_frame`, re-encoded as libcluon writes it (every
        field, in order, unknown ones gone), with the Envelope's senderStamp and received time replaced if
        given.  What a relay forwards: never the bytes it was sent, always its own encoding of what it read.

        When the frame was decoded in one parse and every field is present, protobuf re-serializes the whole
        Envelope in C (see :mod:`odvd.pool`); otherwise the compiled encoder writes the payload.
        """
        stamp = env.sender_stamp if sender_stamp is None else sender_stamp
        recv = env.received if received is None else received
        pb = env._pb
        codec = self._codec(msg)
        if (
            pb is not None
            and codec.native
            and type(pb) is codec.framed
            and pb.serializedData is msg
            and pb.IsInitialized()
            and (not codec.checked or codec.in_range(msg))
            and 0 <= stamp <= 0xFFFFFFFF
        ):
            pb.DiscardUnknownFields()  # libcluon skips unknown ids when it decodes: they never come back
            pb.senderStamp = stamp
            r = pb.received
            r.seconds, r.microseconds = recv
            env.sender_stamp = stamp
            env._received = recv
            return frame_bytes(pb.SerializeToString())
        return frame_payload(
            env.data_type, self.encode(msg), sender_stamp=stamp, sent=env.sent, received=recv, sample=env.sample
        )

    # --- envelopes --------------------------------------------------------------------------------
    def envelope(
        self,
        msg: Message,
        *,
        sender_stamp: int = 0,
        sent: TimeStamp | None = None,
        sample: TimeStamp | None = None,
    ) -> Envelope:
        """Wrap a message in an Envelope as ``od4.send(msg, sampleTs, stamp)`` does (sample defaults to sent)."""
        now = sent if sent is not None else TimeStamp.now()
        if sample is None or sample.is_zero():
            sample = now
        return Envelope(self.id_of(msg), self.encode(msg), now, TimeStamp(0, 0), sample, sender_stamp)

    def frame(
        self,
        msg: Message,
        *,
        sender_stamp: int = 0,
        sent: TimeStamp | None = None,
        sample: TimeStamp | None = None,
    ) -> bytes:
        """One OD4 frame carrying ``msg``, as ``od4.send(msg, sampleTs, stamp)`` sends it (sample defaults to sent)."""
        now = sent if sent is not None else TimeStamp.now()
        if sample is None or sample.is_zero():
            sample = now
        return frame_payload(self.id_of(msg), self.encode(msg), sender_stamp=sender_stamp, sent=now, sample=sample)

    def encode_fields(self, name: str, /, **fields: Any) -> bytes:
        """The payload of message ``name`` from field values, as libcluon encodes it.

        Fields not given take their ODVD default.  A nested-message field may be given as its payload
        bytes, already encoded (say, a VehicleStatus exactly as a vehicle encoded it, inside a
        NeighbourState): they are copied in as they are.  Unknown names raise EncodeError.
        """
        codec = self._codec(name)
        values = codec.defaults.copy()
        for key, value in fields.items():
            if key not in values:
                raise EncodeError(f"{codec.spec.name} has no field {key!r}")
            values[key] = value
        plan = codec.fields_plan
        if plan is not None:  # protobuf's serializer writes libcluon's bytes (see _fields_plan)
            fast = _encode_planned(codec, plan, values)
            if fast is not None:
                return fast
        try:
            return codec.encode(SimpleNamespace(**values))
        except EncodeError:
            raise
        except (struct.error, OverflowError, TypeError, ValueError, UnicodeError, AttributeError) as exc:
            raise EncodeError(f"cannot encode {codec.spec.name}: {exc}") from exc

    def unpack(self, env: Envelope) -> Message:
        """Decode an Envelope's payload by its dataType.  Raises UnknownMessageError, or PayloadError (a
        FrameError carrying the Envelope) for a payload that does not decode."""
        codec = self._codec(env.data_type)
        try:
            return self._decode(codec, env.payload)
        except FrameError as exc:
            raise PayloadError(str(exc), env) from exc

    # --- dict / JSON form -----------------------------------------------------------------------
    def to_dict(self, msg: Message) -> dict[str, Any]:
        """Every field of the message (defaults included), nested messages as dicts, bytes as hex."""
        codec = self._codec(msg)
        out: dict[str, Any] = {}
        for f in codec.spec.fields:
            v = getattr(msg, f.name)
            if f.is_message:
                out[f.name] = self.to_dict(v)
            elif f.type == "bytes":
                out[f.name] = v.hex()
            else:
                out[f.name] = v
        return out

    def from_dict(self, name: str, data: Mapping[str, Any]) -> Message:
        """Build a message from a dict (the inverse of :meth:`to_dict`).  Unknown keys raise EncodeError."""
        codec = self._codec(name)
        fields = {f.name: f for f in codec.spec.fields}
        kwargs: dict[str, Any] = {}
        for key, value in data.items():
            f = fields.get(key)
            if f is None:
                raise EncodeError(f"{codec.spec.name} has no field {key!r}")
            if f.is_message:
                kwargs[key] = value if isinstance(value, Message) else self.from_dict(f.type, value)
            elif f.type == "bytes" and isinstance(value, str):
                try:
                    kwargs[key] = bytes.fromhex(value)
                except ValueError as exc:
                    raise EncodeError(f"field {key} wants hex bytes: {exc}") from exc
            else:
                kwargs[key] = value
        try:
            return codec.cls(**kwargs)
        except (TypeError, ValueError) as exc:
            raise EncodeError(f"bad value for {codec.spec.name}: {exc}") from exc


@functools.cache
def cluon_message_set() -> MessageSet:
    """libcluon's cluon.data.* messages only."""
    return MessageSet([])


@functools.cache
def default_message_set() -> MessageSet:
    """The project's message set (OpenDLV Standard Message Set subset + cic extension + cluon.data)."""
    return MessageSet.from_files(DEFAULT_ODVD_FILES)


def load_message_set(paths: Iterable[str | Path] | None = None) -> MessageSet:
    """The message set of the given .odvd files, or the project's default one."""
    paths = list(paths or [])
    return MessageSet.from_files(paths) if paths else default_message_set()
