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

* **The seam.** ``run(store, clock)``: the store is the one place obstacles meet, and the
  clock (the daemon's monotonic seconds, injected) stamps each message on arrival, so the
  TTLs count in the same time as the control loop's. All of a message's work is the
  synchronous :meth:`~MqttObstacleSubscriber.handle_payload`, usable (and tested) without
  a broker: ``decode_payload`` -> ``to_obstacle_set(home_wgs84=...)`` -> ``store.upsert(
  source, obstacles, now_s, ttl_s=per-obstacle TTLs, scan=feed.source)``, preceded by the
  optional ``on_payload(raw, now_s)`` hook (the daemon records every payload there, at the
  point it is applied: :mod:`companion.obstacles.feed_record`). A feed is a whole
  snapshot, so an obstacle missing from a publisher's newer message is removed at once
  (the scan key is the feed's ``source`` field, so two publishers on one topic do not
  erase each other); each obstacle's TTL is its ``ttl_s``, else ``default_ttl_s``, else
  the store's default.
* **Bad input.** A payload that does not decode is counted in ``stats.bad`` by
  :class:`~companion.obstacles.schema.PayloadProblem` kind (WGS84 feeds without a
  configured home count as ``unusable``) and dropped; obstacles the store refuses are
  counted there. Warnings are logged at most once per ``log_interval_s`` (of the injected
  clock) with the counters. Nothing a broker or a publisher sends stops :meth:`run`.
  ``seq`` is watched per feed source: ``stats.seq_gaps`` counts messages missed (a
  restarted publisher starting again from 0 is not a gap).
* **Sessions and reconnecting.** A session is one fresh ``aiomqtt.Client`` (re-entering is
  how aiomqtt reconnects): connect (``connect_timeout_s``), subscribe (a refused
  subscription ends the session), then iterate ``client.messages`` until the broker goes
  away (``MqttError``). Then wait and retry: from ``backoff_initial_s``, doubling up to
  ``backoff_max_s`` (:func:`sim_bridge.io.mqtt.backoff_delays`), reset by a successful
  connection. Counters: ``connects`` (the first included), ``reconnects`` (the others),
  ``connect_failures``, ``disconnects``, ``connected``, ``last_error``. While no broker
  is there nothing is written to the store, so its obstacles expire by their TTL and the
  daemon sees the source fall silent (``store.feed_lost``).
* **Bounded.** aiomqtt's incoming queue holds at most ``max_queued_messages``; when it is
  full aiomqtt discards the *arriving* message (and logs it; it is not in these counters).
  Each message is handled synchronously as it is taken, so the queue only fills when the
  event loop is starved. A payload is at most 1 MiB
  (``decode_payload`` refuses more before parsing).
* **Stopping.** Cancel the task. A connection attempt in progress is let finish (aiomqtt
  connects in an executor thread) and then closed, as is a failed attempt's socket; a live
  session sends DISCONNECT. :meth:`run` never returns otherwise and never raises for
  broker trouble; running one subscriber twice at once raises :class:`MqttSubscriberError`.

Configuration is validated before any I/O (:class:`MqttSubscriberConfig`, pydantic): the
broker URL with the SITL publisher's parser (:func:`sim_bridge.io.mqtt.parse_broker_url`:
``mqtt://`` or ``mqtts://`` with a CA file, credentials in the URL or the fields, not
both), the topic filter by MQTT's wildcard rules.
"""

from __future__ import annotations

import asyncio
import logging
import math
import ssl
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Final, Literal, Self

import aiomqtt
from pydantic import Field, SecretStr, field_validator, model_validator

from companion.config import StrictModel
from companion.errors import CompanionError
from companion.io.mqtt_client import (
    TCP_NODELAY_OPTIONS,
    enter_client,
    leave_client,
    quick_ack,
)
from companion.obstacles.schema import PayloadError, PayloadProblem, decode_payload
from companion.obstacles.store import ObstacleStore
from sim_bridge.io.mqtt import DEFAULT_TOPIC, BrokerUrl, backoff_delays, parse_broker_url

__all__ = [
    "MqttObstacleSubscriber",
    "MqttSubscriberConfig",
    "MqttSubscriberError",
    "SubscriberStats",
]

_MAX_TOPIC_BYTES: Final = 65535

logger = logging.getLogger(__name__)


class MqttSubscriberError(CompanionError):
    """The subscriber was misused or misconfigured (never broker or payload trouble)."""


class MqttSubscriberConfig(StrictModel):
    url: str = Field("mqtt://127.0.0.1:1883", description="mqtt://HOST[:PORT] or mqtts://")
    topic: str = Field(DEFAULT_TOPIC, description="topic filter (+ and # allowed)")
    qos: Literal[0, 1, 2] = 0
    username: str | None = Field(None, min_length=1)
    password: SecretStr | None = None
    ca_file: Path | None = Field(None, description="CA bundle for mqtts:// (default: system)")
    client_id: str | None = Field(None, min_length=1, max_length=128)
    keepalive_s: int = Field(30, ge=1, le=65535, description="s")
    connect_timeout_s: float = Field(5.0, gt=0, le=300, description="s, per attempt")
    backoff_initial_s: float = Field(0.5, gt=0, le=3600, description="s")
    backoff_max_s: float = Field(30.0, gt=0, le=3600, description="s")
    default_ttl_s: float | None = Field(
        None, gt=0, le=3600, description="s, obstacles without ttl_s (None: the store's)"
    )
    source: str = Field("mqtt", min_length=1, max_length=64, description="the store's source")
    home_wgs84: tuple[float, float, float] | None = Field(
        None, description="lat deg, lon deg, alt m AMSL of the local origin (WGS84 feeds)"
    )
    max_queued_messages: int = Field(1000, ge=1, le=1_000_000)
    log_interval_s: float = Field(10.0, ge=0, description="s between repeated warnings")

    @field_validator("url")
    @classmethod
    def _url(cls, v: str) -> str:
        parse_broker_url(v)
        return v

    @field_validator("topic")
    @classmethod
    def _topic(cls, v: str) -> str:
        if not v:
            raise ValueError("empty topic filter")
        if "\x00" in v:
            raise ValueError("a topic filter cannot contain NUL")
        if len(v.encode()) > _MAX_TOPIC_BYTES:
            raise ValueError(f"topic filter over {_MAX_TOPIC_BYTES} bytes")
        levels = v.split("/")
        for i, level in enumerate(levels):
            if "#" in level and (level != "#" or i != len(levels) - 1):
                raise ValueError("# must be a whole level, the last one")
            if "+" in level and level != "+":
                raise ValueError("+ must be a whole level")
        return v

    @field_validator("home_wgs84")
    @classmethod
    def _home(cls, v: tuple[float, float, float] | None) -> tuple[float, float, float] | None:
        if v is not None and not (abs(v[0]) <= 90.0 and abs(v[1]) <= 180.0):
            raise ValueError(f"home {v!r}: latitude within +-90, longitude within +-180 deg")
        return v

    @model_validator(mode="after")
    def _consistent(self) -> Self:
        url = parse_broker_url(self.url)
        if self.ca_file is not None and not url.tls:
            raise ValueError("ca_file is only used with mqtts:// URLs")
        if url.username is not None and (self.username is not None or self.password is not None):
            raise ValueError("credentials given both in the URL and in username/password")
        if self.password is not None and self.username is None:
            raise ValueError("password without username")
        if self.backoff_initial_s > self.backoff_max_s:
            raise ValueError(
                f"backoff_initial_s ({self.backoff_initial_s}) is above "
                f"backoff_max_s ({self.backoff_max_s})"
            )
        return self


@dataclass(slots=True)
class SubscriberStats:
    """Counters: ``messages == valid + sum(bad.values())`` always."""

    messages: int = 0  # payloads received
    valid: int = 0  # decoded and handed to the store
    bad: dict[PayloadProblem, int] = field(default_factory=dict)  # refused, by kind
    obstacles: int = 0  # obstacles the store took
    rejected: int = 0  # obstacles the store refused (bad values, out of order, full)
    static_shadowed: int = 0  # reports of configured (static) ids: the configuration wins
    seq_gaps: int = 0  # messages missed, from the feeds' seq numbers
    connects: int = 0  # successful connections, the first included
    reconnects: int = 0  # successful connections after the first
    connect_failures: int = 0  # connection attempts that failed
    disconnects: int = 0  # sessions that ended (broker gone, subscription refused)
    subscriptions: int = 0  # subscriptions the broker granted (one per session)
    connected: bool = False
    last_error: str | None = None
    last_message_s: float | None = None  # clock time of the last payload received

    def snapshot(self) -> SubscriberStats:
        return replace(self, bad=dict(self.bad))


class MqttObstacleSubscriber:
    """Feeds an ObstacleStore from one MQTT topic filter (see the module notes)."""

    def __init__(
        self,
        *,
        config: MqttSubscriberConfig | None = None,
        on_payload: Callable[[bytes, float], None] | None = None,
    ) -> None:
        cfg = MqttSubscriberConfig() if config is None else config
        if not isinstance(cfg, MqttSubscriberConfig):
            raise MqttSubscriberError(
                f"config: must be an MqttSubscriberConfig, got {type(cfg).__name__}"
            )
        if on_payload is not None and not callable(on_payload):
            raise MqttSubscriberError("on_payload: a callable (raw, now_s) or None")
        self.config = cfg
        self.on_payload = on_payload
        self.url: BrokerUrl = parse_broker_url(cfg.url)
        self._username = self.url.username if self.url.username is not None else cfg.username
        self._password = (
            self.url.password
            if self.url.username is not None
            else (cfg.password.get_secret_value() if cfg.password is not None else None)
        )
        self._tls = self._tls_context() if self.url.tls else None
        self.stats = SubscriberStats()
        self._seq: dict[str | None, int] = {}
        self._waiters: list[asyncio.Future[None]] = []
        self._running = False
        self._last_log_s = -math.inf

    def _tls_context(self) -> ssl.SSLContext:
        ca = self.config.ca_file
        try:
            return ssl.create_default_context(cafile=str(ca) if ca is not None else None)
        except (OSError, ssl.SSLError) as exc:
            raise MqttSubscriberError(f"ca_file = {str(ca)!r}: cannot load it: {exc}") from None

    # -- one message (synchronous; no broker needed) -------------------------------------------

    def handle_payload(self, store: ObstacleStore, raw: bytes, now_s: float) -> bool:
        """Decode ``raw`` and put its obstacles in ``store`` at ``now_s``; False if refused.

        ``on_payload(raw, now_s)``, when given, is called first, for every payload: the
        point where the feed is applied (the flight recorder's hook; it must not raise).
        """
        if self.on_payload is not None:
            self.on_payload(raw, now_s)
        s = self.stats
        s.messages += 1
        s.last_message_s = now_s
        try:
            feed = decode_payload(raw)
            obstacles = feed.to_obstacle_set(home_wgs84=self.config.home_wgs84)
        except PayloadError as exc:
            s.bad[exc.kind] = s.bad.get(exc.kind, 0) + 1
            self._trouble(f"bad payload: {exc}", now_s)
            self._notify()
            return False
        s.valid += 1
        last = self._seq.get(feed.source)
        if last is not None and feed.seq > last + 1:
            s.seq_gaps += feed.seq - last - 1
        self._seq[feed.source] = feed.seq
        default = self.config.default_ttl_s
        ttls = [o.ttl_s if o.ttl_s is not None else default for o in feed.obstacles]
        src = store.source_stats(self.config.source)
        shadowed0 = src.static_shadowed
        taken = store.upsert(
            self.config.source, obstacles, now_s, ttl_s=ttls, scan=feed.source or ""
        )
        s.obstacles += taken
        shadowed = store.source_stats(self.config.source).static_shadowed - shadowed0
        s.static_shadowed += shadowed
        refused = obstacles.count - taken - shadowed
        if refused > 0:
            s.rejected += refused
            self._trouble(f"store refused {refused} obstacles", now_s)
        self._notify()
        return True

    # -- waiting on the counters (for supervisors and tests) ----------------------------------

    async def wait_until(self, predicate: Callable[[SubscriberStats], bool]) -> SubscriberStats:
        """Wait until ``predicate(stats)`` holds (checked at every change); bound it yourself."""
        loop = asyncio.get_running_loop()
        while not predicate(self.stats):
            fut: asyncio.Future[None] = loop.create_future()
            self._waiters.append(fut)
            try:
                await fut
            finally:
                if fut in self._waiters:
                    self._waiters.remove(fut)
        return self.stats.snapshot()

    def _notify(self) -> None:
        waiters, self._waiters = self._waiters, []
        for fut in waiters:
            if not fut.done():
                fut.set_result(None)

    # -- the task -----------------------------------------------------------------------------

    async def run(self, store: ObstacleStore, clock: Callable[[], float]) -> None:
        """Subscribe, feed ``store``, reconnect, until cancelled. Never returns otherwise."""
        if not isinstance(store, ObstacleStore):
            raise MqttSubscriberError(f"store: an ObstacleStore, not {type(store).__name__}")
        if not callable(clock):
            raise MqttSubscriberError("clock: a callable returning monotonic seconds")
        if self._running:
            raise MqttSubscriberError("this subscriber is already running")
        self._running = True
        cfg = self.config
        delays = backoff_delays(cfg.backoff_initial_s, cfg.backoff_max_s)
        try:
            while True:
                client = self._new_client()
                try:
                    await enter_client(client)
                except aiomqtt.MqttError as exc:
                    self.stats.connect_failures += 1
                    self._trouble(f"cannot connect to {self.url}: {exc}", clock())
                else:
                    delays = backoff_delays(cfg.backoff_initial_s, cfg.backoff_max_s)
                    self._connected()
                    why: BaseException | None = None
                    try:
                        await self._serve(client, store, clock)
                    except aiomqtt.MqttError as exc:
                        why = exc
                    finally:
                        self.stats.connected = False
                        self.stats.disconnects += 1
                        self._notify()
                        await leave_client(client)
                    self._trouble(f"session with {self.url} ended: {why}", clock())
                await asyncio.sleep(next(delays))
        finally:
            self._running = False
            self.stats.connected = False
            self._notify()

    def _new_client(self) -> aiomqtt.Client:
        cfg = self.config
        return aiomqtt.Client(
            self.url.host,
            self.url.port,
            username=self._username,
            password=self._password,
            identifier=cfg.client_id,
            keepalive=cfg.keepalive_s,
            timeout=cfg.connect_timeout_s,
            tls_context=self._tls,
            socket_options=TCP_NODELAY_OPTIONS,
            max_queued_incoming_messages=cfg.max_queued_messages,
            logger=logger,
        )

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

    def _connected(self) -> None:
        s = self.stats
        if s.connects:
            s.reconnects += 1
            logger.info("MQTT obstacles: reconnected to %s (reconnect %d)", self.url, s.reconnects)
        else:
            logger.info("MQTT obstacles: connected to %s", self.url)
        s.connects += 1
        s.connected = True
        self._notify()

    def _trouble(self, message: str, now_s: float) -> None:
        self.stats.last_error = message
        self._notify()
        if now_s - self._last_log_s < self.config.log_interval_s:
            return
        self._last_log_s = now_s
        s = self.stats
        logger.warning(
            "MQTT obstacles: %s (bad payloads %s, rejected %d, connect failures %d)",
            message,
            {k.value: v for k, v in s.bad.items()},
            s.rejected,
            s.connect_failures,
        )
