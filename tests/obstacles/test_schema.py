"""The obstacle feed payload schema: rules, conversions, round trips and fuzzing."""

from __future__ import annotations

import json
import math
from typing import Any

import numpy as np
import pytest
from hypothesis import example, given
from hypothesis import strategies as st

from companion.errors import CompanionError
from companion.geo import ned_to_global
from companion.obstacles import (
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
from companion.planner.types import ObstacleSet

# The README's example, verbatim.
EXAMPLE = b"""{
  "schema": "fpid-apfm/obstacles",
  "version": 1,
  "seq": 42,
  "t_s": 12.5,
  "frame": "LOCAL_NED",
  "source": "sim_bridge",
  "obstacles": [
    {"id": "pole-1", "position_ned_m": [10.0, 5.0, -3.0], "velocity_ned_mps": [0.0, 0.0, 0.0],
     "radius_m": 0.5, "half_height_m": 3.0, "ttl_s": 1.0},
    {"id": "drone-2", "position_ned_m": [-4.2, 7.9, -12.0], "velocity_ned_mps": [1.5, -0.5, 0.0],
     "radius_m": 0.8}
  ]
}"""

HOME = (47.397742, 8.545594, 488.0)


def header(**over: Any) -> dict[str, Any]:
    d = {"schema": SCHEMA_NAME, "version": SCHEMA_VERSION, "seq": 1, "t_s": 0.0, "obstacles": []}
    d.update(over)
    return d


def obstacle(**over: Any) -> dict[str, Any]:
    d = {"id": "a", "position_ned_m": [1.0, 2.0, -3.0], "radius_m": 1.0}
    d.update(over)
    return d


def raw(d: object) -> bytes:
    return json.dumps(d).encode()


def refused(payload: bytes | bytearray | memoryview) -> PayloadError:
    with pytest.raises(PayloadError) as info:
        decode_payload(payload)
    return info.value


# -- the example and the basics ------------------------------------------------------------


def test_the_readme_example_decodes_with_defaults_filled_in():
    feed = decode_payload(EXAMPLE)
    assert (feed.seq, feed.t_s, feed.frame, feed.source) == (42, 12.5, "LOCAL_NED", "sim_bridge")
    pole, drone = feed.obstacles
    assert pole.position_ned_m == (10.0, 5.0, -3.0)
    assert (pole.radius_m, pole.half_height_m, pole.ttl_s) == (0.5, 3.0, 1.0)
    assert drone.half_height_m == 0.0
    assert drone.ttl_s is None
    assert drone.velocity_ned_mps == (1.5, -0.5, 0.0)


def test_encoding_is_compact_utf8_json_with_the_tag_first_and_no_nulls():
    feed = decode_payload(EXAMPLE)
    out = encode_payload(feed)
    assert out.startswith(b'{"schema":"fpid-apfm/obstacles","version":1,')
    assert b" " not in out
    assert b"null" not in out
    assert decode_payload(out) == feed


def test_unicode_ids_are_written_as_utf8_and_read_back():
    feed = decode_payload(raw(header(obstacles=[obstacle(id="Baum-ä-木")])))
    out = encode_payload(feed)
    assert "Baum-ä-木".encode() in out
    assert decode_payload(out).obstacles[0].id == "Baum-ä-木"


def test_the_errors_belong_to_the_companion_hierarchy():
    assert issubclass(PayloadError, ObstacleFeedError)
    assert issubclass(ObstacleFeedError, CompanionError)
    err = refused(b"{")
    assert err.kind is PayloadProblem.NOT_JSON
    assert str(err).startswith("not_json: ")


def test_bytearray_and_memoryview_are_accepted_other_types_are_misuse():
    assert decode_payload(bytearray(EXAMPLE)).seq == 42
    assert decode_payload(memoryview(EXAMPLE)).seq == 42
    with pytest.raises(TypeError):
        decode_payload(EXAMPLE.decode())  # type: ignore[arg-type]
    with pytest.raises(TypeError):
        encode_payload({"seq": 1})  # type: ignore[arg-type]


# -- what is refused, and why ---------------------------------------------------------------


def test_size_is_checked_before_parsing_and_the_limit_itself_is_allowed():
    body = raw(header())
    at_limit = body + b" " * (MAX_PAYLOAD_BYTES - len(body))
    assert len(at_limit) == MAX_PAYLOAD_BYTES
    assert decode_payload(at_limit).seq == 1
    err = refused(at_limit + b" ")
    assert err.kind is PayloadProblem.TOO_LARGE
    # not even looked at: garbage of the same size says "too large", not "not JSON"
    assert refused(b"\xff" * (MAX_PAYLOAD_BYTES + 1)).kind is PayloadProblem.TOO_LARGE


@pytest.mark.parametrize(
    ("payload", "kind"),
    [
        (b"", PayloadProblem.NOT_JSON),
        (b"\xff\xfe{}", PayloadProblem.NOT_UTF8),
        (b'{"schema": "fpid-apfm/obstacles", "id": "\xe9"}', PayloadProblem.NOT_UTF8),
        (b"not json", PayloadProblem.NOT_JSON),
        (b'{"seq": 1,', PayloadProblem.NOT_JSON),
        (b"[" * 100_000, PayloadProblem.NOT_JSON),  # nesting depth is bounded by the parser
        (b'{"a":' * 50_000 + b"1" + b"}" * 50_000, PayloadProblem.NOT_JSON),
        (b"[]", PayloadProblem.WRONG_SCHEMA),
        (b"42", PayloadProblem.WRONG_SCHEMA),
        (b'"fpid-apfm/obstacles"', PayloadProblem.WRONG_SCHEMA),
        (b"{}", PayloadProblem.WRONG_SCHEMA),
        (b'{"hello": "world"}', PayloadProblem.WRONG_SCHEMA),
    ],
)
def test_malformed_payloads_are_refused_with_their_kind(payload, kind):
    assert refused(payload).kind is kind


@pytest.mark.parametrize(
    ("change", "needle"),
    [
        ({"schema": "other/obstacles"}, "schema = 'other/obstacles'"),
        ({"version": 2}, "version = 2"),
        ({"version": "1"}, "version = '1'"),
        ({"version": True}, "version = True"),
        ({"version": 1.0}, "version = 1.0"),
    ],
)
def test_another_format_or_version_is_the_wrong_schema(change, needle):
    err = refused(raw(header(**change)))
    assert err.kind is PayloadProblem.WRONG_SCHEMA
    assert needle in err.reason


def test_the_tag_is_required_in_a_message():
    for key in ("schema", "version"):
        d = header()
        del d[key]
        err = refused(raw(d))
        assert err.kind is PayloadProblem.WRONG_SCHEMA
        assert f"{key} = missing" in err.reason


@pytest.mark.parametrize(
    ("literal", "field"),
    [(b"NaN", "t_s"), (b"Infinity", "t_s"), (b"-Infinity", "t_s"), (b"1e400", "t_s")],
)
def test_non_finite_numbers_are_refused_even_as_json_extensions(literal, field):
    payload = raw(header()).replace(b'"t_s": 0.0', b'"t_s": ' + literal)
    err = refused(payload)
    assert err.kind in (PayloadProblem.INVALID, PayloadProblem.NOT_JSON)
    if err.kind is PayloadProblem.INVALID:
        assert field in err.reason


def test_non_finite_coordinates_are_refused():
    payload = raw(header(obstacles=[obstacle()])).replace(b"-3.0", b"NaN")
    err = refused(payload)
    assert err.kind is PayloadProblem.INVALID
    assert "obstacles.0.position_ned_m.2" in err.reason


@pytest.mark.parametrize(
    ("d", "where"),
    [
        (header(seq=-1), "seq"),
        (header(seq=1.0), "seq"),
        (header(seq=True), "seq"),
        (header(seq="1"), "seq"),
        (header(seq=2**63), "seq"),
        (header(t_s=-0.5), "t_s"),
        (header(t_s="0"), "t_s"),
        (header(frame="local_ned"), "frame"),
        (header(frame="BODY_FRD"), "frame"),
        (header(source=""), "source"),
        (header(extra=1), "extra"),
        (header(obstacles={"a": 1}), "obstacles"),
        (header(obstacles=[obstacle(radius_m=0.0)]), "obstacles.0.radius_m"),
        (header(obstacles=[obstacle(radius_m=-1.0)]), "obstacles.0.radius_m"),
        (header(obstacles=[obstacle(radius_m=1001.0)]), "obstacles.0.radius_m"),
        (header(obstacles=[obstacle(radius_m="1")]), "obstacles.0.radius_m"),
        (header(obstacles=[obstacle(half_height_m=-0.1)]), "obstacles.0.half_height_m"),
        (header(obstacles=[obstacle(ttl_s=0.0)]), "obstacles.0.ttl_s"),
        (header(obstacles=[obstacle(ttl_s=4000.0)]), "obstacles.0.ttl_s"),
        (header(obstacles=[obstacle(id="")]), "obstacles.0.id"),
        (header(obstacles=[obstacle(id="x" * (MAX_ID_CHARS + 1))]), "obstacles.0.id"),
        (header(obstacles=[obstacle(id="tab\there")]), "obstacles.0.id"),
        (header(obstacles=[obstacle(id="c1\x85")]), "obstacles.0.id"),
        (header(obstacles=[obstacle(id=7)]), "obstacles.0.id"),
        (header(obstacles=[obstacle(position_ned_m=[1.0, 2.0])]), "position_ned_m"),
        (header(obstacles=[obstacle(position_ned_m=[1.0, 2.0, 3.0, 4.0])]), "position_ned_m"),
        (header(obstacles=[obstacle(position_ned_m=[2e6, 0.0, 0.0])]), "position_ned_m.0"),
        (header(obstacles=[obstacle(velocity_ned_mps=[0.0, 1e4, 0.0])]), "velocity_ned_mps.1"),
        (header(obstacles=[obstacle(colour="red")]), "obstacles.0.colour"),
        (header(obstacles=[obstacle(position_ned_m=None)]), "exactly one of"),
        (header(obstacles=[obstacle(position_wgs84=[47.0, 8.0, 500.0])]), "exactly one of"),
        (header(obstacles=[obstacle(), obstacle(), obstacle(id="b")]), "repeated: 'a'"),
        (header(frame="WGS84", obstacles=[obstacle()]), "frame WGS84 needs position_wgs84"),
        (
            header(obstacles=[{"id": "g", "position_wgs84": [47.0, 8.0, 500.0], "radius_m": 1}]),
            "frame LOCAL_NED needs position_ned_m",
        ),
        (
            header(
                frame="WGS84",
                obstacles=[{"id": "g", "position_wgs84": [91.0, 8.0, 500.0], "radius_m": 1}],
            ),
            "position_wgs84.0",
        ),
    ],
)
def test_rule_breaking_feeds_are_invalid_and_the_reason_names_the_field(d, where):
    err = refused(raw(d))
    assert err.kind is PayloadProblem.INVALID, err
    assert where in err.reason


def test_the_obstacle_count_is_bounded():
    ok = [{"id": str(i), "position_ned_m": [0, 0, 0], "radius_m": 1} for i in range(MAX_OBSTACLES)]
    payload = json.dumps(header(obstacles=ok), separators=(",", ":")).encode()
    assert len(payload) <= MAX_PAYLOAD_BYTES
    assert len(decode_payload(payload).obstacles) == MAX_OBSTACLES
    over = [*ok, {"id": "one-more", "position_ned_m": [0, 0, 0], "radius_m": 1}]
    err = refused(json.dumps(header(obstacles=over), separators=(",", ":")).encode())
    assert err.kind is PayloadProblem.INVALID
    assert f"at most {MAX_OBSTACLES}" in err.reason


def test_many_problems_are_summarised_not_listed_without_end():
    bad = [obstacle(id=str(i), radius_m=-1.0) for i in range(50)]
    err = refused(raw(header(obstacles=bad)))
    assert err.kind is PayloadProblem.INVALID
    assert "and 45 more" in err.reason
    assert len(err.reason) < 1000


# -- conversions ----------------------------------------------------------------------------


def sample_set() -> ObstacleSet:
    return ObstacleSet.from_lists(
        ["pole", "ball", "drone"],
        [(10.0, 5.0, -3.0), (-2.5, 0.125, -8.0), (1e-3, -7.0, -20.0)],
        [0.5, 1.25, 0.3],
        [(0.0, 0.0, 0.0), (0.0, 0.0, 0.0), (3.0, -1.0, 0.5)],
        [3.0, 0.0, 0.1],
    )


def test_obstacle_set_round_trip_through_bytes():
    s = sample_set()
    feed = ObstacleFeed.from_obstacle_set(s, seq=7, t_s=3.25, ttl_s=1.5, source="test")
    assert (feed.seq, feed.t_s, feed.frame, feed.source) == (7, 3.25, "LOCAL_NED", "test")
    assert all(o.ttl_s == 1.5 for o in feed.obstacles)
    back = decode_payload(encode_payload(feed)).to_obstacle_set()
    assert back.ids == s.ids
    for name in ("center_ned_m", "velocity_ned_mps", "radius_m", "half_height_m"):
        np.testing.assert_array_equal(getattr(back, name), getattr(s, name))


def test_an_empty_set_is_a_valid_feed():
    feed = ObstacleFeed.from_obstacle_set(ObstacleSet.empty(), seq=0, t_s=0.0)
    back = decode_payload(encode_payload(feed)).to_obstacle_set()
    assert back.count == 0
    assert back.center_ned_m.shape == (0, 3)


def test_a_set_that_breaks_the_rules_raises_payload_error_when_converted():
    s = sample_set()
    s.center_ned_m[1, 0] = math.nan
    with pytest.raises(PayloadError) as info:
        ObstacleFeed.from_obstacle_set(s, seq=0, t_s=0.0)
    assert info.value.kind is PayloadProblem.INVALID
    assert "obstacles.1.position_ned_m.0" in info.value.reason
    with pytest.raises(PayloadError):
        ObstacleFeed.from_obstacle_set(sample_set(), seq=-1, t_s=0.0)


def test_wgs84_feeds_convert_around_the_receivers_home():
    targets = [(120.0, -35.0, -15.0), (-3.0, 4.0, 2.0)]
    obstacles = []
    for i, (n, e, d) in enumerate(targets):
        lat, lon, alt = ned_to_global(n, e, d, *HOME)
        obstacles.append(
            {"id": f"t{i}", "position_wgs84": [lat, lon, alt], "radius_m": 2.0,
             "velocity_ned_mps": [1.0, 2.0, 3.0]}
        )  # fmt: skip
    feed = decode_payload(raw(header(frame="WGS84", obstacles=obstacles)))
    s = feed.to_obstacle_set(home_wgs84=HOME)
    np.testing.assert_allclose(s.center_ned_m, np.array(targets), atol=1e-6)
    np.testing.assert_array_equal(s.velocity_ned_mps[0], (1.0, 2.0, 3.0))
    assert decode_payload(encode_payload(feed)) == feed
    with pytest.raises(PayloadError) as info:
        feed.to_obstacle_set()
    assert info.value.kind is PayloadProblem.UNUSABLE


def test_a_feed_too_large_to_encode_raises_too_large():
    n = 6000
    rng = np.random.default_rng(3)
    s = ObstacleSet.from_lists(
        [f"obstacle-with-a-long-name-{i:05d}" for i in range(n)],
        rng.uniform(-1000, 1000, (n, 3)),
        rng.uniform(0.1, 5.0, n),
        rng.uniform(-10, 10, (n, 3)),
        rng.uniform(0.0, 5.0, n),
    )
    feed = ObstacleFeed.from_obstacle_set(s, seq=0, t_s=1.0, ttl_s=1.0)
    with pytest.raises(PayloadError) as info:
        encode_payload(feed)
    assert info.value.kind is PayloadProblem.TOO_LARGE


def test_python_callers_may_pass_lists_but_scalars_stay_strict():
    d = header(obstacles=[obstacle(velocity_ned_mps=[1, 2, 3])])
    feed = ObstacleFeed.model_validate(d)
    assert feed.obstacles[0].velocity_ned_mps == (1.0, 2.0, 3.0)
    with pytest.raises(ValueError, match="valid number"):
        ObstacleFeed.model_validate(header(t_s="1.5"))
    with pytest.raises(ValueError, match="valid integer"):
        ObstacleFeed.model_validate(header(seq=True))


def test_models_are_frozen_and_forbid_extra_fields_from_python_too():
    feed = decode_payload(EXAMPLE)
    with pytest.raises(ValueError, match="frozen"):
        feed.seq = 3
    with pytest.raises(ValueError, match="Extra inputs"):
        FeedObstacle(id="a", position_ned_m=(0.0, 0.0, 0.0), radius_m=1.0, colour="red")


# -- properties -----------------------------------------------------------------------------


def finite(lo: float, hi: float, **kw) -> st.SearchStrategy[float]:
    return st.floats(lo, hi, allow_nan=False, allow_infinity=False, **kw)


ids = st.text(st.characters(blacklist_categories=("Cc", "Cs")), min_size=1, max_size=MAX_ID_CHARS)
vec = st.tuples(finite(-1e6, 1e6), finite(-1e6, 1e6), finite(-1e6, 1e6))
vel = st.tuples(finite(-1e3, 1e3), finite(-1e3, 1e3), finite(-1e3, 1e3))
geo = st.tuples(finite(-90, 90), finite(-180, 180), finite(-1e3, 1e5))
radius = finite(0.0, 1e3, exclude_min=True)
ttl = st.none() | finite(0.0, 3600.0, exclude_min=True)


@st.composite
def feeds(draw: st.DrawFn) -> ObstacleFeed:
    frame = draw(st.sampled_from(["LOCAL_NED", "WGS84"]))
    local = frame == "LOCAL_NED"
    obstacles = draw(
        st.lists(
            st.builds(
                FeedObstacle,
                id=ids,
                position_ned_m=vec if local else st.none(),
                position_wgs84=st.none() if local else geo,
                velocity_ned_mps=vel,
                radius_m=radius,
                half_height_m=finite(0.0, 1e4),
                ttl_s=ttl,
            ),
            max_size=20,
            unique_by=lambda o: o.id,
        )
    )
    return ObstacleFeed(
        schema_=SCHEMA_NAME,
        version=SCHEMA_VERSION,
        seq=draw(st.integers(0, 2**63 - 1)),
        t_s=draw(finite(0.0, 1e11)),
        frame=frame,
        source=draw(st.none() | ids),
        obstacles=tuple(obstacles),
    )


@given(feeds())
def test_property_every_valid_feed_survives_encode_then_decode_exactly(feed):
    out = encode_payload(feed)
    assert len(out) <= MAX_PAYLOAD_BYTES
    back = decode_payload(out)
    assert back == feed
    assert encode_payload(back) == out


def decodes_or_refuses(payload: bytes) -> None:
    """The fuzzing rule: a valid feed comes out, or PayloadError with a reason; nothing else."""
    error: PayloadError | None = None
    try:
        feed = decode_payload(payload)
    except PayloadError as err:
        error = err
    if error is not None:
        assert isinstance(error.kind, PayloadProblem)
        assert error.reason
        return
    assert isinstance(feed, ObstacleFeed)
    # whatever was accepted is valid: it encodes and converts
    encode_payload(feed)
    if feed.frame == "LOCAL_NED":
        assert feed.to_obstacle_set().count == len(feed.obstacles)


@given(st.binary(max_size=2048))
@example(b"")
@example(b"\x00")
@example(EXAMPLE[:-1])
@example(b"{" + b'"a":{' * 300 + b"}" * 300 + b"}")
def test_property_arbitrary_bytes_decode_or_raise_payload_error_only(payload):
    decodes_or_refuses(payload)


@given(st.data())
def test_property_mutated_valid_payloads_decode_or_raise_payload_error_only(data):
    base = bytearray(data.draw(st.sampled_from([EXAMPLE, encode_payload(decode_payload(EXAMPLE))])))
    for _ in range(data.draw(st.integers(1, 4))):
        op = data.draw(st.sampled_from(["flip", "cut", "insert", "delete"]))
        i = data.draw(st.integers(0, len(base) - 1)) if base else 0
        if op == "flip" and base:
            base[i] = data.draw(st.integers(0, 255))
        elif op == "cut":
            del base[i:]
        elif op == "insert":
            base[i:i] = data.draw(
                st.sampled_from([b"NaN", b"1e999", b"-", b'"', b",", b"{}", b"]"])
            )
        elif base:
            del base[i]
    decodes_or_refuses(bytes(base))


FIELDS = [
    "id", "position_ned_m", "position_wgs84", "velocity_ned_mps", "radius_m", "half_height_m",
    "ttl_s", "other",
]  # fmt: skip
json_values = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=10),
    lambda inner: (
        st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=8), inner, max_size=4)
    ),
    max_leaves=30,
)


@given(
    st.fixed_dictionaries(
        {"schema": st.just(SCHEMA_NAME), "version": st.just(1)},
        optional={
            "seq": json_values | st.integers(),
            "t_s": json_values | st.floats(),
            "frame": json_values | st.sampled_from(["LOCAL_NED", "WGS84"]),
            "source": json_values,
            "obstacles": st.lists(
                st.dictionaries(
                    st.sampled_from(FIELDS),
                    json_values | st.lists(st.floats(), min_size=3, max_size=3) | st.floats(),
                ),
                max_size=4,
            )
            | json_values,
        },
    )
)
def test_property_structured_junk_in_the_right_envelope_decodes_or_raises_payload_error(d):
    decodes_or_refuses(json.dumps(d).encode())
