"""The obstacle feed's MQTT payload: one JSON schema, defined here once (pure).

Theory of operation
-------------------
A source (the SITL world, a perception node, a traffic service) publishes snapshots of the
obstacles it knows; the companion decodes them and keeps them in its TTL store. One message
carries one whole snapshot::

    {"schema": "fpid-apfm/obstacles", "version": 1, "seq": 42, "t_s": 12.5,
     "frame": "LOCAL_NED", "source": "sim_bridge",
     "obstacles": [{"id": "pole-1", "position_ned_m": [10.0, 5.0, -3.0],
                    "velocity_ned_mps": [0.0, 0.0, 0.0], "radius_m": 0.5,
                    "half_height_m": 3.0, "ttl_s": 1.0}]}

* ``schema`` and ``version`` name the format; a receiver refuses anything else (a later,
  incompatible format gets a new version, never new meanings for old fields).
* ``seq`` counts the source's messages (0, 1, 2, ...; wall-clock free): a receiver detects
  gaps, duplicates and reordering from it. ``t_s`` is the source's own time of the snapshot
  (simulated time for the SITL, its clock for a real source), in seconds.
* ``frame`` ``LOCAL_NED``: positions are metres north, east, down of the autopilot's local
  origin (the one LOCAL_POSITION_NED uses). ``WGS84``: each obstacle gives
  ``position_wgs84`` = [latitude deg, longitude deg, altitude m above mean sea level, as
  MAV_FRAME_GLOBAL] instead, for real feeds that know nothing of the local origin; the
  receiver converts around its home point (flat earth, :mod:`companion.geo`).
  Velocities are always north, east, down in m/s.
* Each obstacle is a vertical capsule (the planner's model): the points within ``radius_m``
  of the vertical segment of half length ``half_height_m`` through the position (a sphere
  when it is 0). ``ttl_s``, when given, is how long the receiver may keep the obstacle
  after receiving it; when absent the receiver applies its own default.

Rules kept: unknown fields are errors (``extra="forbid"``), at every level; numbers are
finite (NaN and infinities, including overflowing literals such as ``1e400``, are refused)
and typed strictly (``"1.5"`` is not a number, ``true`` is not an integer); ids are unique
within a message, 1 to :data:`MAX_ID_CHARS` characters with no control characters; at most
:data:`MAX_OBSTACLES` obstacles; a raw payload over :data:`MAX_PAYLOAD_BYTES` is refused
before it is parsed. JSON nesting depth is bounded by the parser. Duplicate keys in one JSON
object: the last one wins (as in Python's ``json``).

:func:`decode_payload` turns bytes from outside into an :class:`ObstacleFeed` or raises
:class:`PayloadError` (``kind`` says why, for per-reason counters; ``reason`` says it in
words); nothing else escapes it for any input. :func:`encode_payload` is its inverse (compact
JSON, UTF-8, floats written so that they read back exactly) and raises :class:`PayloadError`
only when the encoded feed would exceed the size limit. With full-precision floats an
obstacle takes 150 to 250 bytes, so the size limit, not :data:`MAX_OBSTACLES`, is what caps
a typical feed (at about 4,000 to 7,000 obstacles); the count limit bounds the work of
decoding a feed of small obstacles.

:meth:`ObstacleFeed.from_obstacle_set` and :meth:`ObstacleFeed.to_obstacle_set` convert to
and from the planner's :class:`~companion.planner.types.ObstacleSet`.
"""

from __future__ import annotations

import enum
from typing import Annotated, Final, Literal, Self

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, Strict, ValidationError, model_validator

from companion.errors import CompanionError
from companion.geo import global_to_ned
from companion.planner.types import ObstacleSet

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

