"""The wire layer: ODVD message sets, libcluon-compatible OD4 framing and Envelopes, sessions and recordings."""

from odvd.codec import (
    HEADER_SIZE,
    MAX_FRAME_SIZE,
    Envelope,
    TimeStamp,
    decode_envelope,
    decode_frame,
    encode_envelope,
    encode_frame,
    frame_extent,
    frame_payload,
    iter_frames,
    split_frames,
)
from odvd.errors import EncodeError, FrameError, OdvdError, PayloadError, UnknownMessageError, WireError
from odvd.messages import DEFAULT_ODVD_FILES, MessageSet, default_message_set, load_message_set
from odvd.schema import load_odvd, parse_odvd, to_proto

__all__ = [
    "DEFAULT_ODVD_FILES",
    "HEADER_SIZE",
    "MAX_FRAME_SIZE",
    "EncodeError",
    "Envelope",
    "FrameError",
    "MessageSet",
    "OdvdError",
    "PayloadError",
    "TimeStamp",
    "UnknownMessageError",
    "WireError",
    "decode_envelope",
    "decode_frame",
    "default_message_set",
    "encode_envelope",
    "encode_frame",
    "frame_extent",
    "frame_payload",
    "iter_frames",
    "load_message_set",
    "load_odvd",
    "parse_odvd",
    "split_frames",
    "to_proto",
]
