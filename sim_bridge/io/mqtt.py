"""The MQTT publisher edge (asyncio, aiomqtt >=2.5,<3): the obstacle feed onto a broker.

Theory of operation
-------------------
The simulation hands payloads to :meth:`MqttPublisher.offer` (synchronous, O(1), never
waits, never raises for broker trouble) and :meth:`MqttPublisher.run` publishes them::

    publisher = MqttPublisher(config=MqttPublisherConfig(url="mqtt://127.0.0.1:1883"))
    async with asyncio.TaskGroup() as tg:
        tg.create_task(publisher.run(), name="mqtt-publisher")
        ...  # the simulation calls publisher.offer(payload) whenever it has one

* **Latest-value slot.** ``offer`` puts the payload in a one-entry slot. A payload still in
  the slot when a newer one arrives is replaced and counted in ``stats.dropped``: when the
  broker is slow or absent, or payloads come faster than ``rate_hz``, the oldest snapshots
  go, memory stays bounded and the simulation never waits. A payload that waited longer
  than ``max_age_s`` (wall clock) when its turn comes is discarded (``stats.expired``), so
  a reconnect does not publish old positions as news.
* **Rate.** At most ``rate_hz`` publishes per second of wall-clock time, in phase (the
  next publish is one period after the previous slot, or after the previous publish when
  that was late). Nothing is re-sent: with no new payload, nothing is published.
* **Sessions.** A session is one ``aiomqtt.Client`` (a fresh one each time: re-entering is
  how aiomqtt reconnects). Inside it one ``asyncio.TaskGroup`` runs two named tasks: the
  publish loop and a watcher iterating ``client.messages`` (nothing is subscribed, so it
  only ever ends, with ``MqttError``, when the broker goes away). A session also ends
  when a publish fails or is not completed within ``publish_timeout_s`` (for QoS 0 when it
  is written to the socket, for QoS 1 and 2 when the broker acknowledges it); the payload
  it was sending goes back into the slot unless a newer one is already there (then it
  counts as dropped). Every offered payload is counted exactly once: published, dropped,
  expired, or still pending (see :class:`PublisherStats`).
* **Reconnecting.** After a failed connection attempt (``stats.connect_failures``) or a
  lost session (``stats.disconnects``) the publisher waits, then tries again: the wait
  starts at ``backoff_initial_s`` and doubles up to ``backoff_max_s``; a successful
  connection (``stats.reconnects`` counts those after the first) resets it. No jitter:
  there is one publisher per simulation, and determinism helps the tests.
* **Stopping.** Cancel the task running :meth:`run`. A connection attempt in progress is
  allowed to finish (aiomqtt connects in an executor thread and cannot abandon it; this is
  bounded by ``connect_timeout_s``) and is then closed; a live session sends DISCONNECT
  (bounded by ``connect_timeout_s`` too). A failed attempt's socket is closed as well
  (aiomqtt 2.5 leaves it open after a CONNACK timeout), so a stalled broker that wakes up
  later finds no forgotten connections. (One leak is paho-mqtt's own: when a TLS handshake
  fails it drops the socket without closing it, and the garbage collector closes it.)
* **Errors.** Bad configuration fails before any I/O: building :class:`MqttPublisherConfig`
  raises pydantic's ``ValidationError`` naming the field (a URL's message comes from
  :class:`BrokerUrlError`, a ``ValueError``; :func:`parse_broker_url` raises it directly),
  and building the publisher raises :class:`MqttPublisherError` for a CA file that cannot
  be loaded. Running one publisher twice at once raises :class:`MqttPublisherError`.
  Broker trouble never raises from ``offer`` or ``run``: it is counted in
  :class:`PublisherStats` and logged at most once per ``log_interval_s``.

URLs: ``mqtt://HOST[:PORT]`` (default port 1883) or ``mqtts://HOST[:PORT]`` (TLS, default
8883, verified against ``ca_file`` or the system's trust store), with optional
``USER[:PASSWORD]@`` (percent-encoded) or the ``username`` / ``password`` fields, not both.
HOST is an IPv4 address, an IPv6 address in brackets or a DNS name; no path, query or
fragment.
"""

from __future__ import annotations

import asyncio
import ipaddress
import logging
import math
import re
import ssl
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Final, Literal, Self
from urllib.parse import unquote, urlsplit

import aiomqtt
from pydantic import Field, SecretStr, field_validator, model_validator

from companion.config import StrictModel
from companion.io.mqtt_client import TCP_NODELAY_OPTIONS, enter_client, leave_client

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

DEFAULT_TOPIC: Final = "fpid-apfm/obstacles"
_DEFAULT_PORTS: Final = {"mqtt": 1883, "mqtts": 8883}
_HOSTNAME_RE: Final = re.compile(
    r"^(?=.{1,253}$)([A-Za-z0-9]([A-Za-z0-9-]{0,61}[A-Za-z0-9])?)"
    r"(\.[A-Za-z0-9]([A-Za-z0-9-]{0,61}[A-Za-z0-9])?)*\.?$"
)
_MAX_TOPIC_BYTES: Final = 65535

