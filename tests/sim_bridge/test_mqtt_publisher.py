"""The MQTT publisher edge against a real Mosquitto broker of the test's own (127.0.0.1 only).

Every wait is bounded (``asyncio.timeout``) and waits for a condition: a counter reaching a
value (``publisher.wait_until``), a message arriving. Backoffs and timeouts are scaled down
so that each test takes well under a second or two.
"""

from __future__ import annotations

import asyncio
import contextlib
import gc
import itertools
import ssl
import time
import warnings
from pathlib import Path
from typing import TYPE_CHECKING

import aiomqtt
import numpy as np
import pytest
from pydantic import ValidationError

from companion.mission.models import ObstacleConfig
from companion.mission.world import World
from companion.obstacles import ObstacleFeed, decode_payload
from companion.planner.limits import GeofenceConfig
from sim_bridge.broadcast import BroadcastConfig, MqttFeedConfig, ObstacleBroadcaster
from sim_bridge.io.mqtt import (
    DEFAULT_TOPIC,
    BrokerUrl,
    BrokerUrlError,
    MqttPublisher,
    MqttPublisherConfig,
    MqttPublisherError,
    PublisherStats,
    backoff_delays,
    parse_broker_url,
)
from tests.helpers import WAIT_S, free_tcp_port, running_task

if TYPE_CHECKING:
    from tests.mqtt_broker import MosquittoBroker

# The fixture module is a plugin (not imported here, so that pytest can rewrite its asserts);
# with the same line in tests/conftest.py this one is a no-op.
pytest_plugins = ["tests.mqtt_broker"]

FAST = {
    "backoff_initial_s": 0.05,
    "backoff_max_s": 0.2,
    "connect_timeout_s": 1.0,
    "publish_timeout_s": 1.0,
    "rate_hz": 200.0,
}


def publisher(url: str, **over) -> MqttPublisher:
    return MqttPublisher(config=MqttPublisherConfig(url=url, **{**FAST, **over}))


def running(pub: MqttPublisher) -> contextlib.AbstractAsyncContextManager[asyncio.Task[None]]:
    return running_task(pub.run(), "mqtt-publisher")


def accounted(pub: MqttPublisher) -> bool:
    """Every payload offered is published, dropped, expired or still pending."""
    s = pub.stats
    return s.offered == s.published + s.dropped + s.expired + int(pub.pending)


async def until(pub: MqttPublisher, predicate) -> PublisherStats:
    async with asyncio.timeout(WAIT_S):
        return await pub.wait_until(predicate)


@contextlib.asynccontextmanager
async def subscriber(broker: MosquittoBroker, topic: str = DEFAULT_TOPIC, qos: int = 0):
    tls = None if broker.tls is None else ssl.create_default_context(cafile=broker.tls.ca_file)
    async with aiomqtt.Client(broker.host, broker.port, timeout=WAIT_S, tls_context=tls) as client:
        await client.subscribe(topic, qos=qos)
        yield client


async def next_payload(client: aiomqtt.Client) -> bytes:
    async with asyncio.timeout(WAIT_S):
        msg = await anext(aiter(client.messages))
    assert isinstance(msg.payload, bytes)
    return msg.payload


def payload(seq: int, t_s: float = 0.0) -> bytes:
    feed = ObstacleFeed.model_validate(
        {"schema": "fpid-apfm/obstacles", "version": 1, "seq": seq, "t_s": t_s, "obstacles": []}
    )
    return feed.model_dump_json(by_alias=True, exclude_none=True).encode()


# -- URLs and configuration (no I/O) ----------------------------------------------------------


@pytest.mark.parametrize(
    ("text", "want"),
    [
        ("mqtt://127.0.0.1", BrokerUrl("mqtt", "127.0.0.1", 1883)),
        ("mqtt://127.0.0.1:1884/", BrokerUrl("mqtt", "127.0.0.1", 1884)),
        ("MQTT://Broker.Example.org:2000", BrokerUrl("mqtt", "broker.example.org", 2000)),
        ("mqtts://broker.local", BrokerUrl("mqtts", "broker.local", 8883)),
        ("mqtt://[::1]:1883", BrokerUrl("mqtt", "::1", 1883)),
        ("mqtt://sim@127.0.0.1", BrokerUrl("mqtt", "127.0.0.1", 1883, "sim")),
        (
            "mqtts://us%40er:p%3Ass%2Fw@127.0.0.1:8884",
            BrokerUrl("mqtts", "127.0.0.1", 8884, "us@er", "p:ss/w"),
        ),
    ],
)
def test_broker_urls_parse(text, want):
    got = parse_broker_url(text)
    assert got == want
    assert got.tls == (want.scheme == "mqtts")
    assert "p:ss" not in repr(got)
    assert "p:ss" not in str(got)