SCHEMA_NAME: Final = "fpid-apfm/obstacles"
SCHEMA_VERSION: Final = 1
#: Raw payloads longer than this are refused before parsing (1 MiB).
MAX_PAYLOAD_BYTES: Final = 1 << 20
MAX_OBSTACLES: Final = 10_000
MAX_ID_CHARS: Final = 64
#: Bounds that no sane feed reaches: they keep arithmetic on the values well-behaved.
MAX_ABS_POSITION_M: Final = 1.0e6
MAX_ABS_SPEED_MPS: Final = 1.0e3
MAX_RADIUS_M: Final = 1.0e3
MAX_HALF_HEIGHT_M: Final = 1.0e4
MAX_TTL_S: Final = 3600.0
MAX_SEQ: Final = (1 << 63) - 1
MAX_TIME_S: Final = 1.0e11
#: How many validation problems a PayloadError's reason lists at most.
_MAX_LISTED: Final = 5


class ObstacleFeedError(CompanionError):
    """Base of the obstacle feed's errors."""


class PayloadProblem(enum.StrEnum):
    """Why a payload was refused (one counter per value on the receiving side)."""

    TOO_LARGE = "too_large"  # over MAX_PAYLOAD_BYTES (raw, or once encoded)
    NOT_UTF8 = "not_utf8"
    NOT_JSON = "not_json"
    WRONG_SCHEMA = "wrong_schema"  # another format, or another version of this one
    INVALID = "invalid"  # JSON of this schema that breaks a rule (type, bound, extra field)
    UNUSABLE = "unusable"  # valid, but this receiver cannot use it (WGS84 with no home)


class PayloadError(ObstacleFeedError):
    """A payload (or a feed about to be encoded) breaks the schema.

    ``kind`` is the class of problem, ``reason`` the details (field, value, rule).
    """

    def __init__(self, kind: PayloadProblem, reason: str) -> None:
        self.kind = kind
        self.reason = reason
        super().__init__(f"{kind.value}: {reason}")


# Scalars are strict (no "1.5" for a number, no true for an integer, no 1.5 for an integer;
# an integer is a valid float); containers are not, so Python callers may pass lists.
_CONFIG = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False, validate_default=True)

Num = Annotated[float, Strict()]
Coord = Annotated[float, Strict(), Field(ge=-MAX_ABS_POSITION_M, le=MAX_ABS_POSITION_M)]
Speed = Annotated[float, Strict(), Field(ge=-MAX_ABS_SPEED_MPS, le=MAX_ABS_SPEED_MPS)]
Latitude = Annotated[float, Strict(), Field(ge=-90.0, le=90.0)]
Longitude = Annotated[float, Strict(), Field(ge=-180.0, le=180.0)]
AltitudeAmsl = Annotated[float, Strict(), Field(ge=-1.0e3, le=1.0e5)]
ObstacleId = Annotated[
    str,
    Strict(),
    Field(min_length=1, max_length=MAX_ID_CHARS, pattern=r"^[^\x00-\x1f\x7f-\x9f]+$"),
]


class FeedObstacle(BaseModel):
    """One obstacle of a feed: a vertical capsule (see the module notes)."""

    model_config = _CONFIG

    id: ObstacleId
    position_ned_m: tuple[Coord, Coord, Coord] | None = Field(
        None, description="segment centre, m north, east, down (frame LOCAL_NED)"
    )
    position_wgs84: tuple[Latitude, Longitude, AltitudeAmsl] | None = Field(
        None, description="segment centre: lat deg, lon deg, alt m AMSL (frame WGS84)"
    )
    velocity_ned_mps: tuple[Speed, Speed, Speed] = Field(
        (0.0, 0.0, 0.0), description="m/s north, east, down"
    )
    radius_m: Num = Field(gt=0.0, le=MAX_RADIUS_M, description="m")
    half_height_m: Num = Field(
        0.0, ge=0.0, le=MAX_HALF_HEIGHT_M, description="vertical half extent of the axis, m"
    )
    ttl_s: Num | None = Field(
        None, gt=0.0, le=MAX_TTL_S, description="keep this long after receipt, s"
    )

    @model_validator(mode="after")
    def _one_position(self) -> Self:
        if (self.position_ned_m is None) == (self.position_wgs84 is None):
            raise ValueError("exactly one of position_ned_m and position_wgs84 must be given")
        return self


