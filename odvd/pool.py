"""Protobuf classes built at run time from ODVD specifications, in a private descriptor pool.

A message ``opendlv.proxy.GroundSpeedReading`` becomes the proto2 message ``opendlv_proxy_GroundSpeedReading``
(what ``cluon-msc --proto`` writes); ODVD defaults become proto2 defaults, so a field missing on the wire
reads as its ODVD default.  Each message also gets a *framed* twin: a cluon.data.Envelope whose
``serializedData`` is declared as that message, so one C parse reads an Envelope and its payload together.
No generated code is checked in.

These classes are the wire layer's parsers.  Every field is declared ``required``, so that ``IsInitialized()``
tells whether a message has every field present: then, and only for a message type whose fields are
declared in ascending id order with no ``char``, protobuf's serializer writes exactly what libcluon writes,
and :meth:`odvd.messages.MessageSet.encode` takes that fast path; otherwise it runs the compiled libcluon
encoder.

The descriptors are protobuf *editions* (2023), not proto2, for one reason: a proto2 parser takes a
``string`` field that is not UTF-8 and hands it out as ``bytes`` (``whoami=b'A\xffB'``), which no caller
expects.  Editions keep every proto2 behaviour the codec relies on (required fields via
``LEGACY_REQUIRED``, explicit presence, declared defaults, the same wire format) and add
``utf8_validation = VERIFY``: the C parser refuses such a string, and the message set turns that into a
FrameError.  (libcluon does not look at the bytes of a string; od4-wire.md §2.  For valid UTF-8 the bytes
are the same either way.)
"""

from __future__ import annotations

import functools
from collections.abc import Mapping
from typing import NamedTuple

from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
from google.protobuf.message import Message

from odvd.errors import OdvdError
from odvd.schema import MessageSpec, parse_odvd

__all__ = ["CLUON_ODVD", "ProtoClasses", "build_classes", "cluon_classes", "cluon_specs"]

#: libcluon's own messages (cluon-data.odvd), part of every message set.
CLUON_ODVD = """
message cluon.data.Envelope [id = 1] {
    int32 dataType [id = 1];
    bytes serializedData [id = 2];
    cluon.data.TimeStamp sent [id = 3];
    cluon.data.TimeStamp received [id = 4];
    cluon.data.TimeStamp sampleTimeStamp [id = 5];
    uint32 senderStamp [id = 6];
}
message cluon.data.PlayerCommand [id = 9] {
    uint8 command [id = 1]; // 0 = nothing, 1 = play, 2 = pause, 3 = seek, 4 = step
    float seekTo [id = 2];
}
message cluon.data.PlayerStatus [id = 10] {
    uint8 state [id = 1]; // 0 = unknown, 1 = loading file, 2 = playback
    uint32 numberOfEntries [id = 2];
    uint32 currentEntryForPlayback [id = 3];
}
message cluon.data.RecorderCommand [id = 11] {
    uint8 command [id = 1]; // 0 = nothing, 1 = record, 2 = stop
}
message cluon.data.TimeStamp [id = 12] {
    int32 seconds [id = 1];
    int32 microseconds [id = 2];
}
"""

_FDP = descriptor_pb2.FieldDescriptorProto
_FEATURES = descriptor_pb2.FeatureSet
_PROTO_TYPE = {
    "bool": _FDP.TYPE_BOOL,
    "float": _FDP.TYPE_FLOAT,
    "double": _FDP.TYPE_DOUBLE,
    "char": _FDP.TYPE_SINT32,
    "bytes": _FDP.TYPE_BYTES,
    "string": _FDP.TYPE_STRING,
    "int8": _FDP.TYPE_SINT32,
    "int16": _FDP.TYPE_SINT32,
    "int32": _FDP.TYPE_SINT32,
    "int64": _FDP.TYPE_SINT64,
    "uint8": _FDP.TYPE_UINT32,
    "uint16": _FDP.TYPE_UINT32,
    "uint32": _FDP.TYPE_UINT32,
    "uint64": _FDP.TYPE_UINT64,
}
_FRAMED_FIELDS = (
    (1, "dataType", _FDP.TYPE_SINT32, ""),
    (2, "serializedData", _FDP.TYPE_MESSAGE, "*"),
    (3, "sent", _FDP.TYPE_MESSAGE, "cluon_data_TimeStamp"),
    (4, "received", _FDP.TYPE_MESSAGE, "cluon_data_TimeStamp"),
    (5, "sampleTimeStamp", _FDP.TYPE_MESSAGE, "cluon_data_TimeStamp"),
    (6, "senderStamp", _FDP.TYPE_UINT32, ""),
)