@pytest.mark.parametrize(
    ("text", "problem"),
    [
        ("", "empty"),
        (" mqtt://127.0.0.1", "whitespace"),
        ("127.0.0.1:1883", "no scheme"),
        ("tcp://127.0.0.1:1883", "scheme 'tcp'"),
        ("ws://127.0.0.1", "scheme 'ws'"),
        ("mqtt://", "no host"),
        ("mqtt://:1883", "no host"),
        ("mqtt://127.0.0.1:0", "port 0"),
        ("mqtt://127.0.0.1:70000", "out of range"),
        ("mqtt://127.0.0.1:port", "Port could not be cast"),
        ("mqtt://127.0.0.1/fpid-apfm/obstacles", "no path"),
        ("mqtt://127.0.0.1?qos=1", "no path, query"),
        ("mqtt://bad_host!", "not an IP address or a DNS name"),
        ("mqtt://:secret@127.0.0.1", "empty user name"),
    ],
)
def test_bad_broker_urls_say_what_is_wrong(text, problem):
    with pytest.raises(BrokerUrlError) as info:
        parse_broker_url(text)
    assert problem in str(info.value)
    assert isinstance(info.value, ValueError)
    assert isinstance(info.value, MqttPublisherError)


def test_url_errors_hide_the_password():
    with pytest.raises(BrokerUrlError) as info:
        parse_broker_url("mqtt://user:hunter2@127.0.0.1:1883/path")
    assert "hunter2" not in str(info.value)
    assert "***" in str(info.value)


@pytest.mark.parametrize(
    ("over", "needle"),
    [
        ({"url": "http://127.0.0.1"}, "scheme"),
        ({"topic": "fpid/+/obstacles"}, "wildcards"),
        ({"topic": "fpid/#"}, "wildcards"),
        ({"topic": ""}, "empty topic"),
        ({"topic": "$SYS/x"}, "broker's"),
        ({"qos": 3}, "qos"),
        ({"rate_hz": 0}, "rate_hz"),
        ({"ca_file": "/etc/ssl/certs/ca-certificates.crt"}, "only used with mqtts"),
        ({"url": "mqtt://a@127.0.0.1", "username": "b"}, "both in the URL"),
        ({"password": "x"}, "password without username"),
        ({"backoff_initial_s": 5.0, "backoff_max_s": 1.0}, "backoff_initial_s"),
        ({"max_age_s": 0}, "max_age_s"),
        ({"colour": "red"}, "colour"),
    ],
)
def test_bad_configuration_fails_at_construction_naming_the_rule(over, needle):
    with pytest.raises(ValidationError) as info:
        MqttPublisherConfig.model_validate(over)
    assert needle in str(info.value)


def test_construction_validates_and_does_no_io(tmp_path: Path):
    # no event loop is running here, and no broker listens on that port
    pub = MqttPublisher(config=MqttPublisherConfig(url=f"mqtt://127.0.0.1:{free_tcp_port()}"))
    assert pub.stats == PublisherStats()
    assert MqttPublisher().url == BrokerUrl("mqtt", "127.0.0.1", 1883)
    with pytest.raises(MqttPublisherError, match="config"):
        MqttPublisher(config={"url": "mqtt://127.0.0.1"})  # type: ignore[arg-type]
    bad_ca = tmp_path / "ca.pem"
    bad_ca.write_text("not a certificate")
    for ca in (bad_ca, tmp_path / "missing.pem"):
        cfg = MqttPublisherConfig(url="mqtts://127.0.0.1", ca_file=ca)
        with pytest.raises(MqttPublisherError, match="ca_file"):
            MqttPublisher(config=cfg)
    tls = MqttPublisher(config=MqttPublisherConfig(url="mqtts://127.0.0.1"))  # system CAs
    assert tls.url.tls
    secret = MqttPublisherConfig(username="sim", password="hunter2")
    assert "hunter2" not in repr(secret)


