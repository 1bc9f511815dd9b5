""".rec recordings (what cluon-OD4toStdout writes: OD4 frames back to back, nothing else) and their CSV form.

Reading and writing go through the same frame codec as the multicast session.  :func:`to_csv_tables` gives
the files and columns of ``cluon-rec2csv``: one table per ``<message name>-<senderStamp>`` (the name as
declared, without the .odvd's package, as cluon-rec2csv does), ``;``-separated
with a ``;`` at the end of every line, timestamps first, nested messages flattened as ``outer.inner``,
strings and bytes base64 in double quotes, doubles as ``%.11g`` and floats as ``%.7g``.
"""

from __future__ import annotations

import base64
import logging
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path
from typing import IO, Any

from google.protobuf.message import Message

from odvd.codec import HEADER_SIZE, MAX_FRAME_SIZE, Envelope, decode_envelope, encode_frame, frame_extent
from odvd.errors import FrameError, UnknownMessageError
from odvd.messages import MessageSet
from odvd.schema import MessageSpec

__all__ = ["RecordingWriter", "read_recording", "sample_time_order", "to_csv_tables"]

log = logging.getLogger(__name__)

_CHUNK = 1 << 20


class RecordingWriter:
    """Appends Envelopes to a .rec file, each as one OD4 frame (``received`` as the receiver set it)."""

    def __init__(self, path: str | Path | IO[bytes]) -> None:
        if isinstance(path, (str, Path)):
            self._fh: IO[bytes] = open(path, "wb")  # noqa: SIM115 - closed in close()
            self._own = True
        else:
            self._fh = path
            self._own = False
        self.count = 0

    def write(self, env: Envelope) -> None:
        self._fh.write(encode_frame(env))
        self.count += 1

    def flush(self) -> None:
        self._fh.flush()

    def close(self) -> None:
        if self._own:
            self._fh.close()
        else:
            self._fh.flush()

    def __enter__(self) -> RecordingWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def read_recording(source: str | Path | IO[bytes], *, strict: bool = True) -> Iterator[Envelope]:
    """Envelopes of a .rec file in file order, read in chunks.

    A bad or cut-off frame raises FrameError (naming its byte offset) when ``strict``; otherwise reading
    stops there with a warning, as cluon-replay does with a file whose last write was interrupted.
    """
    fh: IO[bytes] = open(source, "rb") if isinstance(source, (str, Path)) else source  # noqa: SIM115
    name = getattr(fh, "name", "recording")
    try:
        buf = b""
        pos = 0  # start of the next frame in buf
        offset = 0  # file offset of buf[0]
        eof = False
        while True:
            if len(buf) - pos < HEADER_SIZE + MAX_FRAME_SIZE and not eof:
                more = fh.read(_CHUNK)
                eof = not more
                buf = buf[pos:] + more
                offset += pos
                pos = 0
            avail = len(buf) - pos
            if avail == 0:
                return
            if avail < HEADER_SIZE and not eof:
                continue
            try:
                size = frame_extent(buf, pos)
                if size is None:
                    if not eof:
                        continue
                    raise FrameError(f"cut-off OD4 frame: {avail} bytes left at the end")
                env = decode_envelope(buf[pos + HEADER_SIZE : pos + size])
            except FrameError as exc:
                if strict:
                    raise FrameError(f"{name} at byte {offset + pos}: {exc}") from exc
                log.warning("recording %s: stopped at byte %d: %s", name, offset + pos, exc)
                return
            yield env
            pos += size
    finally:
        if isinstance(source, (str, Path)):
            fh.close()


def sample_time_order(envelopes: Iterable[Envelope]) -> list[Envelope]:
    """Envelopes sorted by sampleTimeStamp, ties in file order (cluon-replay's multimap order)."""
    return sorted(envelopes, key=lambda e: e.sample.to_micros())


# --- CSV ------------------------------------------------------------------------------------------


def _columns(ms: MessageSet, spec: MessageSpec, prefix: str = "") -> list[str]:
    cols: list[str] = []
    for f in spec.fields:
        if f.is_message:
            cols += _columns(ms, ms.spec(f.type), f"{prefix}{f.name}.")
        else:
            cols.append(prefix + f.name)
    return cols


def _cells(ms: MessageSet, spec: MessageSpec, msg: Message) -> list[str]:
    out: list[str] = []
    for f in spec.fields:
        v: Any = getattr(msg, f.name)
        if f.is_message:
            out += _cells(ms, ms.spec(f.type), v)
        elif f.type == "double":
            out.append("%.11g" % v)
        elif f.type == "float":
            out.append("%.7g" % v)
        elif f.type == "bool":
            out.append("1" if v else "0")
        elif f.type == "string":
            out.append('"' + base64.b64encode(v.encode("utf-8")).decode("ascii") + '"')
        elif f.type == "bytes":
            out.append('"' + base64.b64encode(v).decode("ascii") + '"')
        else:
            out.append(str(v))
    return out


_TS_COLUMNS = [
    "sent.seconds",
    "sent.microseconds",
    "received.seconds",
    "received.microseconds",
    "sampleTimeStamp.seconds",
    "sampleTimeStamp.microseconds",
]


def to_csv_tables(
    envelopes: Iterable[Envelope],
    ms: MessageSet,
    *,
    on_skip: Callable[[Envelope, FrameError], None] | None = None,
) -> dict[str, str]:
    """``{file name: CSV text}`` as cluon-rec2csv writes them, rows in sample-time order.

    Envelopes of types not in ``ms`` are left out, as cluon-rec2csv does.  An envelope whose payload does not
    decode (malformed, or a string that is not UTF-8) is skipped: ``on_skip(envelope, error)`` is called for
    each one, or, without ``on_skip``, the first of each dataType is logged.
    """
    tables: dict[str, list[str]] = {}
    warned: set[int] = set()
    for env in sample_time_order(envelopes):
        try:
            spec = ms.spec(env.data_type)
            msg = ms.unpack(env)
        except UnknownMessageError:
            continue
        except FrameError as exc:
            if on_skip is not None:
                on_skip(env, exc)
            elif env.data_type not in warned:
                warned.add(env.data_type)
                log.warning("rec2csv: skipped an undecodable %d payload: %s", env.data_type, exc)
            continue
        name = f"{spec.declared_name or spec.name}-{env.sender_stamp}.csv"
        rows = tables.get(name)
        if rows is None:
            rows = tables[name] = [";".join(_TS_COLUMNS + _columns(ms, spec)) + ";\n"]
        ts = [
            env.sent.seconds,
            env.sent.microseconds,
            env.received.seconds,
            env.received.microseconds,
            env.sample.seconds,
            env.sample.microseconds,
        ]
        rows.append(";".join([str(t) for t in ts] + _cells(ms, spec, msg)) + ";\n")
    return {name: "".join(rows) for name, rows in tables.items()}
