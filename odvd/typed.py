"""Typed access to a MessageSet's messages through the Protocols of :mod:`odvd.types`.

A :class:`~odvd.MessageSet` builds its protobuf classes at run time, so its methods return a bare
``Message``.  These accessors take a Protocol class of ``odvd.types`` (or of stubs that
``cic odvd stubs`` wrote for other .odvd files) in place of the message name and return the same run-time
instance, typed as that Protocol::

    from odvd import default_message_set, typed
    from odvd.types.cic import VehicleStatus

    ms = default_message_set()
    st = typed.new(ms, VehicleStatus, whoami="XC90", latitude=57.7)   # keyword arguments type-checked
    st.latitud                                                         # mypy: no attribute "latitud"
    again = typed.decode(ms, VehicleStatus, ms.encode(st))             # -> VehicleStatus

Why the casts are sound: the Protocol and the run-time class are generated from the same
:class:`~odvd.schema.MessageSpec`, one attribute per field with the Python type protobuf gives it, and the
tests check, for every message of the default set, that the Protocol's attributes are exactly the run-time
class's fields with the types of their values.  Each accessor looks the class up by the Protocol's
``ODVD_NAME``, so the instance it returns is of the run-time class of that very message.

Cost: one attribute read of the Protocol class (a dict look-up) and ``cast`` on top of the MessageSet
method it calls; messages are the MessageSet's own objects, never wrapped or copied.
"""

from __future__ import annotations

import operator
from collections.abc import Callable, Mapping
from typing import Any, ParamSpec, Protocol, TypeVar, cast

from google.protobuf.message import Message

from odvd.codec import Envelope
from odvd.errors import UnknownMessageError
from odvd.messages import MessageSet

__all__ = ["OdvdMessage", "as_message", "cls_of", "decode", "from_dict", "narrow", "new", "unpack"]


class OdvdMessage(Protocol):
    """What every generated Protocol has: the full ODVD name and the message id (class variables there)."""

    @property
    def ODVD_NAME(self) -> str: ...

    @property
    def ODVD_ID(self) -> int: ...


M = TypeVar("M", bound=OdvdMessage)
P = ParamSpec("P")

# The Protocol class is taken as ``Callable[P, M]``, not ``type[M]``: mypy refuses a Protocol class where
# ``type[...]`` is expected ("Only concrete class can be given"), but accepts it as a callable, whose
# parameters are the generated keyword-only ``__init__`` (so ``new`` checks field names and types).
# Mypy cannot see ``ODVD_NAME`` on a callable: :func:`_name` and :func:`_id` read the class variables.


_ODVD_NAME = operator.attrgetter("ODVD_NAME")
_ODVD_ID = operator.attrgetter("ODVD_ID")


def _name(kind: Callable[..., object]) -> str:
    """The full ODVD name a generated Protocol carries (``ODVD_NAME``)."""
    return str(_ODVD_NAME(kind))


def _id(kind: Callable[..., object]) -> int:
    """The message id a generated Protocol carries (``ODVD_ID``)."""
    return int(_ODVD_ID(kind))


def new(ms: MessageSet, kind: Callable[P, M], /, *args: P.args, **fields: P.kwargs) -> M:
    """``ms.new(_name(kind), **fields)``: a message; nested messages may be given as dicts."""
    if args:
        raise TypeError(f"{_name(kind)} takes keyword arguments only")
    return cast(M, ms.new(_name(kind), **fields))


def from_dict(ms: MessageSet, kind: Callable[..., M], data: Mapping[str, Any], /) -> M:
    """``ms.from_dict(_name(kind), data)``: a message from its dict/JSON form (bytes as hex)."""
    return cast(M, ms.from_dict(_name(kind), data))


def decode(ms: MessageSet, kind: Callable[..., M], payload: bytes, /) -> M:
    """``ms.decode(_name(kind), payload)``: libcluon's decoding; raises FrameError for a bad payload."""
    return cast(M, ms.decode(_name(kind), payload))


def unpack(ms: MessageSet, kind: Callable[..., M], env: Envelope, /) -> M:
    """The payload of an Envelope that carries ``kind``.

    Raises :class:`~odvd.UnknownMessageError` if the Envelope's dataType is not ``_id(kind)`` (the id
    in the .odvd file the stubs were generated from) and FrameError for a bad payload.
    """
    if env.data_type != _id(kind):
        name, want = _name(kind), _id(kind)
        raise UnknownMessageError(f"the Envelope carries dataType {env.data_type}, not {name} ({want})")
    return cast(M, ms.decode(_name(kind), env.payload))


def narrow(ms: MessageSet, kind: Callable[..., M], msg: Message, /) -> M:
    """A message that is typed ``Message`` (a session callback's, ``decode_frame``'s), checked to be ``kind``.

    Raises :class:`~odvd.UnknownMessageError` if it is another message (or not of this message set).
    """
    name = ms.name_of(msg)
    if name != _name(kind):
        raise UnknownMessageError(f"{name} is not {_name(kind)}")
    return cast(M, msg)


def cls_of(ms: MessageSet, kind: Callable[P, M], /) -> Callable[P, M]:
    """``ms.cls(_name(kind))``: the run-time class, typed as its constructor (keyword arguments checked)."""
    return cast(Callable[P, M], ms.cls(_name(kind)))


def as_message(msg: OdvdMessage, /) -> Message:
    """The typed message as the ``Message`` it is, for APIs that take one (``ms.encode``, ``OD4Session.send``).

    Without protobuf's type stubs ``Message`` is ``Any`` to mypy and a typed message passes as it is; this
    keeps code correct once the stubs are installed.
    """
    return cast(Message, msg)
