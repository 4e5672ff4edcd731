"""The MQTT subscriber edge (asyncio, aiomqtt >=2.5,<3): the obstacle feed into the store.

Theory of operation
-------------------
:meth:`MqttObstacleSubscriber.run` connects to one broker, subscribes to one topic filter
and turns every message into obstacles in an
:class:`~companion.obstacles.store.ObstacleStore`, until it is cancelled::

    sub = MqttObstacleSubscriber(config=MqttSubscriberConfig(url="mqtt://127.0.0.1:1883"))
    async with asyncio.TaskGroup() as tg:
        tg.create_task(sub.run(store, clock=loop.time), name="mqtt-obstacles")
        ...  # the control loop reads store.snapshot(clock()) every tick

It is a :class:`~companion.io.mqtt_base.ReconnectingClient` (configuration, TLS,
sessions, reconnecting with back-off, the connection counters, ``wait_until``, bounded
warnings: see there); what it adds is the subscription and what a message does.

* **The seam.** ``run(store, clock)``: the store is the one place obstacles meet, and the
  clock (the daemon's monotonic seconds, injected) stamps each message on arrival, so the
  TTLs count in the same time as the control loop's. All of a message's work is the
  synchronous :meth:`~MqttObstacleSubscriber.handle_payload`, usable (and tested) without
  a broker: the optional ``on_payload(raw, now_s)`` hook (the daemon records every
  payload there, at the point it is applied: :mod:`companion.obstacles.feed_record`),
  then :meth:`companion.obstacles.feed.FeedApplier.apply` (decode, to obstacles, into the
  store as a whole snapshot of the feed's source, per-obstacle TTLs, ``default_ttl_s``,
  ``home_wgs84`` for WGS84 feeds; the replay applies recorded payloads with the same
  class). The applier counts into ``sub.stats`` itself: :class:`SubscriberStats` is both
  a :class:`~companion.obstacles.feed.FeedStats` and a
  :class:`~companion.io.mqtt_base.ConnectionStats`.
* **Bad input.** A payload that does not decode is counted in ``stats.bad`` by
  :class:`~companion.obstacles.schema.PayloadProblem` kind and dropped; obstacles the store
  refuses are counted in ``stats.rejected``. Both are warnings, logged at most once per
  ``log_interval_s`` (of the injected clock) with the counters. Nothing a broker or a
  publisher sends stops :meth:`run`. ``stats.seq_gaps`` counts messages missed.
* **Sessions.** Connect (``connect_timeout_s``), subscribe (a refused subscription ends
  the session; ``stats.subscriptions`` counts those granted), then iterate
  ``client.messages`` until the broker goes away (``MqttError``), re-arming TCP_QUICKACK
  after each (:func:`~companion.io.mqtt_client.quick_ack`). Then the back-off and a new
  session. While no broker is there nothing is written to the store, so its obstacles
  expire by their TTL and the daemon sees the source fall silent (``store.feed_lost``).
* **Bounded.** aiomqtt's incoming queue holds at most ``max_queued_messages``; when it is
  full aiomqtt discards the *arriving* message (and logs it; it is not in these counters).
  Each message is handled synchronously as it is taken, so the queue only fills when the
  event loop is starved. A payload is at most 1 MiB
  (``decode_payload`` refuses more before parsing).
* **Stopping.** Cancel the task (see the base). :meth:`run` never returns otherwise and
  never raises for broker trouble; running one subscriber twice at once raises
  :class:`MqttSubscriberError`.

Configuration is validated before any I/O (:class:`MqttSubscriberConfig`, pydantic, a
:class:`~companion.io.mqtt_base.MqttClientConfig`): the broker URL
(:func:`~companion.io.mqtt_base.parse_broker_url`: ``mqtt://`` or ``mqtts://`` with a CA
file, credentials in the URL or the fields, not both), the topic filter by aiomqtt's
``Wildcard`` rules, the home by :func:`~companion.obstacles.feed.check_home`.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Any, ClassVar, Self

import aiomqtt
from pydantic import Field, field_validator

from companion.io.mqtt_base import (
    ConnectionStats,
    MqttClientConfig,
    MqttEdgeError,
    ReconnectingClient,
)
from companion.io.mqtt_client import quick_ack
from companion.obstacles.feed import FeedApplier, FeedStats, check_home
from companion.obstacles.store import ObstacleStore

__all__ = [
    "MqttObstacleSubscriber",
    "MqttSubscriberConfig",
    "MqttSubscriberError",
    "SubscriberStats",
]

logger = logging.getLogger(__name__)


class MqttSubscriberError(MqttEdgeError):
    """The subscriber was misused or misconfigured (never broker or payload trouble)."""


class MqttSubscriberConfig(MqttClientConfig):
    topic_is_filter: ClassVar[bool] = True

    default_ttl_s: float | None = Field(
        None, gt=0, le=3600, description="s, obstacles without ttl_s (None: the store's)"
    )
    source: str = Field("mqtt", min_length=1, max_length=64, description="the store's source")
    home_wgs84: tuple[float, float, float] | None = Field(
        None, description="lat deg, lon deg, alt m AMSL of the local origin (WGS84 feeds)"
    )
    max_queued_messages: int = Field(1000, ge=1, le=1_000_000)

    @field_validator("home_wgs84")
    @classmethod
    def _home(cls, v: tuple[float, float, float] | None) -> tuple[float, float, float] | None:
        return check_home(v)


@dataclass(slots=True)
class SubscriberStats(ConnectionStats, FeedStats):
    """The feed's counters and the connection's: ``messages == valid + sum(bad.values())``."""

    subscriptions: int = 0  # subscriptions the broker granted (one per session)

    def snapshot(self) -> Self:
        return replace(self, bad=dict(self.bad))


class MqttObstacleSubscriber(ReconnectingClient[MqttSubscriberConfig, SubscriberStats]):
    """Feeds an ObstacleStore from one MQTT topic filter (see the module notes)."""

    error: ClassVar[type[MqttEdgeError]] = MqttSubscriberError
    role: ClassVar[str] = "subscriber"
    log_name: ClassVar[str] = "MQTT obstacles"
    logger: ClassVar[logging.Logger] = logger

    def __init__(
        self,
        *,
        config: MqttSubscriberConfig | None = None,
        on_payload: Callable[[bytes, float], None] | None = None,
    ) -> None:
        super().__init__(config=config, config_type=MqttSubscriberConfig, stats=SubscriberStats())
        if on_payload is not None and not callable(on_payload):
            raise MqttSubscriberError("on_payload: a callable (raw, now_s) or None")
        self.on_payload = on_payload
        cfg = self.config
        self.feed = FeedApplier(
            source=cfg.source,
            default_ttl_s=cfg.default_ttl_s,
            home_wgs84=cfg.home_wgs84,
            on_trouble=self._trouble,
            stats=self.stats,
        )

    # -- one message (synchronous; no broker needed) -------------------------------------------

    def handle_payload(self, store: ObstacleStore, raw: bytes, now_s: float) -> bool:
        """Decode ``raw`` and put its obstacles in ``store`` at ``now_s``; False if refused.

        ``on_payload(raw, now_s)``, when given, is called first, for every payload: the
        point where the feed is applied (the flight recorder's hook; it must not raise).
        """
        if self.on_payload is not None:
            self.on_payload(raw, now_s)
        taken = self.feed.apply(store, raw, now_s)
        self._notify()
        return taken

    # -- the task -----------------------------------------------------------------------------

    async def run(self, store: ObstacleStore, clock: Callable[[], float]) -> None:
        """Subscribe, feed ``store``, reconnect, until cancelled. Never returns otherwise."""
        if not isinstance(store, ObstacleStore):
            raise MqttSubscriberError(f"store: an ObstacleStore, not {type(store).__name__}")
        if not callable(clock):
            raise MqttSubscriberError("clock: a callable returning monotonic seconds")

        async def session(client: aiomqtt.Client) -> None:
            await self._serve(client, store, clock)

        await self._run(clock, session)

    def _max_queued_incoming(self) -> int | None:
        return self.config.max_queued_messages

    async def _serve(
        self, client: aiomqtt.Client, store: ObstacleStore, clock: Callable[[], float]
    ) -> None:
        cfg = self.config
        granted: Any = await client.subscribe(cfg.topic, qos=cfg.qos, timeout=cfg.connect_timeout_s)
        codes = [int(getattr(g, "value", g)) for g in granted]
        if any(c >= 0x80 for c in codes):
            raise aiomqtt.MqttError(f"subscription to {cfg.topic!r} refused ({codes})")
        self.stats.subscriptions += 1
        self._notify()
        ack = quick_ack(client)
        async for message in client.messages:
            ack()
            payload = message.payload
            raw = payload if isinstance(payload, bytes | bytearray) else str(payload).encode()
            self.handle_payload(store, bytes(raw), clock())

    def _counters(self) -> str:
        s = self.stats
        bad = {k.value: v for k, v in s.bad.items()}
        return f"bad payloads {bad}, rejected {s.rejected}, connect failures {s.connect_failures}"