def test_the_backoff_doubles_up_to_its_cap():
    assert list(itertools.islice(backoff_delays(0.5, 30.0), 9)) == [
        0.5, 1.0, 2.0, 4.0, 8.0, 16.0, 30.0, 30.0, 30.0,
    ]  # fmt: skip
    assert list(itertools.islice(backoff_delays(2.0, 2.0), 3)) == [2.0, 2.0, 2.0]


def test_the_slot_keeps_only_the_latest_payload_and_counts_the_rest():
    pub = publisher(f"mqtt://127.0.0.1:{free_tcp_port()}")
    for k in range(100):
        pub.offer(payload(k))
    assert pub.pending
    assert (pub.stats.offered, pub.stats.dropped, pub.stats.published) == (100, 99, 0)
    assert accounted(pub)
    with pytest.raises(TypeError):
        pub.offer("text")  # type: ignore[arg-type]


# -- against a real broker -------------------------------------------------------------------


async def test_a_subscriber_receives_valid_payloads_from_the_simulated_world(mqtt_broker):
    cfgs = [
        ObstacleConfig(id="pole", center_ned_m=(10, 0, -5), radius_m=0.5, half_height_m=5),
        ObstacleConfig(
            id="drone",
            center_ned_m=(0, 20, -10),
            radius_m=0.4,
            motion={"kind": "linear", "velocity_ned_mps": (1.0, 0.0, 0.0)},
        ),
    ]
    world = World(cfgs, GeofenceConfig())
    cfg = BroadcastConfig.model_validate(
        {k: {"enabled": k == "mqtt"} for k in ("obstacle_distance", "obstacle_distance_3d", "adsb")}
        | {"mqtt": MqttFeedConfig(rate_hz=20.0)}
    )
    broadcaster = ObstacleBroadcaster.for_obstacles(cfgs, config=cfg)
    pub = publisher(mqtt_broker.url)
    async with subscriber(mqtt_broker) as sub, running(pub):
        await until(pub, lambda s: s.connected)
        received: list[ObstacleFeed] = []
        t = 0.0
        while len(received) < 5:
            # one simulated tick of 50 ms; the publisher gets the payload when one is due
            world.advance_to(t)
            out = broadcaster.step(t, world.snapshot(), (0.0, 0.0, -5.0), (1.0, 0.0, 0.0, 0.0))
            if out.payload is not None:
                pub.offer(out.payload)
                received.append(decode_payload(await next_payload(sub)))
            t += 0.05
    assert [f.seq for f in received] == [0, 1, 2, 3, 4]
    assert [f.t_s for f in received] == pytest.approx([0.0, 0.05, 0.1, 0.15, 0.2])
    drone = received[-1].obstacles[1]
    assert drone.id == "drone"
    assert drone.position_ned_m == pytest.approx((0.2, 20.0, -10.0))
    assert pub.stats.published == 5
    assert pub.stats.connects == 1
    assert accounted(pub)
    assert pub.stats.reconnects == 0
    assert pub.stats.connected is False  # stopped


@pytest.mark.parametrize("qos", [1, 2])
async def test_acknowledged_qos_levels_publish(mqtt_broker, qos):
    pub = publisher(mqtt_broker.url, qos=qos)
    async with subscriber(mqtt_broker, qos=qos) as sub, running(pub):
        pub.offer(payload(1))
        assert decode_payload(await next_payload(sub)).seq == 1
        await until(pub, lambda s: s.published == 1)


async def test_retained_payloads_reach_late_subscribers(mqtt_broker):
    pub = publisher(mqtt_broker.url, retain=True, topic="fpid-apfm/test/retained")
    async with running(pub):
        pub.offer(payload(9))
        await until(pub, lambda s: s.published == 1)
    async with subscriber(mqtt_broker, topic="fpid-apfm/test/retained") as late:
        assert decode_payload(await next_payload(late)).seq == 9


