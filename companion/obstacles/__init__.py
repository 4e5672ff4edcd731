"""Obstacle feeds: the MQTT payload schema shared by every source and the companion (pure).

See :mod:`companion.obstacles.schema` for the format and its rules.
"""

from companion.obstacles.schema import (
    MAX_ID_CHARS,
    MAX_OBSTACLES,
    MAX_PAYLOAD_BYTES,
    SCHEMA_NAME,
    SCHEMA_VERSION,
    FeedObstacle,
    ObstacleFeed,
    ObstacleFeedError,
    PayloadError,
    PayloadProblem,
    decode_payload,
    encode_payload,
)

__all__ = [
    "MAX_ID_CHARS",
    "MAX_OBSTACLES",
    "MAX_PAYLOAD_BYTES",
    "SCHEMA_NAME",
    "SCHEMA_VERSION",
    "FeedObstacle",
    "ObstacleFeed",
    "ObstacleFeedError",
    "PayloadError",
    "PayloadProblem",
    "decode_payload",
    "encode_payload",
]
