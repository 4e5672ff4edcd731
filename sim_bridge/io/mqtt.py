"""The MQTT publisher edge (asyncio, aiomqtt >=2.5,<3): the obstacle feed onto a broker.

Theory of operation
-------------------
The simulation hands payloads to :meth:`MqttPublisher.offer` (synchronous, O(1), never
waits, never raises for broker trouble) and :meth:`MqttPublisher.run` publishes them::

    publisher = MqttPublisher(config=MqttPublisherConfig(url="mqtt://127.0.0.1:1883"))
    async with asyncio.TaskGroup() as tg:
        tg.create_task(publisher.run(), name="mqtt-publisher")
        ...  # the simulation calls publisher.offer(payload) whenever it has one

It is the companion's :class:`~companion.io.mqtt_base.ReconnectingClient` (configuration,
TLS, sessions, reconnecting with back-off, the connection counters, ``wait_until``,
bounded warnings: see there); what it adds is the slot and the publishing.

* **Latest-value slot.** ``offer`` puts the payload in a one-entry slot. A payload still in
  the slot when a newer one arrives is replaced and counted in ``stats.dropped``: when the
  broker is slow or absent, or payloads come faster than ``rate_hz``, the oldest snapshots
  go, memory stays bounded and the simulation never waits. A payload that waited longer
  than ``max_age_s`` (wall clock) when its turn comes is discarded (``stats.expired``), so
  a reconnect does not publish old positions as news.
* **Rate.** At most ``rate_hz`` publishes per second of wall-clock time, in phase (the
  next publish is one period after the previous slot, or after the previous publish when
  that was late). Nothing is re-sent: with no new payload, nothing is published.
* **Sessions.** Inside each session one ``asyncio.TaskGroup`` runs two named tasks: the
  publish loop and a watcher iterating ``client.messages`` (nothing is subscribed, so it
  only ever ends, with ``MqttError``, when the broker goes away). A session also ends
  when a publish fails or is not completed within ``publish_timeout_s`` (for QoS 0 when it
  is written to the socket, for QoS 1 and 2 when the broker acknowledges it); the payload
  it was sending goes back into the slot unless a newer one is already there (then it
  counts as dropped). Every offered payload is counted exactly once: published, dropped,
  expired, or still pending (see :class:`PublisherStats`).
* **Reconnecting and stopping** are the base's: back-off from ``backoff_initial_s``
  doubling to ``backoff_max_s``, reset by a connection (``stats.reconnects`` counts those
  after the first); cancel the task running :meth:`run` to stop (a connection attempt in
  progress is let finish, bounded by ``connect_timeout_s``, and closed; a live session
  sends DISCONNECT; a failed attempt's socket is closed as well, so a stalled broker that
  wakes up later finds no forgotten connections). (One leak is paho-mqtt's own: when a
  TLS handshake fails it drops the socket without closing it, and the garbage collector
  closes it.) Warnings are timed on the wall clock (``time.monotonic``).
* **Errors.** Bad configuration fails before any I/O: building :class:`MqttPublisherConfig`
  raises pydantic's ``ValidationError`` naming the field (a URL's message comes from
  :class:`BrokerUrlError`, a ``ValueError``; :func:`parse_broker_url` raises it directly;
  the topic is checked with aiomqtt's ``Topic``: no wildcards, and not a ``$`` topic), and
  building the publisher raises :class:`MqttPublisherError` for a CA file that cannot be
  loaded. Running one publisher twice at once raises :class:`MqttPublisherError`. Broker
  trouble never raises from ``offer`` or ``run``: it is counted in
  :class:`PublisherStats` and logged at most once per ``log_interval_s``.

The URL rules, :data:`DEFAULT_TOPIC`, :class:`BrokerUrl`, :func:`parse_broker_url` and
:func:`backoff_delays` are :mod:`companion.io.mqtt_base`'s (the companion never imports
sim-bridge); they are re-exported here. :class:`MqttPublisherError` is
:class:`~companion.io.mqtt_base.MqttEdgeError` under the publisher's name, so that a
:class:`BrokerUrlError` is one.
"""

from __future__ import annotations

import asyncio
import logging
import math
import time
from dataclasses import dataclass
from typing import ClassVar

import aiomqtt
from pydantic import Field

from companion.io.mqtt_base import (
    DEFAULT_TOPIC,
    BrokerUrl,
    BrokerUrlError,
    ConnectionStats,
    MqttClientConfig,
    MqttEdgeError,
    ReconnectingClient,
    backoff_delays,
    parse_broker_url,
)

__all__ = [
    "DEFAULT_TOPIC",
    "BrokerUrl",
    "BrokerUrlError",
    "MqttPublisher",
    "MqttPublisherConfig",
    "MqttPublisherError",
    "PublisherStats",
    "backoff_delays",
    "parse_broker_url",
]

logger = logging.getLogger(__name__)

#: the publisher's errors: misuse or bad configuration, never broker trouble (a
#: BrokerUrlError is one)
MqttPublisherError = MqttEdgeError


# -- configuration --------------------------------------------------------------------------