async def test_the_broker_restarting_mid_run_is_survived_and_counted(mqtt_broker):
    pub = publisher(mqtt_broker.url)
    seq = itertools.count()

    async with running(pub):
        async with subscriber(mqtt_broker) as sub:
            await until(pub, lambda s: s.connected)
            pub.offer(payload(next(seq)))
            assert decode_payload(await next_payload(sub)).seq == 0

        mqtt_broker.stop()
        await until(pub, lambda s: s.disconnects == 1 and not s.connected)
        await until(pub, lambda s: s.connect_failures >= 2)  # refused, retried with backoff
        # the simulation goes on offering while the broker is away: nothing blocks
        for _ in range(50):
            pub.offer(payload(next(seq)))
        assert pub.stats.dropped == 49
        assert pub.pending

        mqtt_broker.start()  # same port
        async with subscriber(mqtt_broker) as sub:
            stats = await until(pub, lambda s: s.reconnects == 1 and s.connected)
            # the newest payload was kept for the new session (it is younger than max_age_s)
            await until(pub, lambda s: s.published == 2)
            pub.offer(payload(next(seq)))
            # the subscriber may have subscribed before or after the kept payload 50 went out
            got = [decode_payload(await next_payload(sub)).seq]
            if got == [50]:
                got.append(decode_payload(await next_payload(sub)).seq)
            assert got[-1] == 51
    assert stats.connects == 2
    assert pub.stats.published == 3
    assert accounted(pub)
    assert pub.stats.disconnects == 2  # the broker's restart, then our own stop


async def test_payloads_older_than_max_age_are_not_published_after_a_reconnect(mqtt_broker):
    pub = publisher(mqtt_broker.url, max_age_s=0.2)
    mqtt_broker.stop()
    async with running(pub):
        pub.offer(payload(1))
        await until(pub, lambda s: s.connect_failures >= 1)
        await asyncio.sleep(0.25)  # age the payload past max_age_s (not a wait for luck)
        mqtt_broker.start()
        async with subscriber(mqtt_broker) as sub:
            await until(pub, lambda s: s.connected and s.expired == 1)
            assert pub.stats.published == 0
            pub.offer(payload(2))
            assert decode_payload(await next_payload(sub)).seq == 2


async def test_an_absent_broker_never_blocks_the_caller():
    port = free_tcp_port()  # nothing listens here
    pub = publisher(f"mqtt://127.0.0.1:{port}")
    async with running(pub):
        await until(pub, lambda s: s.connect_failures >= 3)
        t0 = time.perf_counter()
        for k in range(10_000):
            pub.offer(payload(k % 7))
        offering_s = time.perf_counter() - t0
        stats = pub.stats.snapshot()
    assert stats.dropped == 9_999
    assert stats.published == 0
    assert accounted(pub)
    assert not stats.connected
    assert "cannot connect" in (stats.last_error or "")
    print(f"10,000 offers against an absent broker: {offering_s * 1e3:.1f} ms")


async def test_a_stalled_broker_times_out_the_publish_and_publishing_resumes(mqtt_broker):
    """SIGSTOP: TCP still connects (the kernel answers) but the broker answers nothing."""
    pub = publisher(mqtt_broker.url, qos=1, publish_timeout_s=0.3, connect_timeout_s=0.3)
    async with running(pub):
        await until(pub, lambda s: s.connected)
        pub.offer(payload(0))
        await until(pub, lambda s: s.published == 1)
        mqtt_broker.pause()
        try:
            pub.offer(payload(1))
            # the caller keeps going: a simulated second of 50 Hz ticks, each offering
            for k in range(2, 52):
                pub.offer(payload(k))
                await asyncio.sleep(0)
            await until(pub, lambda s: s.publish_failures >= 1 and s.disconnects >= 1)
            await until(pub, lambda s: s.connect_failures >= 1)  # CONNACK never comes
        finally:
            mqtt_broker.resume()
        async with subscriber(mqtt_broker, qos=1) as sub:
            await until(pub, lambda s: s.connected and s.reconnects >= 1)
            pub.offer(payload(99))
            seqs = [decode_payload(await next_payload(sub)).seq]
            if seqs[0] != 99:  # the kept payload 51 may go first if it is still fresh
                seqs.append(decode_payload(await next_payload(sub)).seq)
    assert seqs[-1] == 99
    assert pub.stats.dropped >= 49
    assert accounted(pub)