class ObstacleFeed(BaseModel):
    """One message of the obstacle feed: a whole snapshot (see the module notes)."""

    model_config = ConfigDict(**_CONFIG, populate_by_name=True)

    schema_: Literal["fpid-apfm/obstacles"] = Field(alias="schema", description="format name")
    version: Annotated[int, Strict()] = Field(
        ge=SCHEMA_VERSION, le=SCHEMA_VERSION, description="format version"
    )
    seq: Annotated[int, Strict()] = Field(
        ge=0, le=MAX_SEQ, description="message counter of the source"
    )
    t_s: Num = Field(ge=0.0, le=MAX_TIME_S, description="source time of the snapshot, s")
    frame: Literal["LOCAL_NED", "WGS84"] = "LOCAL_NED"
    source: ObstacleId | None = Field(None, description="who published it")
    obstacles: tuple[FeedObstacle, ...] = Field(max_length=MAX_OBSTACLES)

    @model_validator(mode="after")
    def _consistent(self) -> Self:
        local = self.frame == "LOCAL_NED"
        for i, o in enumerate(self.obstacles):
            if local and o.position_ned_m is None:
                raise ValueError(f"obstacles.{i}: frame LOCAL_NED needs position_ned_m")
            if not local and o.position_wgs84 is None:
                raise ValueError(f"obstacles.{i}: frame WGS84 needs position_wgs84")
        if len({o.id for o in self.obstacles}) != len(self.obstacles):
            seen: set[str] = set()
            dup: set[str] = set()
            for o in self.obstacles:
                (dup if o.id in seen else seen).add(o.id)
            shown = ", ".join(repr(d) for d in sorted(dup)[:_MAX_LISTED])
            raise ValueError(f"obstacle ids must be unique, repeated: {shown}")
        return self

    # -- conversions -----------------------------------------------------------------------

    @classmethod
    def from_obstacle_set(
        cls,
        obstacles: ObstacleSet,
        *,
        seq: int,
        t_s: float,
        ttl_s: float | None = None,
        source: str | None = None,
    ) -> ObstacleFeed:
        """A LOCAL_NED feed of ``obstacles``; :class:`PayloadError` if a value breaks a rule."""
        centres = obstacles.center_ned_m.tolist()
        vels = obstacles.velocity_ned_mps.tolist()
        radii = obstacles.radius_m.tolist()
        hhs = obstacles.half_height_m.tolist()
        data = {
            "schema": SCHEMA_NAME,
            "version": SCHEMA_VERSION,
            "seq": seq,
            "t_s": float(t_s),
            "frame": "LOCAL_NED",
            "source": source,
            "obstacles": tuple(
                {
                    "id": oid,
                    "position_ned_m": tuple(c),
                    "velocity_ned_mps": tuple(v),
                    "radius_m": r,
                    "half_height_m": h,
                    "ttl_s": ttl_s,
                }
                for oid, c, v, r, h in zip(obstacles.ids, centres, vels, radii, hhs, strict=True)
            ),
        }
        try:
            return cls.model_validate(data)
        except ValidationError as exc:
            raise PayloadError(PayloadProblem.INVALID, _summary(exc)) from None

    def to_obstacle_set(
        self, *, home_wgs84: tuple[float, float, float] | None = None
    ) -> ObstacleSet:
        """The planner's view of this feed (LOCAL_NED).

        ``home_wgs84`` (lat deg, lon deg, alt m AMSL of the local origin) is needed for a
        WGS84 feed; without it such a feed raises :class:`PayloadError` (``UNUSABLE``).
        """
        obs = self.obstacles
        n = len(obs)
        if self.frame == "LOCAL_NED":
            centres = [o.position_ned_m for o in obs]
        else:
            if home_wgs84 is None:
                raise PayloadError(
                    PayloadProblem.UNUSABLE, "frame WGS84 needs a home point to convert from"
                )
            lat0, lon0, alt0 = home_wgs84
            centres = []
            for o in obs:
                lat, lon, alt = o.position_wgs84 or (lat0, lon0, alt0)
                centres.append(global_to_ned(lat, lon, alt, lat0, lon0, alt0))
        return ObstacleSet(
            tuple(o.id for o in obs),
            np.array(centres, dtype=np.float64).reshape(n, 3),
            np.array([o.velocity_ned_mps for o in obs], dtype=np.float64).reshape(n, 3),
            np.array([o.radius_m for o in obs], dtype=np.float64).reshape(n),
            np.array([o.half_height_m for o in obs], dtype=np.float64).reshape(n),
        )


