"""MAVLink link layer, sans-IO: the codec on pymavlink's generated dialect, endpoint URLs.

Nothing in this package opens a socket, imports asyncio or reads a clock; the asyncio
transports that carry its bytes live in :mod:`companion.io`.
"""

from companion.link.codec import (
    DEFAULT_UNSIGNED_ALLOWED,
    DropReason,
    FieldValue,
    LinkError,
    LocalProtocolError,
    MavlinkCodec,
    MavMessage,
    RemoteProtocolError,
    RxStats,
    TxStats,
    UnsignedFrame,
    build_message,
    dialect,
    frame_length,
    message_names,
    signing_timestamp_from_unix,
)
from companion.link.endpoints import Endpoint, EndpointError, EndpointKind, parse_endpoint

__all__ = [
    "DEFAULT_UNSIGNED_ALLOWED",
    "DropReason",
    "Endpoint",
    "EndpointError",
    "EndpointKind",
    "FieldValue",
    "LinkError",
    "LocalProtocolError",
    "MavMessage",
    "MavlinkCodec",
    "RemoteProtocolError",
    "RxStats",
    "TxStats",
    "UnsignedFrame",
    "build_message",
    "dialect",
    "frame_length",
    "message_names",
    "parse_endpoint",
    "signing_timestamp_from_unix",
]
