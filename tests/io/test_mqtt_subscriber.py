"""The MQTT obstacle subscriber against a real Mosquitto broker of the test's own (127.0.0.1).

Every wait is bounded (``asyncio.timeout``) and waits for a condition (a counter reaching a
value, via ``subscriber.wait_until``). Time as the store sees it is a fake clock the test
advances, so TTL expiry is exact and needs no sleeping.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import ssl
import warnings
from typing import TYPE_CHECKING

import aiomqtt
import pytest
from pydantic import ValidationError

from companion.geo import ned_to_global
from companion.io.mqtt import MqttObstacleSubscriber, MqttSubscriberConfig, MqttSubscriberError
from companion.obstacles import MAX_PAYLOAD_BYTES, ObstacleFeed, PayloadProblem, encode_payload
from companion.obstacles.store import Obstacle, ObstacleStore
from companion.planner.types import ObstacleSet
from sim_bridge.io.mqtt import parse_broker_url
from tests.helpers import WAIT_S, running_task

if TYPE_CHECKING:
    from tests.mqtt_broker import MosquittoBroker

pytest_plugins = ["tests.mqtt_broker"]

TOPIC = "fpid-apfm/obstacles"
FAST = {"backoff_initial_s": 0.05, "backoff_max_s": 0.2, "connect_timeout_s": 1.0}


class FakeClock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


def feed(seq: int, ids=("a", "b"), ttl_s: float | None = 1.0, source: str | None = "sim") -> bytes:
    n = len(ids)
    oset = ObstacleSet.from_lists(list(ids), [(float(i), 2.0, -3.0) for i in range(n)], [0.5] * n)
    return encode_payload(
        ObstacleFeed.from_obstacle_set(oset, seq=seq, t_s=seq * 0.1, ttl_s=ttl_s, source=source)
    )


def make_store() -> ObstacleStore:
    return ObstacleStore(default_ttl_s=5.0, max_obstacles=100)


def subscriber(url: str, **over) -> MqttObstacleSubscriber:
    return MqttObstacleSubscriber(config=MqttSubscriberConfig(url=url, **{**FAST, **over}))


def running(
    sub: MqttObstacleSubscriber, store: ObstacleStore, clock: FakeClock
) -> contextlib.AbstractAsyncContextManager[asyncio.Task[None]]:
    return running_task(sub.run(store, clock), "mqtt-obstacles")


async def wait(sub: MqttObstacleSubscriber, pred) -> None:
    async with asyncio.timeout(WAIT_S):
        await sub.wait_until(pred)


async def publish(url: str, *payloads: bytes) -> None:
    u = parse_broker_url(url)
    async with aiomqtt.Client(u.host, u.port) as client:
        for p in payloads:
            await client.publish(TOPIC, p, qos=1)


# -- configuration and the synchronous path (no broker) -------------------------------------


def test_config_validates_before_any_io(tmp_path) -> None:
    for bad in (
        {"url": "http://127.0.0.1"},
        {"url": "mqtt://127.0.0.1:0"},
        {"topic": ""},
        {"topic": "a/#/b"},
        {"topic": "a/b+"},
        {"qos": 3},
        {"ca_file": tmp_path / "ca.pem"},  # only with mqtts://
        {"backoff_initial_s": 5.0, "backoff_max_s": 1.0},
        {"password": "x"},
        {"home_wgs84": (95.0, 0.0, 0.0)},
        {"unknown": 1},
    ):
        with pytest.raises(ValidationError):
            MqttSubscriberConfig(**bad)
    assert MqttSubscriberConfig(topic="fpid/+/obstacles/#").topic == "fpid/+/obstacles/#"
    with pytest.raises(MqttSubscriberError):
        MqttObstacleSubscriber(config={"url": "mqtt://127.0.0.1"})  # type: ignore[arg-type]
    with pytest.raises(TypeError):
        MqttObstacleSubscriber(MqttSubscriberConfig())  # type: ignore[call-arg]  # the misuse under test
    missing = tmp_path / "missing.pem"
    with pytest.raises(MqttSubscriberError):
        MqttObstacleSubscriber(
            config=MqttSubscriberConfig(url="mqtts://127.0.0.1", ca_file=missing)
        )


def test_handle_payload_merges_ttls_seq_and_bad_kinds() -> None:
    sub = MqttObstacleSubscriber(config=MqttSubscriberConfig(default_ttl_s=2.0))
    store = make_store()
    assert sub.handle_payload(store, feed(0, ttl_s=1.0), 0.0)
    assert store.snapshot(0.0).ids == ("a", "b")
    assert store.source_of("a") == "mqtt"
    assert sub.handle_payload(store, feed(3, ids=("b",), ttl_s=None), 0.5)  # a gap of two
    assert store.snapshot(0.5).ids == ("b",)  # a whole snapshot: "a" is gone at once
    assert store.snapshot(2.4).ids == ("b",)  # the subscriber's default TTL (2 s)
    assert store.snapshot(2.5).ids == ()
    assert sub.stats.seq_gaps == 2
    assert sub.handle_payload(store, feed(0, ids=("c",), source="other"), 3.0)
    assert sub.handle_payload(store, feed(4, ids=("d",)), 3.0)
    assert set(store.snapshot(3.0).ids) == {"c", "d"}  # two publishers do not erase each other
    home = (47.0, 8.0, 500.0)
    lat, lon, alt = ned_to_global(10.0, -5.0, -20.0, *home)
    wgs = json.dumps({
        "schema": "fpid-apfm/obstacles", "version": 1, "seq": 0, "t_s": 0.0, "frame": "WGS84",
        "obstacles": [{"id": "w", "position_wgs84": [lat, lon, alt], "radius_m": 1.0}],
    }).encode()  # fmt: skip
    assert not sub.handle_payload(store, wgs, 3.0)  # no home configured: unusable
    assert not sub.handle_payload(store, b"\xff\xfe", 3.0)
    assert not sub.handle_payload(store, b"[1, 2", 3.0)
    assert sub.stats.bad == {PayloadProblem.UNUSABLE: 1, PayloadProblem.NOT_UTF8: 1,
                             PayloadProblem.NOT_JSON: 1}  # fmt: skip
    assert sub.stats.messages == sub.stats.valid + sum(sub.stats.bad.values())
    with_home = MqttObstacleSubscriber(config=MqttSubscriberConfig(home_wgs84=home))
    assert with_home.handle_payload(store, wgs, 3.0)
    pos = store.snapshot(3.0).center_ned_m[list(store.snapshot(3.0).ids).index("w")]
    assert pos.tolist() == pytest.approx([10.0, -5.0, -20.0], abs=1e-6)


def test_store_refusals_are_counted(caplog) -> None:
    store = ObstacleStore(default_ttl_s=1.0, max_obstacles=2)
    store.set_static([Obstacle("a", (0.0, 0.0, 0.0), 1.0)])
    sub = MqttObstacleSubscriber()
    with caplog.at_level("WARNING"):
        assert sub.handle_payload(store, feed(0, ids=("a", "b")), 0.0)
    assert sub.stats.obstacles == 1
    # "a" is configured: the feed reporting it too is normal, counted apart, no warning
    assert sub.stats.static_shadowed == 1
    assert sub.stats.rejected == 0
    assert "refused" not in caplog.text
    # a full store (static "a" + "b") refuses a third id: that is an error, and said so
    with caplog.at_level("WARNING"):
        assert sub.handle_payload(store, feed(1, ids=("c",)), 1.0)
    assert sub.stats.obstacles == 2  # "c" took the oldest dynamic entry's place
    store2 = ObstacleStore(default_ttl_s=1.0, max_obstacles=1)
    store2.set_static([Obstacle("a", (0.0, 0.0, 0.0), 1.0)])
    with caplog.at_level("WARNING"):
        assert sub.handle_payload(store2, feed(2, ids=("z",)), 2.0)
    assert sub.stats.rejected == 1
    assert "store refused 1 obstacles" in caplog.text


# -- against a real broker -------------------------------------------------------------------


async def test_valid_and_malformed_payloads(mqtt_broker: MosquittoBroker) -> None:
    store, clock = make_store(), FakeClock()
    sub = subscriber(mqtt_broker.url, qos=1)
    async with running(sub, store, clock):
        await wait(sub, lambda s: s.subscriptions >= 1)
        await publish(mqtt_broker.url, feed(0))
        await wait(sub, lambda s: s.valid >= 1)
        assert store.snapshot(clock()).ids == ("a", "b")
        nan = json.dumps({
            "schema": "fpid-apfm/obstacles", "version": 1, "seq": 1, "t_s": 0.0,
            "obstacles": [{"id": "a", "position_ned_m": [float("nan"), 0, 0], "radius_m": 1}],
        }).encode()  # fmt: skip
        bad = [
            b"not json at all",
            json.dumps({"schema": "someone-else", "version": 1}).encode(),
            json.dumps({"schema": "fpid-apfm/obstacles", "version": 2}).encode(),
            nan,
            b" " * (MAX_PAYLOAD_BYTES + 1),
        ]
        await publish(mqtt_broker.url, *bad, feed(2, ids=("c",)))
        await wait(sub, lambda s: s.messages >= 7)
        assert sub.stats.bad == {
            PayloadProblem.NOT_JSON: 1,
            PayloadProblem.WRONG_SCHEMA: 2,
            PayloadProblem.INVALID: 1,
            PayloadProblem.TOO_LARGE: 1,
        }
        assert sub.stats.valid == 2  # still running: the feed after the bad ones arrived
        assert store.snapshot(clock()).ids == ("c",)
        assert sub.stats.connected
        assert sub.stats.last_error is not None
        assert "too_large" in sub.stats.last_error


async def test_reconnects_after_the_broker_restarts_and_stale_obstacles_expire(
    mqtt_broker: MosquittoBroker,
) -> None:
    store, clock = make_store(), FakeClock()
    sub = subscriber(mqtt_broker.url)
    async with running(sub, store, clock):
        await wait(sub, lambda s: s.subscriptions >= 1)
        await publish(mqtt_broker.url, feed(0, ttl_s=1.0))
        await wait(sub, lambda s: s.valid >= 1)
        assert store.snapshot(clock()).count == 2
        mqtt_broker.stop()
        await wait(sub, lambda s: s.disconnects >= 1 and not s.connected)
        await wait(sub, lambda s: s.connect_failures >= 1)  # the broker is really gone
        clock.t += 1.5  # the feed is silent: its obstacles outlive their TTL
        assert store.snapshot(clock()).count == 0
        assert store.source_stats("mqtt").expired == 2
        store.expect_moving()
        assert store.feed_lost("mqtt", clock(), 1.0)
        mqtt_broker.start()  # the same port
        await wait(sub, lambda s: s.subscriptions >= 2)
        assert sub.stats.reconnects == 1
        assert sub.stats.connects == 2
        assert sub.stats.connected
        await publish(mqtt_broker.url, feed(1, ids=("z",)))
        await wait(sub, lambda s: s.valid >= 2)
        assert store.snapshot(clock()).ids == ("z",)
        assert not store.feed_lost("mqtt", clock(), 1.0)


async def test_cancellation_is_clean(mqtt_broker: MosquittoBroker) -> None:
    before = asyncio.all_tasks()
    store, clock = make_store(), FakeClock()
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        sub = subscriber(mqtt_broker.url)
        task = asyncio.create_task(sub.run(store, clock))
        await wait(sub, lambda s: s.subscriptions >= 1)
        with pytest.raises(MqttSubscriberError):
            await sub.run(store, clock)  # not twice at once
        task.cancel()
        async with asyncio.timeout(WAIT_S):
            with pytest.raises(asyncio.CancelledError):
                await task
        assert not sub.stats.connected
        # cancelled while it cannot connect: also clean
        mqtt_broker.stop()
        task = asyncio.create_task(sub.run(store, clock))
        await wait(sub, lambda s: s.connect_failures >= 1)
        task.cancel()
        async with asyncio.timeout(WAIT_S):
            with pytest.raises(asyncio.CancelledError):
                await task
        await asyncio.sleep(0)  # let aiomqtt's own callbacks finish
    assert asyncio.all_tasks() - before == set()


async def test_tls_with_the_ca_file(mqtt_tls_broker: MosquittoBroker) -> None:
    assert mqtt_tls_broker.tls is not None
    store, clock = make_store(), FakeClock()
    sub = subscriber(mqtt_tls_broker.url, ca_file=mqtt_tls_broker.tls.ca_file)
    async with running(sub, store, clock):
        await wait(sub, lambda s: s.subscriptions >= 1)
        ctx = ssl.create_default_context(cafile=str(mqtt_tls_broker.tls.ca_file))
        async with aiomqtt.Client("127.0.0.1", mqtt_tls_broker.port, tls_context=ctx) as c:
            await c.publish(TOPIC, feed(0), qos=1)
        await wait(sub, lambda s: s.valid >= 1)
        assert store.snapshot(clock()).ids == ("a", "b")


async def test_both_mqtt_edges_send_small_messages_at_once(mqtt_broker: MosquittoBroker) -> None:
    """Nagle's algorithm with QoS 0 held each small payload until the delayed-ACK timer
    (40 ms; up to 1.3 s of simulated time in the lockstep demo): the publisher's and the
    subscriber's sockets set TCP_NODELAY, and the subscriber re-arms TCP_QUICKACK, so a
    broker that leaves Nagle on for its own sockets is acknowledged at once too."""
    import socket

    from companion.io.mqtt_client import quick_ack
    from sim_bridge.io.mqtt import MqttPublisher, MqttPublisherConfig

    clients = [
        subscriber(mqtt_broker.url)._new_client(),
        MqttPublisher(config=MqttPublisherConfig(url=mqtt_broker.url))._new_client(),
    ]
    for client in clients:
        async with client:
            sock = client._client.socket()
            assert isinstance(sock, socket.socket)
            assert sock.getsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY) != 0
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_QUICKACK, 0)
            arm = quick_ack(client)  # arms once at once, then on every call
            assert sock.getsockopt(socket.IPPROTO_TCP, socket.TCP_QUICKACK) == 1
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_QUICKACK, 0)
            arm()
            assert sock.getsockopt(socket.IPPROTO_TCP, socket.TCP_QUICKACK) == 1
    # not connected: nothing to arm, and calling it is harmless
    idle = quick_ack(subscriber(mqtt_broker.url)._new_client())
    idle()