def encode_payload(feed: ObstacleFeed) -> bytes:
    """``feed`` as compact UTF-8 JSON; :class:`PayloadError` (``TOO_LARGE``) over the limit."""
    if not isinstance(feed, ObstacleFeed):
        raise TypeError(f"encode_payload takes an ObstacleFeed, not {type(feed).__name__}")
    raw = feed.model_dump_json(by_alias=True, exclude_none=True).encode()
    if len(raw) > MAX_PAYLOAD_BYTES:
        raise PayloadError(
            PayloadProblem.TOO_LARGE,
            f"encoded feed is {len(raw)} bytes, over the {MAX_PAYLOAD_BYTES}-byte limit "
            f"({len(feed.obstacles)} obstacles)",
        )
    return raw


def decode_payload(raw: bytes | bytearray | memoryview) -> ObstacleFeed:
    """The feed in ``raw``, or :class:`PayloadError` saying why not (for any input bytes)."""
    if not isinstance(raw, bytes | bytearray | memoryview):
        raise TypeError(f"decode_payload takes bytes, not {type(raw).__name__}")
    size = raw.nbytes if isinstance(raw, memoryview) else len(raw)
    if size > MAX_PAYLOAD_BYTES:
        raise PayloadError(
            PayloadProblem.TOO_LARGE, f"{size} bytes, over the {MAX_PAYLOAD_BYTES}-byte limit"
        )
    try:
        text = bytes(raw).decode("utf-8")
    except UnicodeDecodeError as exc:
        raise PayloadError(PayloadProblem.NOT_UTF8, f"{exc.reason} at byte {exc.start}") from None
    try:
        return ObstacleFeed.model_validate_json(text)
    except ValidationError as exc:
        raise _classify(exc) from None


def _classify(exc: ValidationError) -> PayloadError:
    errors = exc.errors()
    first = errors[0] if errors else None
    if first is not None and first["type"] == "json_invalid":
        return PayloadError(PayloadProblem.NOT_JSON, str(first["msg"]))
    if first is not None and first["type"] == "model_type":
        return PayloadError(PayloadProblem.WRONG_SCHEMA, "not a JSON object")
    for err in errors:
        if err["loc"] in (("schema",), ("version",)):
            shown = "missing" if err["type"] == "missing" else repr(err.get("input"))[:60]
            return PayloadError(
                PayloadProblem.WRONG_SCHEMA,
                f"{err['loc'][0]} = {shown}: expected {SCHEMA_NAME!r} version {SCHEMA_VERSION}",
            )
    return PayloadError(PayloadProblem.INVALID, _summary(exc))


def _summary(exc: ValidationError) -> str:
    """``field.path = value: rule`` per problem (model-level rules without the input)."""
    lines: list[str] = []
    for err in exc.errors():
        loc = ".".join(str(p) for p in err["loc"])
        msg = str(err["msg"]).removeprefix("Value error, ")
        if err["type"] in ("value_error", "missing"):
            lines.append(f"{loc}: {msg}" if loc else msg)
        else:
            shown = repr(err.get("input"))
            shown = shown if len(shown) <= 40 else shown[:37] + "..."
            lines.append(f"{loc} = {shown}: {msg}")
    more = len(lines) - _MAX_LISTED
    shown = "; ".join(lines[:_MAX_LISTED])
    return shown + (f"; and {more} more" if more > 0 else "")