class ProtoClasses(NamedTuple):
    """The protobuf classes of one message: the message itself, and the Envelope that carries it."""

    message: type[Message]
    framed: type[Message]


def _default_text(ftype: str, value: object) -> str:
    if ftype == "bool":
        return "true" if value else "false"
    return str(value)


def build_classes(specs: Mapping[str, MessageSpec]) -> dict[str, ProtoClasses]:
    """Protobuf classes of every message in ``specs`` (by full ODVD name), in one new descriptor pool.

    ``specs`` must hold every nested type (cluon.data.TimeStamp included, for the framed twins).
    Raises OdvdError naming the field of an unknown nested type, or when protobuf refuses the set.
    """
    fdp = descriptor_pb2.FileDescriptorProto(
        name="odvd_message_set.proto", syntax="editions", edition=descriptor_pb2.EDITION_2023
    )
    for m in specs.values():
        d = fdp.message_type.add(name=m.proto_name)
        for f in m.fields:
            # required (proto2's, in editions LEGACY_REQUIRED): IsInitialized() then says that every field is
            # present -- the condition under which protobuf's own serializer writes exactly libcluon's bytes
            # (odvd.messages uses it so)
            fd = d.field.add(name=f.name, number=f.id, label=_FDP.LABEL_OPTIONAL)
            fd.options.features.field_presence = _FEATURES.LEGACY_REQUIRED
            if f.type == "string":  # the parser refuses text that is not UTF-8 (proto2 would hand out bytes)
                fd.options.features.utf8_validation = _FEATURES.VERIFY
            if f.is_message:
                if f.type not in specs:
                    raise OdvdError(m.source, f.line, f"field {f.name} has unknown message type {f.type}")
                fd.type = _FDP.TYPE_MESSAGE
                fd.type_name = "." + specs[f.type].proto_name
            else:
                fd.type = _PROTO_TYPE[f.type]
                if f.default is not None:
                    fd.default_value = _default_text(f.type, f.default)
        env = fdp.message_type.add(name="_framed_" + m.proto_name)
        for number, name, ftype, type_name in _FRAMED_FIELDS:
            fe = env.field.add(name=name, number=number, type=ftype, label=_FDP.LABEL_OPTIONAL)
            if type_name:
                fe.type_name = "." + (m.proto_name if type_name == "*" else type_name)
    pool = descriptor_pool.DescriptorPool()
    try:
        pool.Add(fdp)
    except Exception as exc:  # a cycle of nested types, or something else protobuf rejects
        raise OdvdError("<message set>", 0, f"cannot build protobuf classes: {exc}") from exc
    out: dict[str, ProtoClasses] = {}
    for m in specs.values():
        desc = pool.FindMessageTypeByName(m.proto_name)
        framed = pool.FindMessageTypeByName("_framed_" + m.proto_name)
        out[m.name] = ProtoClasses(message_factory.GetMessageClass(desc), message_factory.GetMessageClass(framed))
    return out


@functools.cache
def cluon_specs() -> dict[str, MessageSpec]:
    """libcluon's cluon.data.* specifications, by name."""
    return {m.name: m for m in parse_odvd(CLUON_ODVD, "<cluon-data.odvd>").messages}


@functools.cache
def cluon_classes() -> dict[str, ProtoClasses]:
    """Protobuf classes of libcluon's cluon.data.* messages (the Envelope parser of :mod:`odvd.codec`)."""
    return build_classes(cluon_specs())