logger = logging.getLogger(__name__)


class MqttPublisherError(Exception):
    """Base of the publisher's errors: misuse or bad configuration, never broker trouble."""


class BrokerUrlError(MqttPublisherError, ValueError):
    """A broker URL is invalid. ``text`` is the input (password hidden), ``problem`` the rule."""

    def __init__(self, text: str, problem: str) -> None:
        self.text = text
        self.problem = problem
        super().__init__(f"broker URL {text!r}: {problem} (e.g. mqtt://127.0.0.1:1883)")


# -- URLs -----------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class BrokerUrl:
    scheme: Literal["mqtt", "mqtts"]
    host: str
    port: int
    username: str | None = None
    password: str | None = field(default=None, repr=False)

    @property
    def tls(self) -> bool:
        return self.scheme == "mqtts"

    def __str__(self) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host
        user = f"{self.username}@" if self.username is not None else ""
        return f"{self.scheme}://{user}{host}:{self.port}"


def _hide_password(text: str) -> str:
    return re.sub(r"(//[^/@:]*:)[^/@]*@", r"\1***@", text)


def parse_broker_url(text: str) -> BrokerUrl:
    """Parse and validate ``mqtt://`` / ``mqtts://`` URLs; :class:`BrokerUrlError` if bad."""
    if not isinstance(text, str):
        raise BrokerUrlError(repr(text), "must be a string")
    shown = _hide_password(text)
    if text != text.strip() or not text:
        raise BrokerUrlError(shown, "empty, or surrounded by whitespace")
    if "://" not in text:
        raise BrokerUrlError(shown, "no scheme: start with mqtt:// or mqtts://")
    try:
        parts = urlsplit(text)
        port = parts.port
    except ValueError as exc:
        raise BrokerUrlError(shown, str(exc)) from None
    scheme = parts.scheme.lower()
    if scheme not in _DEFAULT_PORTS:
        raise BrokerUrlError(shown, f"scheme {parts.scheme!r}: must be mqtt or mqtts")
    if parts.path not in ("", "/") or parts.query or parts.fragment:
        raise BrokerUrlError(shown, "no path, query or fragment allowed (the topic is separate)")
    host = parts.hostname
    if not host:
        raise BrokerUrlError(shown, "no host")
    try:
        ipaddress.ip_address(host)
    except ValueError:
        if not _HOSTNAME_RE.match(host):
            raise BrokerUrlError(shown, f"host {host!r}: not an IP address or a DNS name") from None
    if port is None:
        port = _DEFAULT_PORTS[scheme]
    elif port == 0:
        raise BrokerUrlError(shown, "port 0: give the broker's port")
    username = unquote(parts.username) if parts.username is not None else None
    password = unquote(parts.password) if parts.password is not None else None
    if username == "":
        raise BrokerUrlError(shown, "empty user name")
    return BrokerUrl("mqtts" if scheme == "mqtts" else "mqtt", host, port, username, password)


# -- configuration --------------------------------------------------------------------------


class MqttPublisherConfig(StrictModel):
    url: str = Field("mqtt://127.0.0.1:1883", description="mqtt://HOST[:PORT] or mqtts://")
    topic: str = Field(DEFAULT_TOPIC, description="no wildcards, not a $ topic")
    qos: Literal[0, 1, 2] = 0
    retain: bool = Field(False, description="ask the broker to keep the last payload")
    rate_hz: float = Field(10.0, gt=0, le=1000, description="most publishes per second")
    username: str | None = Field(None, min_length=1)
    password: SecretStr | None = None
    ca_file: Path | None = Field(None, description="CA bundle for mqtts:// (default: system)")
    client_id: str | None = Field(None, min_length=1, max_length=128)
    keepalive_s: int = Field(30, ge=1, le=65535, description="s")
    connect_timeout_s: float = Field(5.0, gt=0, le=300, description="s, per attempt")
    publish_timeout_s: float = Field(5.0, gt=0, le=300, description="s, per publish")
    backoff_initial_s: float = Field(0.5, gt=0, le=3600, description="s")
    backoff_max_s: float = Field(30.0, gt=0, le=3600, description="s")
    max_age_s: float | None = Field(2.0, gt=0, description="s; older payloads are discarded")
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
            raise ValueError("empty topic")
        if "+" in v or "#" in v:
            raise ValueError("a publish topic cannot contain the wildcards + or #")
        if "\x00" in v:
            raise ValueError("a topic cannot contain NUL")
        if v.startswith("$"):
            raise ValueError("topics starting with $ are the broker's")
        if len(v.encode()) > _MAX_TOPIC_BYTES:
            raise ValueError(f"topic over {_MAX_TOPIC_BYTES} bytes")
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


