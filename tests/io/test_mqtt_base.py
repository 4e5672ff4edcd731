"""The MQTT client base both edges are (companion.io.mqtt_base), the topic rules on aiomqtt's
own Topic / Wildcard, and the pure feed applier (companion.obstacles.feed).

The broker tests run a minimal edge of their own against a real Mosquitto (127.0.0.1);
every wait is bounded and waits for a counter (``wait_until``).
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import subprocess
import sys
from dataclasses import dataclass
from typing import TYPE_CHECKING, ClassVar

import aiomqtt
import pytest
from hypothesis import given
from hypothesis import strategies as st
from pydantic import ValidationError

import sim_bridge.io.mqtt as sim_mqtt
from companion.io import mqtt_base
from companion.io.mqtt import (
    MqttObstacleSubscriber,
    MqttSubscriberConfig,
    MqttSubscriberError,
    SubscriberStats,
)
from companion.io.mqtt_base import (
    BrokerUrlError,
    ConnectionStats,
    MqttClientConfig,
    MqttEdgeError,
    ReconnectingClient,
    check_topic,
    check_topic_filter,
)
from companion.obstacles import ObstacleFeed, PayloadProblem, encode_payload
from companion.obstacles.feed import FeedApplier, FeedApplierError, FeedStats, check_home
from companion.obstacles.store import ObstacleStore
from companion.planner.types import ObstacleSet
from sim_bridge.io.mqtt import MqttPublisher, MqttPublisherConfig, MqttPublisherError
from tests.helpers import WAIT_S, running_task

if TYPE_CHECKING:
    from tests.mqtt_broker import MosquittoBroker

pytest_plugins = ["tests.mqtt_broker"]

FAST = {"backoff_initial_s": 0.05, "backoff_max_s": 0.2, "connect_timeout_s": 1.0}


# -- a minimal edge of our own ----------------------------------------------------------------


@dataclass(slots=True)
class ProbeStats(ConnectionStats):
    sessions: int = 0


class Probe(ReconnectingClient[MqttClientConfig, ProbeStats]):
    """Connects and sits in the session until the broker goes away."""

    role: ClassVar[str] = "probe"
    log_name: ClassVar[str] = "MQTT probe"

    def __init__(self, *, config: MqttClientConfig | None = None) -> None:
        super().__init__(config=config, config_type=MqttClientConfig, stats=ProbeStats())

    async def run(self, clock) -> None:
        async def session(client: aiomqtt.Client) -> None:
            self.stats.sessions += 1
            self._notify()
            async for _ in client.messages:
                pass

        await self._run(clock, session)


def probe(url: str, **over) -> Probe:
    return Probe(config=MqttClientConfig(url=url, **{**FAST, **over}))


def running(edge: Probe) -> contextlib.AbstractAsyncContextManager[asyncio.Task[None]]:
    return running_task(edge.run(asyncio.get_running_loop().time), "mqtt-probe")


async def until(edge: Probe, predicate) -> ProbeStats:
    async with asyncio.timeout(WAIT_S):
        return await edge.wait_until(predicate)


def feed(seq: int, ids=("a", "b"), ttl_s: float | None = 1.0, source: str | None = "sim") -> bytes:
    n = len(ids)
    oset = ObstacleSet.from_lists(list(ids), [(float(i), 2.0, -3.0) for i in range(n)], [0.5] * n)
    return encode_payload(
        ObstacleFeed.from_obstacle_set(oset, seq=seq, t_s=seq * 0.1, ttl_s=ttl_s, source=source)
    )


# -- topics: aiomqtt's rules, plus what MQTT forbids and aiomqtt does not check ----------------


@pytest.mark.parametrize(
    ("topic", "as_topic", "as_filter"),
    [
        ("fpid-apfm/obstacles", True, True),
        ("a", True, True),
        ("/", True, True),
        ("a//b", True, True),
        ("é/ü", True, True),
        ("+", False, True),
        ("#", False, True),
        ("fpid/+/obstacles/#", False, True),
        ("$SYS/#", False, True),
        ("$SYS/broker", False, True),  # the broker's: subscribed to, never published on
        ("a/#/b", False, False),
        ("a/b#", False, False),
        ("a/b+", False, False),
        ("a+/b", False, False),
        ("#/", False, False),
        ("", False, False),
        ("a\x00b", False, False),
        ("x" * 65535, True, True),
        ("x" * 65536, False, False),
        ("é" * 32768, False, False),  # 65536 bytes of UTF-8 in 32768 characters
    ],
)
def test_topic_rules(topic: str, as_topic: bool, as_filter: bool) -> None:
    for check, ok in ((check_topic, as_topic), (check_topic_filter, as_filter)):
        if ok:
            assert check(topic) == topic
        else:
            with pytest.raises(ValueError):
                check(topic)


@given(st.text(alphabet="ab/+#$\x00é", max_size=12))
def test_the_topic_rules_are_aiomqtts(topic: str) -> None:
    def accepted(kind: type[aiomqtt.Wildcard]) -> bool:
        try:
            kind(topic)
        except ValueError:
            return False
        return True

    legal = "\x00" not in topic  # what MQTT forbids and aiomqtt does not check
    try:
        check_topic_filter(topic)
        filter_ok = True
    except ValueError:
        filter_ok = False
    assert filter_ok == (legal and accepted(aiomqtt.Wildcard))
    try:
        check_topic(topic)
        topic_ok = True
    except ValueError:
        topic_ok = False
    assert topic_ok == (legal and not topic.startswith("$") and accepted(aiomqtt.Topic))


@pytest.mark.parametrize(
    ("config", "topic", "needle"),
    [
        (MqttPublisherConfig, "a/+", "wildcards"),
        (MqttPublisherConfig, "a/#", "wildcards"),
        (MqttPublisherConfig, "$SYS/x", "broker's"),
        (MqttPublisherConfig, "", "empty topic"),
        (MqttClientConfig, "a/#", "wildcards"),  # the base's topic is a publish topic
        (MqttSubscriberConfig, "a/#/b", "whole level"),
        (MqttSubscriberConfig, "a/b+", "whole level"),
        (MqttSubscriberConfig, "", "empty topic filter"),
        (MqttSubscriberConfig, "a\x00", "NUL"),
    ],
)
def test_a_bad_topic_is_a_field_error(config: type[MqttClientConfig], topic, needle) -> None:
    with pytest.raises(ValidationError) as info:
        config(topic=topic)
    (error,) = info.value.errors()
    assert error["loc"] == ("topic",)
    assert needle in error["msg"]


# -- the shared configuration -----------------------------------------------------------------


@pytest.mark.parametrize("config", [MqttClientConfig, MqttSubscriberConfig, MqttPublisherConfig])
@pytest.mark.parametrize(
    ("over", "loc", "needle"),
    [
        ({"url": "http://127.0.0.1"}, ("url",), "scheme"),
        ({"url": "mqtt://127.0.0.1:0"}, ("url",), "port 0"),
        ({"qos": 3}, ("qos",), ""),
        ({"keepalive_s": 0}, ("keepalive_s",), ""),
        ({"client_id": ""}, ("client_id",), ""),
        ({"ca_file": "/etc/ssl/certs/ca-certificates.crt"}, (), "only used with mqtts"),
        ({"url": "mqtt://a@127.0.0.1", "username": "b"}, (), "both in the URL"),
        ({"password": "x"}, (), "password without username"),
        ({"backoff_initial_s": 5.0, "backoff_max_s": 1.0}, (), "backoff_initial_s"),
        ({"log_interval_s": -1}, ("log_interval_s",), ""),
        ({"colour": "red"}, ("colour",), ""),
    ],
)
def test_both_edges_share_the_configuration_rules(config, over, loc, needle) -> None:
    with pytest.raises(ValidationError) as info:
        config.model_validate(over)
    (error,) = info.value.errors()
    assert error["loc"] == loc
    assert needle in error["msg"]


def test_the_edges_are_one_base() -> None:
    assert issubclass(MqttObstacleSubscriber, ReconnectingClient)
    assert issubclass(MqttPublisher, ReconnectingClient)
    assert issubclass(MqttSubscriberConfig, MqttClientConfig)
    assert issubclass(MqttPublisherConfig, MqttClientConfig)
    assert issubclass(SubscriberStats, ConnectionStats)
    assert issubclass(SubscriberStats, FeedStats)
    # one set of errors: a bad URL is a ValueError (for pydantic) and the edges' error
    assert issubclass(MqttSubscriberError, MqttEdgeError)
    assert MqttPublisherError is MqttEdgeError
    assert issubclass(BrokerUrlError, MqttEdgeError)
    assert issubclass(BrokerUrlError, ValueError)
    # sim-bridge re-exports the companion's URL parsing and back-off, not copies of them
    for name in ("DEFAULT_TOPIC", "BrokerUrl", "BrokerUrlError", "backoff_delays"):
        assert getattr(sim_mqtt, name) is getattr(mqtt_base, name)
    assert sim_mqtt.parse_broker_url is mqtt_base.parse_broker_url


def test_the_companion_side_imports_no_simulator_and_the_replay_no_aiomqtt() -> None:
    code = (
        "import sys\n"
        "import companion.replay.openloop\n"
        "assert not [m for m in sys.modules if m.startswith('aiomqtt')], 'aiomqtt'\n"
        "import companion.io.mqtt, companion.obstacles.feed\n"
        "assert not [m for m in sys.modules if m.startswith('sim_bridge')], 'sim_bridge'\n"
    )
    done = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=60, check=False
    )
    assert done.returncode == 0, done.stderr


def test_construction_checks_the_config_and_loads_tls_without_io(tmp_path) -> None:
    assert Probe().url == mqtt_base.BrokerUrl("mqtt", "127.0.0.1", 1883)
    assert Probe().stats == ProbeStats()
    with pytest.raises(MqttEdgeError, match="config: must be an MqttClientConfig, got dict"):
        Probe(config={"url": "mqtt://127.0.0.1"})  # type: ignore[arg-type]
    bad = tmp_path / "ca.pem"
    bad.write_text("not a certificate")
    with pytest.raises(MqttEdgeError, match="ca_file"):
        Probe(config=MqttClientConfig(url="mqtts://127.0.0.1", ca_file=bad))
    # credentials: from the URL or from the fields
    assert Probe(config=MqttClientConfig(url="mqtt://u:p@127.0.0.1"))._password == "p"
    fields = Probe(config=MqttClientConfig(username="u", password="secret"))
    assert (fields._username, fields._password) == ("u", "secret")


# -- waiting, trouble ---------------------------------------------------------------------------


async def test_wait_until_wakes_on_every_change_and_returns_a_snapshot() -> None:
    edge = Probe()
    waiter = asyncio.create_task(edge.wait_until(lambda s: s.connects >= 2))
    await asyncio.sleep(0)
    edge.stats.connects = 1
    edge._notify()
    await asyncio.sleep(0)
    assert not waiter.done()
    edge.stats.connects = 2
    edge._notify()
    async with asyncio.timeout(WAIT_S):
        got = await waiter
    assert got == edge.stats
    assert got is not edge.stats
    assert edge._waiters == []


def test_trouble_is_kept_and_logged_at_a_bounded_rate(caplog) -> None:
    edge = Probe(config=MqttClientConfig(log_interval_s=10.0))
    with caplog.at_level(logging.WARNING, logger="companion.io.mqtt_base"):
        edge._trouble("first", 100.0)
        edge._trouble("second", 105.0)  # within the interval: kept, not logged
        edge._trouble("third", 110.0)
    assert edge.stats.last_error == "third"
    assert [r.getMessage() for r in caplog.records] == [
        "MQTT probe: first (connect failures 0, disconnects 0)",
        "MQTT probe: third (connect failures 0, disconnects 0)",
    ]


# -- against a real broker ---------------------------------------------------------------------


async def test_sessions_reconnect_with_backoff_and_are_counted(mqtt_broker: MosquittoBroker):
    edge = probe(mqtt_broker.url)
    async with running(edge):
        await until(edge, lambda s: s.sessions == 1 and s.connected)
        with pytest.raises(MqttEdgeError, match="this probe is already running"):
            await edge.run(asyncio.get_running_loop().time)
        mqtt_broker.stop()
        await until(edge, lambda s: s.disconnects == 1 and not s.connected)
        await until(edge, lambda s: s.connect_failures >= 2)  # retried with back-off
        assert "cannot connect" in (edge.stats.last_error or "")
        mqtt_broker.start()  # the same port
        stats = await until(edge, lambda s: s.sessions == 2 and s.connected)
    assert (stats.connects, stats.reconnects, stats.disconnects) == (2, 1, 1)
    assert not edge.stats.connected  # cancelled
    assert edge.stats.disconnects == 2  # the broker's restart, then our own stop
    assert not edge._running


async def test_a_session_ending_by_mqtt_error_reconnects(mqtt_broker: MosquittoBroker):
    class Refused(Probe):
        async def run(self, clock) -> None:
            async def session(client: aiomqtt.Client) -> None:
                self.stats.sessions += 1
                self._notify()
                raise aiomqtt.MqttError("not today")

            await self._run(clock, session)

    edge = Refused(config=MqttClientConfig(url=mqtt_broker.url, **FAST))
    async with running(edge):
        stats = await until(edge, lambda s: s.sessions >= 2)
    assert stats.reconnects >= 1
    assert stats.disconnects >= 1
    assert stats.connect_failures == 0


# -- the feed applier (pure) -------------------------------------------------------------------


def test_the_feed_applier_checks_its_settings() -> None:
    for bad in (
        {"source": ""},
        {"default_ttl_s": 0.0},
        {"default_ttl_s": float("nan")},
        {"default_ttl_s": True},
        {"home_wgs84": (95.0, 0.0, 0.0)},
        {"home_wgs84": (0.0, 181.0, 0.0)},
        {"on_trouble": 1},
        {"stats": ConnectionStats()},
    ):
        with pytest.raises(FeedApplierError):
            FeedApplier(**bad)
    assert issubclass(FeedApplierError, ValueError)
    assert check_home((47.0, 8.0, 500.0)) == (47.0, 8.0, 500.0)
    assert check_home(None) is None


def test_the_feed_applier_counts_and_reports_trouble() -> None:
    store = ObstacleStore(default_ttl_s=5.0, max_obstacles=100)
    troubles: list[tuple[str, float]] = []
    applier = FeedApplier(
        source="mqtt", default_ttl_s=2.0, on_trouble=lambda m, t: troubles.append((m, t))
    )
    assert applier.apply(store, feed(0), 0.0)
    assert applier.apply(store, feed(3, ids=("b",), ttl_s=None), 0.5)  # a gap of two
    assert store.snapshot(0.5).ids == ("b",)
    assert store.snapshot(2.5).ids == ()  # the default TTL (2 s)
    assert not applier.apply(store, b"[1, 2", 1.0)
    s = applier.stats
    assert (s.messages, s.valid, s.obstacles, s.seq_gaps) == (3, 2, 3, 2)
    assert s.bad == {PayloadProblem.NOT_JSON: 1}
    assert s.last_message_s == 1.0
    assert [t for _, t in troubles] == [1.0]
    assert troubles[0][0].startswith("bad payload: ")
    snap = s.snapshot()
    snap.bad.clear()
    assert s.bad == {PayloadProblem.NOT_JSON: 1}
    wgs = json.dumps({
        "schema": "fpid-apfm/obstacles", "version": 1, "seq": 0, "t_s": 0.0, "frame": "WGS84",
        "obstacles": [{"id": "w", "position_wgs84": [47.0, 8.0, 520.0], "radius_m": 1.0}],
    }).encode()  # fmt: skip
    assert not applier.apply(store, wgs, 3.0)  # no home: unusable
    assert FeedApplier(home_wgs84=(47.0, 8.0, 500.0)).apply(store, wgs, 3.0)


def test_the_subscribers_counters_are_its_feeds() -> None:
    sub = MqttObstacleSubscriber(config=MqttSubscriberConfig(default_ttl_s=2.0, source="feed"))
    assert sub.feed.stats is sub.stats
    assert (sub.feed.source, sub.feed.default_ttl_s) == ("feed", 2.0)
    store = ObstacleStore(default_ttl_s=5.0, max_obstacles=100)
    assert not sub.handle_payload(store, b"\xff", 0.0)
    assert sub.stats.bad == {PayloadProblem.NOT_UTF8: 1}
    assert (sub.stats.last_error or "").startswith("bad payload: ")  # through the base
    snap = sub.stats.snapshot()
    assert isinstance(snap, SubscriberStats)
    snap.bad.clear()
    assert sub.stats.bad == {PayloadProblem.NOT_UTF8: 1}