async def test_cancelling_stops_promptly_and_disconnects_cleanly(mqtt_broker):
    pub = publisher(mqtt_broker.url, client_id="fpid-test-publisher")
    task = asyncio.create_task(pub.run())
    await until(pub, lambda s: s.connected)
    task.cancel()
    async with asyncio.timeout(WAIT_S):
        with pytest.raises(asyncio.CancelledError):
            await task
    assert not pub.stats.connected
    # and it can run again afterwards
    async with running(pub):
        await until(pub, lambda s: s.connects == 2)
    # a round trip of our own through the single-threaded broker, after the DISCONNECT
    # reached its socket: by then the broker has handled it
    async with subscriber(mqtt_broker, topic="fpid-apfm/test/probe"):
        pass
    mqtt_broker.stop()  # mosquitto's log is complete once it has exited
    log = mqtt_broker.log()
    # a DISCONNECT each time, never a dropped socket
    assert log.count("Client fpid-test-publisher disconnected.") == 2
    assert "Client fpid-test-publisher closed its connection" not in log


async def test_cancelling_during_a_stalled_connect_leaves_no_connection_open():
    """A TCP server that accepts and never answers: the attempt waits for CONNACK."""
    open_conns: set[asyncio.StreamWriter] = set()
    accepted = asyncio.Event()
    closed = asyncio.Event()

    async def black_hole(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        open_conns.add(writer)
        accepted.set()
        with contextlib.suppress(ConnectionError):
            while await reader.read(4096):
                pass
        open_conns.discard(writer)
        writer.close()
        if not open_conns:
            closed.set()

    server = await asyncio.start_server(black_hole, "127.0.0.1", 0)
    port = server.sockets[0].getsockname()[1]
    async with server:
        pub = publisher(f"mqtt://127.0.0.1:{port}", connect_timeout_s=0.5)
        task = asyncio.create_task(pub.run())
        async with asyncio.timeout(WAIT_S):
            await accepted.wait()
        task.cancel()
        async with asyncio.timeout(WAIT_S):
            with pytest.raises(asyncio.CancelledError):
                await task
            await closed.wait()  # the publisher closed its half-open attempt
        assert not open_conns


async def test_tls_publishing_verifies_the_broker_against_the_ca_file(mqtt_tls_broker):
    broker = mqtt_tls_broker
    assert broker.url.startswith("mqtts://")
    pub = publisher(broker.url, ca_file=broker.tls.ca_file)
    async with subscriber(broker) as sub, running(pub):
        pub.offer(payload(5))
        assert decode_payload(await next_payload(sub)).seq == 5
    # a publisher that trusts only the system's CAs refuses this broker's certificate.
    # (paho-mqtt 2.2 does not close its SSL socket when the handshake fails; the garbage
    # collector does, with a ResourceWarning that is paho's, not ours: kept out of the way.)
    untrusting = publisher(broker.url)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ResourceWarning)
        async with running(untrusting):
            stats = await until(untrusting, lambda s: s.connect_failures >= 1)
        gc.collect()
    assert stats.connects == 0
    assert "CERTIFICATE_VERIFY_FAILED" in (stats.last_error or "")


async def test_running_twice_at_once_is_refused(mqtt_broker):
    pub = publisher(mqtt_broker.url)
    async with running(pub):
        await until(pub, lambda s: s.connected)
        with pytest.raises(MqttPublisherError, match="already running"):
            await pub.run()


async def test_the_payload_arrays_survive_the_broker_bit_for_bit(mqtt_broker):
    rng = np.random.default_rng(5)
    n = 500
    from companion.planner.types import ObstacleSet

    s = ObstacleSet.from_lists(
        [f"o{i}" for i in range(n)],
        rng.uniform(-100, 100, (n, 3)),
        rng.uniform(0.1, 3, n),
        rng.uniform(-5, 5, (n, 3)),
        rng.uniform(0, 4, n),
    )
    b = ObstacleBroadcaster(config=BroadcastConfig())
    raw = b.payload(1.0, s)
    assert raw is not None
    pub = publisher(mqtt_broker.url)
    async with subscriber(mqtt_broker) as sub, running(pub):
        pub.offer(raw)
        back = decode_payload(await next_payload(sub)).to_obstacle_set()
    np.testing.assert_array_equal(back.center_ned_m, s.center_ned_m)
    np.testing.assert_array_equal(back.velocity_ned_mps, s.velocity_ned_mps)