# -- counters -------------------------------------------------------------------------------


@dataclass(slots=True)
class PublisherStats:
    """Counters. Every offered payload ends in exactly one of published, dropped or expired,
    or is still pending: ``offered == published + dropped + expired + pending`` whenever no
    publish is in flight (and always once :meth:`MqttPublisher.run` has stopped)."""

    offered: int = 0  # payloads handed to offer()
    published: int = 0  # written to the socket (QoS 0) or acknowledged (QoS 1, 2)
    dropped: int = 0  # superseded by a newer payload before it could be published
    expired: int = 0  # older than max_age_s when their turn came
    connects: int = 0  # successful connections, the first included
    reconnects: int = 0  # successful connections after the first
    connect_failures: int = 0  # connection attempts that failed
    disconnects: int = 0  # sessions that ended (broker gone, publish failed or timed out)
    publish_failures: int = 0  # publishes that failed or timed out
    connected: bool = False
    last_error: str | None = None

    def snapshot(self) -> PublisherStats:
        return replace(self)


# -- the publisher --------------------------------------------------------------------------


def backoff_delays(initial_s: float, max_s: float) -> Iterator[float]:
    """The waits before successive reconnection attempts: doubling from ``initial_s``, capped."""
    delay = initial_s
    while True:
        yield min(delay, max_s)
        delay = min(delay * 2.0, max_s)


class MqttPublisher:
    """Publishes the latest offered payload on one topic (see the module notes)."""

    def __init__(self, *, config: MqttPublisherConfig | None = None) -> None:
        cfg = MqttPublisherConfig() if config is None else config
        if not isinstance(cfg, MqttPublisherConfig):
            raise MqttPublisherError(
                f"config: must be an MqttPublisherConfig, got {type(cfg).__name__}"
            )
        self.config = cfg
        self.url = parse_broker_url(cfg.url)
        self._username = self.url.username if self.url.username is not None else cfg.username
        self._password = (
            self.url.password
            if self.url.username is not None
            else (cfg.password.get_secret_value() if cfg.password is not None else None)
        )
        self._tls = self._tls_context() if self.url.tls else None
        self.stats = PublisherStats()
        self._slot: bytes | None = None
        self._slot_s = 0.0
        self._ready: asyncio.Event | None = None
        self._waiters: list[asyncio.Future[None]] = []
        self._running = False
        self._last_log_s = -math.inf

    def _tls_context(self) -> ssl.SSLContext:
        ca = self.config.ca_file
        try:
            return ssl.create_default_context(cafile=str(ca) if ca is not None else None)
        except (OSError, ssl.SSLError) as exc:
            raise MqttPublisherError(f"ca_file = {str(ca)!r}: cannot load it: {exc}") from None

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

    async def wait_until(self, predicate: Callable[[PublisherStats], bool]) -> PublisherStats:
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

    async def run(self) -> None:
        """Connect, publish, reconnect, until cancelled. Never returns otherwise."""
        if self._running:
            raise MqttPublisherError("this publisher is already running")
        self._running = True
        self._ready = asyncio.Event()
        if self._slot is not None:
            self._ready.set()
        cfg = self.config
        delays = backoff_delays(cfg.backoff_initial_s, cfg.backoff_max_s)
        try:
            while True:
                client = self._new_client()
                try:
                    await enter_client(client)
                except aiomqtt.MqttError as exc:
                    self.stats.connect_failures += 1
                    self._trouble(f"cannot connect to {self.url}: {exc}")
                else:
                    delays = backoff_delays(cfg.backoff_initial_s, cfg.backoff_max_s)
                    self._connected()
                    why: BaseException | None = None
                    try:
                        await self._serve(client)
                    except* aiomqtt.MqttError as group:
                        why = group.exceptions[0]
                    finally:
                        self.stats.connected = False
                        self.stats.disconnects += 1
                        self._notify()
                        await leave_client(client)
                    self._trouble(f"session with {self.url} ended: {why}")
                await asyncio.sleep(next(delays))
        finally:
            self._running = False
            self.stats.connected = False
            self._ready = None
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
            logger=logger,
        )

    def _connected(self) -> None:
        s = self.stats
        if s.connects:
            s.reconnects += 1
            logger.info("MQTT: reconnected to %s (reconnect %d)", self.url, s.reconnects)
        else:
            logger.info("MQTT: connected to %s", self.url)
        s.connects += 1
        s.connected = True
        self._notify()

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

    def _trouble(self, message: str) -> None:
        self.stats.last_error = message
        self._notify()
        now = time.monotonic()
        if now - self._last_log_s >= self.config.log_interval_s:
            self._last_log_s = now
            s = self.stats
            logger.warning(
                "MQTT: %s (connect failures %d, disconnects %d, dropped %d)",
                message,
                s.connect_failures,
                s.disconnects,
                s.dropped,
            )