class MqttPublisherConfig(MqttClientConfig):
    retain: bool = Field(False, description="ask the broker to keep the last payload")
    rate_hz: float = Field(10.0, gt=0, le=1000, description="most publishes per second")
    publish_timeout_s: float = Field(5.0, gt=0, le=300, description="s, per publish")
    max_age_s: float | None = Field(2.0, gt=0, description="s; older payloads are discarded")


# -- counters -------------------------------------------------------------------------------


@dataclass(slots=True)
class PublisherStats(ConnectionStats):
    """Counters. Every offered payload ends in exactly one of published, dropped or expired,
    or is still pending: ``offered == published + dropped + expired + pending`` whenever no
    publish is in flight (and always once :meth:`MqttPublisher.run` has stopped). A session
    also ends (``disconnects``) when a publish fails or times out."""

    offered: int = 0  # payloads handed to offer()
    published: int = 0  # written to the socket (QoS 0) or acknowledged (QoS 1, 2)
    dropped: int = 0  # superseded by a newer payload before it could be published
    expired: int = 0  # older than max_age_s when their turn came
    publish_failures: int = 0  # publishes that failed or timed out


# -- the publisher --------------------------------------------------------------------------


class MqttPublisher(ReconnectingClient[MqttPublisherConfig, PublisherStats]):
    """Publishes the latest offered payload on one topic (see the module notes)."""

    error: ClassVar[type[MqttEdgeError]] = MqttPublisherError
    role: ClassVar[str] = "publisher"
    log_name: ClassVar[str] = "MQTT"
    logger: ClassVar[logging.Logger] = logger

    def __init__(self, *, config: MqttPublisherConfig | None = None) -> None:
        super().__init__(config=config, config_type=MqttPublisherConfig, stats=PublisherStats())
        self._slot: bytes | None = None
        self._slot_s = 0.0
        self._ready: asyncio.Event | None = None

    # -- the simulation's side ----------------------------------------------------------------

    def offer(self, payload: bytes) -> None:
        """Make ``payload`` the next to publish (replacing, and counting, an unsent one).

        Call it from the event loop's thread (the simulation's tick); it never waits.
        """
        if not isinstance(payload, bytes | bytearray):
            raise TypeError(f"payload: bytes, not {type(payload).__name__}")
        self.stats.offered += 1
        if self._slot is not None:
            self.stats.dropped += 1
        self._slot = bytes(payload)
        self._slot_s = time.monotonic()
        if self._ready is not None:
            self._ready.set()
        self._notify()

    @property
    def pending(self) -> bool:
        """Whether a payload is waiting in the slot."""
        return self._slot is not None

    # -- the task -----------------------------------------------------------------------------

    async def run(self) -> None:
        """Connect, publish, reconnect, until cancelled. Never returns otherwise."""
        await self._run(time.monotonic, self._serve)

    def _started(self) -> None:
        self._ready = asyncio.Event()
        if self._slot is not None:
            self._ready.set()

    def _stopped(self) -> None:
        self._ready = None

    def _counters(self) -> str:
        s = self.stats
        return (
            f"connect failures {s.connect_failures}, disconnects {s.disconnects}, "
            f"dropped {s.dropped}"
        )

    async def _serve(self, client: aiomqtt.Client) -> None:
        async with asyncio.TaskGroup() as tg:
            tg.create_task(self._watch(client), name="mqtt-watch")
            tg.create_task(self._publish_loop(client), name="mqtt-publish")

    @staticmethod
    async def _watch(client: aiomqtt.Client) -> None:
        async for _ in client.messages:  # nothing is subscribed: this ends by disconnecting
            pass
        raise aiomqtt.MqttError("message stream ended")  # pragma: no cover - aiomqtt raises

    async def _publish_loop(self, client: aiomqtt.Client) -> None:
        cfg = self.config
        ready = self._ready
        assert ready is not None
        period = 1.0 / cfg.rate_hz
        next_s = -math.inf
        me = asyncio.current_task()
        while True:
            # aiomqtt's publish can swallow a cancellation that lands inside it; a task that
            # was asked to stop must not go back to waiting for the next payload
            if me is not None and me.cancelling():
                raise asyncio.CancelledError
            await ready.wait()
            now = time.monotonic()
            if now < next_s:
                await asyncio.sleep(next_s - now)  # the rate cap; newer offers replace the slot
            payload, offered_s = self._slot, self._slot_s
            self._slot = None
            ready.clear()
            if payload is None:
                continue
            started = time.monotonic()
            if cfg.max_age_s is not None and started - offered_s > cfg.max_age_s:
                self.stats.expired += 1
                self._notify()
                continue
            try:
                await client.publish(
                    cfg.topic,
                    payload,
                    qos=cfg.qos,
                    retain=cfg.retain,
                    timeout=cfg.publish_timeout_s,
                )
            except aiomqtt.MqttError:
                self.stats.publish_failures += 1
                self._put_back(payload, offered_s)
                raise
            except asyncio.CancelledError:
                self._put_back(payload, offered_s)
                raise
            self.stats.published += 1
            self._notify()
            next_s = max(next_s, started) + period

    def _put_back(self, payload: bytes, offered_s: float) -> None:
        """A payload that was not published: next in line again, unless a newer one is."""
        if self._slot is None:
            self._slot, self._slot_s = payload, offered_s
            if self._ready is not None:
                self._ready.set()
        else:
            self.stats.dropped += 1
