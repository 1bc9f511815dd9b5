"""A kernel socket filter for OD4 datagrams: the dataTypes a session listens to reach it, the others never wake it.

Every service on a vehicle's LAN joins the same group and port, so the kernel hands each of them every
datagram: about 330 a second at one vehicle's traffic, and each one wakes the process (its event loop's
round trip, tens of µs in Python) even when the session then throws it away.  A classic BPF program
attached with ``SO_ATTACH_FILTER`` reads the Envelope's first field in the kernel and drops a frame whose
dataType the session has no callback for.

It drops only what it positively recognises: a datagram that is not laid out as libcluon writes a frame
(``0x0D 0xA4``, three length bytes, then the Envelope's field 1, ``dataType``, a zigzag varint of one or
two bytes: ids 0 to 8191) is passed up whole, so the session still counts a malformed one.  On a UDP socket
the program sees the datagram from its UDP header: the frame starts at byte 8.

Linux only; :func:`attach` returns False where the kernel refuses (the session then filters in Python, as
it always did).
"""

from __future__ import annotations

import ctypes
import socket
import sys
from collections.abc import Iterable

__all__ = ["MAX_TYPES", "MAX_TYPE_ID", "attach", "detach", "expressible", "program"]

SO_ATTACH_FILTER = getattr(socket, "SO_ATTACH_FILTER", 26)
SO_DETACH_FILTER = getattr(socket, "SO_DETACH_FILTER", 27)

# classic BPF opcodes (linux/filter.h)
_LD_B_ABS = 0x30
_LD_W_LEN = 0x80
_JEQ_K = 0x15
_JGE_K = 0x35
_JSET_K = 0x45
_JA = 0x05
_AND_K = 0x54
_LSH_K = 0x64
_OR_X = 0x4C
_TAX = 0x07
_RET_K = 0x06

_UDP = 8  # the UDP header, before the frame
_FRAME_MIN = 5 + 3  # header, the tag and a two-byte varint: shorter frames are passed up (and found bad there)
#: more dataTypes than one program's relative jumps (8 bits) reach: such a session is not filtered
MAX_TYPES = 200
#: the largest dataType whose zigzag varint fits in two bytes
MAX_TYPE_ID = (1 << 13) - 1

Insn = tuple[int, int, int, int]


def program(data_types: Iterable[int]) -> list[Insn]:
    """The filter (code, jt, jf, k) that passes frames of ``data_types`` and anything it does not recognise
    (no types: it drops every frame it recognises)."""
    ids = sorted(set(data_types))
    if not expressible(ids):
        raise ValueError(f"a filter takes up to {MAX_TYPES} dataTypes in 0..{MAX_TYPE_ID}, got {ids[:5]}...")
    head: list[Insn] = [
        (_LD_W_LEN, 0, 0, 0),
        (_JGE_K, 0, 0, _UDP + _FRAME_MIN),  # jf: PASS, patched below
        (_LD_B_ABS, 0, 0, _UDP),
        (_JEQ_K, 0, 0, 0x0D),
        (_LD_B_ABS, 0, 0, _UDP + 1),
        (_JEQ_K, 0, 0, 0xA4),
        (_LD_B_ABS, 0, 0, _UDP + 5),
        (_JEQ_K, 0, 0, 0x08),  # field 1 (dataType), varint
        (_LD_B_ABS, 0, 0, _UDP + 6),
        (_JSET_K, 1, 0, 0x80),  # a second byte follows
        (_JA, 0, 0, 6),  # one byte: A is the dataType
        (_AND_K, 0, 0, 0x7F),
        (_TAX, 0, 0, 0),
        (_LD_B_ABS, 0, 0, _UDP + 7),
        (_JSET_K, 0, 0, 0x80),  # jt: PASS (three bytes or more: not ours to judge)
        (_LSH_K, 0, 0, 7),
        (_OR_X, 0, 0, 0),
    ]
    compare = [(_JEQ_K, 0, 0, t << 1) for t in ids]  # libcluon writes dataType (int32) zigzag: 2t for t >= 0
    body = head + compare + [(_RET_K, 0, 0, 0)]  # DROP
    passed = len(body)
    body.append((_RET_K, 0, 0, 0xFFFFFFFF))  # PASS: the whole datagram

    def to_pass(i: int) -> int:
        return passed - i - 1

    out: list[Insn] = []
    for i, (code, jt, jf, k) in enumerate(body):
        if i == 1 or i in (3, 5, 7):  # a length or a byte that is not libcluon's: pass it up
            jt, jf = 0, to_pass(i)
        elif i == 14:
            jt, jf = to_pass(i), 0
        elif i >= len(head) and code == _JEQ_K:  # one of ours
            jt, jf = to_pass(i), 0
        out.append((code, jt, jf, k))
    return out


class _SockFilter(ctypes.Structure):
    _fields_ = [("code", ctypes.c_uint16), ("jt", ctypes.c_uint8), ("jf", ctypes.c_uint8), ("k", ctypes.c_uint32)]


class _SockFprog(ctypes.Structure):
    _fields_ = [("len", ctypes.c_uint16), ("filter", ctypes.POINTER(_SockFilter))]


def expressible(data_types: Iterable[int]) -> bool:
    """Whether one program can filter for exactly these dataTypes."""
    ids = set(data_types)
    return len(ids) <= MAX_TYPES and all(0 <= t <= MAX_TYPE_ID for t in ids)


def attach(sock: socket.socket, data_types: Iterable[int]) -> bool:
    """Attach (or replace) the filter for ``data_types`` on UDP socket ``sock``; False if the kernel refuses."""
    if not sys.platform.startswith("linux"):
        return False
    insns = program(data_types)
    arr = (_SockFilter * len(insns))(*(_SockFilter(*i) for i in insns))
    prog = _SockFprog(len(insns), ctypes.cast(arr, ctypes.POINTER(_SockFilter)))
    try:  # the kernel copies the program during the call: arr only has to live until it returns
        sock.setsockopt(socket.SOL_SOCKET, SO_ATTACH_FILTER, bytes(prog))
    except OSError:
        return False
    return True


def detach(sock: socket.socket) -> None:
    """Remove the filter: every datagram reaches the socket again."""
    try:
        sock.setsockopt(socket.SOL_SOCKET, SO_DETACH_FILTER, 0)
    except OSError:  # none attached
        pass
