"""The reconnecting MQTT client edge (asyncio, aiomqtt >=2.5,<3) that every MQTT edge is.

Theory of operation
-------------------
:class:`ReconnectingClient` is what the companion's obstacle subscriber
(:class:`~companion.io.mqtt.MqttObstacleSubscriber`) and sim-bridge's publisher
(``sim_bridge.io.mqtt.MqttPublisher``) have in common; each adds only what one session does
(subscribe and take messages in; publish from its slot) and its own counters.

* **Configuration** is a :class:`MqttClientConfig` (pydantic, validated before any I/O;
  each edge's config derives from it): the broker URL (:func:`parse_broker_url`), the
  topic, QoS, credentials (in the URL or in ``username`` / ``password``, not both), the CA
  file (``mqtts://`` only), client id, keepalive, the connection timeout, the back-off
  and the warning interval. A bad value raises pydantic's ``ValidationError`` naming the
  field and the rule. Topics are checked with aiomqtt's own :class:`aiomqtt.Topic` (a
  publish topic: no wildcards; :func:`check_topic`) or :class:`aiomqtt.Wildcard` (a
  subscription filter: ``+`` and ``#`` whole levels, ``#`` the last;
  :func:`check_topic_filter`), plus what MQTT forbids and aiomqtt does not check (NUL,
  over 65535 bytes of UTF-8) and, for publishing, the broker's ``$`` topics. Whether a
  config's ``topic`` is a filter is its class's ``topic_is_filter``.
* **Construction** checks the config's type and loads the TLS context (a CA file that
  cannot be loaded raises the edge's :attr:`ReconnectingClient.error`); no I/O.
* **Sessions.** A session is one fresh ``aiomqtt.Client`` (re-entering is how aiomqtt
  reconnects), built by :meth:`ReconnectingClient._new_client` with TCP_NODELAY
  (:data:`~companion.io.mqtt_client.TCP_NODELAY_OPTIONS`), entered with
  :func:`~companion.io.mqtt_client.enter_client` (connect, ``connect_timeout_s``), then
  handed to the edge's session function until that raises ``aiomqtt.MqttError`` (alone or
  in an exception group: the broker went away, a publish failed, a subscription was
  refused), then left with :func:`~companion.io.mqtt_client.leave_client`.
* **Reconnecting.** After a failed attempt or an ended session the edge waits, then tries
  again: from ``backoff_initial_s``, doubling up to ``backoff_max_s``
  (:func:`backoff_delays`), reset by a successful connection. No jitter: one edge per
  process, and determinism helps the tests. Counters (:class:`ConnectionStats`):
  ``connects`` (the first included), ``reconnects`` (the others), ``connect_failures``,
  ``disconnects``, ``connected``, ``last_error``.
* **Waiting.** :meth:`ReconnectingClient.wait_until` resolves when a predicate on the
  counters holds; every change of a counter wakes the waiters (the edges call
  ``_notify`` after theirs).
* **Trouble** (a failed attempt, an ended session, whatever else an edge reports through
  ``_trouble``) is kept in ``last_error`` and logged at most once per ``log_interval_s``
  of the edge's clock, with the edge's counters.
* **Stopping.** Cancel the task running the edge. A connection attempt in progress is let
  finish (aiomqtt connects in an executor thread; bounded by ``connect_timeout_s``) and is
  then closed, as is a failed attempt's socket; a live session sends DISCONNECT. Broker
  trouble never raises; running one edge twice at once raises its ``error``.

URLs: ``mqtt://HOST[:PORT]`` (default port 1883) or ``mqtts://HOST[:PORT]`` (TLS, default
8883, verified against ``ca_file`` or the system's trust store), with optional
``USER[:PASSWORD]@`` (percent-encoded) or the ``username`` / ``password`` fields, not both.
HOST is an IPv4 address, an IPv6 address in brackets or a DNS name; no path, query or
fragment. :func:`parse_broker_url` raises :class:`BrokerUrlError` (a ``ValueError``).
"""

from __future__ import annotations

import asyncio
import ipaddress
import logging
import math
import re
import ssl
from collections.abc import Awaitable, Callable, Iterator
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import ClassVar, Final, Generic, Literal, Self, TypeVar
from urllib.parse import SplitResult, unquote, urlsplit

import aiomqtt
from pydantic import Field, SecretStr, field_validator, model_validator

from companion.config import StrictModel
from companion.errors import CompanionError
from companion.io.mqtt_client import TCP_NODELAY_OPTIONS, enter_client, leave_client

__all__ = [
    "DEFAULT_TOPIC",
    "BrokerUrl",
    "BrokerUrlError",
    "ConnectionStats",
    "MqttClientConfig",
    "MqttEdgeError",
    "ReconnectingClient",
    "backoff_delays",
    "check_topic",
    "check_topic_filter",
    "parse_broker_url",
]

#: the obstacle feed's topic, the publisher's and the subscriber's default
DEFAULT_TOPIC: Final = "fpid-apfm/obstacles"
_DEFAULT_PORTS: Final = {"mqtt": 1883, "mqtts": 8883}
_HOSTNAME_RE: Final = re.compile(
    r"^(?=.{1,253}$)([A-Za-z0-9]([A-Za-z0-9-]{0,61}[A-Za-z0-9])?)"
    r"(\.[A-Za-z0-9]([A-Za-z0-9-]{0,61}[A-Za-z0-9])?)*\.?$"
)
_MAX_TOPIC_BYTES: Final = 65535  # MQTT's UTF-8 strings (aiomqtt counts characters)

logger = logging.getLogger(__name__)


class MqttEdgeError(CompanionError):
    """An MQTT edge was misused or misconfigured (never broker trouble: that is counted)."""


class BrokerUrlError(MqttEdgeError, ValueError):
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


def _split_url(text: str, shown: str) -> tuple[SplitResult, int | None]:
    """``text``'s parts and its port (None when it gives none); a bad port is an error."""
    try:
        parts = urlsplit(text)
        port = parts.port
    except ValueError as exc:
        raise BrokerUrlError(shown, str(exc)) from None
    return parts, port


def _url_host(parts: SplitResult, shown: str) -> str:
    """The URL's host: an IP address or a DNS name."""
    host = parts.hostname
    if not host:
        raise BrokerUrlError(shown, "no host")
    try:
        ipaddress.ip_address(host)
    except ValueError:
        if not _HOSTNAME_RE.match(host):
            raise BrokerUrlError(shown, f"host {host!r}: not an IP address or a DNS name") from None
    return host


def _url_credentials(parts: SplitResult, shown: str) -> tuple[str | None, str | None]:
    """The URL's user name and password, unquoted (None when absent; no empty user name)."""
    username = unquote(parts.username) if parts.username is not None else None
    password = unquote(parts.password) if parts.password is not None else None
    if username == "":
        raise BrokerUrlError(shown, "empty user name")
    return username, password


def parse_broker_url(text: str) -> BrokerUrl:
    """Parse and validate ``mqtt://`` / ``mqtts://`` URLs; :class:`BrokerUrlError` if bad."""
    if not isinstance(text, str):
        raise BrokerUrlError(repr(text), "must be a string")
    shown = _hide_password(text)
    if text != text.strip() or not text:
        raise BrokerUrlError(shown, "empty, or surrounded by whitespace")
    if "://" not in text:
        raise BrokerUrlError(shown, "no scheme: start with mqtt:// or mqtts://")
    parts, port = _split_url(text, shown)
    scheme = parts.scheme.lower()
    if scheme not in _DEFAULT_PORTS:
        raise BrokerUrlError(shown, f"scheme {parts.scheme!r}: must be mqtt or mqtts")
    if parts.path not in ("", "/") or parts.query or parts.fragment:
        raise BrokerUrlError(shown, "no path, query or fragment allowed (the topic is separate)")
    host = _url_host(parts, shown)
    if port is None:
        port = _DEFAULT_PORTS[scheme]
    elif port == 0:
        raise BrokerUrlError(shown, "port 0: give the broker's port")
    username, password = _url_credentials(parts, shown)
    return BrokerUrl("mqtts" if scheme == "mqtts" else "mqtt", host, port, username, password)


# -- topics ---------------------------------------------------------------------------------


def _check_mqtt_string(v: str, what: str) -> None:
    if not v:
        raise ValueError(f"empty {what}")
    if "\x00" in v:
        raise ValueError(f"a {what} cannot contain NUL")
    if len(v.encode()) > _MAX_TOPIC_BYTES:
        raise ValueError(f"{what} over {_MAX_TOPIC_BYTES} bytes")


def check_topic(v: str) -> str:
    """``v`` if it is a topic to publish on (:class:`aiomqtt.Topic`); ``ValueError`` if not."""
    _check_mqtt_string(v, "topic")
    if v.startswith("$"):
        raise ValueError("topics starting with $ are the broker's")
    try:
        aiomqtt.Topic(v)
    except ValueError:  # empty and too long are ruled out above: a wildcard
        raise ValueError("a publish topic cannot contain the wildcards + or #") from None
    return v


def check_topic_filter(v: str) -> str:
    """``v`` if it is a subscription filter (:class:`aiomqtt.Wildcard`); ``ValueError``."""
    _check_mqtt_string(v, "topic filter")
    try:
        aiomqtt.Wildcard(v)
    except ValueError:  # empty and too long are ruled out above: a misplaced wildcard
        raise ValueError("+ and # must each be a whole level, and # the last one") from None
    return v


# -- configuration --------------------------------------------------------------------------


class MqttClientConfig(StrictModel):
    """What every MQTT edge is configured with (each edge's config derives from this)."""

    #: whether ``topic`` is a subscription filter (wildcards allowed) or a publish topic
    topic_is_filter: ClassVar[bool] = False

    url: str = Field("mqtt://127.0.0.1:1883", description="mqtt://HOST[:PORT] or mqtts://")
    topic: str = Field(
        DEFAULT_TOPIC, description="publish: no wildcards, not a $ topic; subscribe: + and #"
    )
    qos: Literal[0, 1, 2] = 0
    username: str | None = Field(None, min_length=1)
    password: SecretStr | None = None
    ca_file: Path | None = Field(None, description="CA bundle for mqtts:// (default: system)")
    client_id: str | None = Field(None, min_length=1, max_length=128)
    keepalive_s: int = Field(30, ge=1, le=65535, description="s")
    connect_timeout_s: float = Field(5.0, gt=0, le=300, description="s, per attempt")
    backoff_initial_s: float = Field(0.5, gt=0, le=3600, description="s")
    backoff_max_s: float = Field(30.0, gt=0, le=3600, description="s")
    log_interval_s: float = Field(10.0, ge=0, description="s between repeated warnings")

    @field_validator("url")
    @classmethod
    def _url(cls, v: str) -> str:
        parse_broker_url(v)
        return v

    @field_validator("topic")
    @classmethod
    def _topic(cls, v: str) -> str:
        return check_topic_filter(v) if cls.topic_is_filter else check_topic(v)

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
class ConnectionStats:
    """The connection's counters, which every edge's counters start with."""

    connects: int = 0  # successful connections, the first included
    reconnects: int = 0  # successful connections after the first
    connect_failures: int = 0  # connection attempts that failed
    disconnects: int = 0  # sessions that ended (broker gone, or the edge's own reasons)
    connected: bool = False
    last_error: str | None = None

    def snapshot(self) -> Self:
        return replace(self)


def backoff_delays(initial_s: float, max_s: float) -> Iterator[float]:
    """The waits before successive reconnection attempts: doubling from ``initial_s``, capped."""
    delay = initial_s
    while True:
        yield min(delay, max_s)
        delay = min(delay * 2.0, max_s)


# -- the edge -------------------------------------------------------------------------------

ConfigT = TypeVar("ConfigT", bound=MqttClientConfig)
StatsT = TypeVar("StatsT", bound=ConnectionStats)


class ReconnectingClient(Generic[ConfigT, StatsT]):
    """One broker, sessions one after another until cancelled (see the module notes).

    An edge subclasses it, sets the class attributes below, and runs :meth:`_run` with
    its clock and its session function.
    """

    #: what the edge raises for misuse and bad configuration
    error: ClassVar[type[MqttEdgeError]] = MqttEdgeError
    #: the edge's name in its error messages ("this subscriber is already running")
    role: ClassVar[str] = "client"
    #: the prefix of its log lines, and the logger they (and aiomqtt's own) go to
    log_name: ClassVar[str] = "MQTT"
    logger: ClassVar[logging.Logger] = logger

    def __init__(self, *, config: object, config_type: type[ConfigT], stats: StatsT) -> None:
        cfg = config_type() if config is None else config
        if not isinstance(cfg, config_type):
            raise self.error(f"config: must be an {config_type.__name__}, got {type(cfg).__name__}")
        self.config: ConfigT = cfg
        self.url: BrokerUrl = parse_broker_url(cfg.url)
        self._username = self.url.username if self.url.username is not None else cfg.username
        self._password = (
            self.url.password
            if self.url.username is not None
            else (cfg.password.get_secret_value() if cfg.password is not None else None)
        )
        self._tls = self._tls_context() if self.url.tls else None
        self.stats: StatsT = stats
        self._waiters: list[asyncio.Future[None]] = []
        self._running = False
        self._last_log_s = -math.inf

    def _tls_context(self) -> ssl.SSLContext:
        ca = self.config.ca_file
        try:
            return ssl.create_default_context(cafile=str(ca) if ca is not None else None)
        except (OSError, ssl.SSLError) as exc:
            raise self.error(f"ca_file = {str(ca)!r}: cannot load it: {exc}") from None

    # -- waiting on the counters (for supervisors and tests) ----------------------------------

    async def wait_until(self, predicate: Callable[[StatsT], bool]) -> StatsT:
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

    # -- the edge's hooks ---------------------------------------------------------------------

    def _max_queued_incoming(self) -> int | None:
        """aiomqtt's ``max_queued_incoming_messages`` (None: aiomqtt's default, unbounded)."""
        return None

    def _counters(self) -> str:
        """The counters a warning shows after its message."""
        s = self.stats
        return f"connect failures {s.connect_failures}, disconnects {s.disconnects}"

    def _started(self) -> None:
        """Called when :meth:`_run` starts (after the running-twice check)."""

    def _stopped(self) -> None:
        """Called when :meth:`_run` ends (cancelled), before the waiters are woken."""

    # -- the task -----------------------------------------------------------------------------

    async def _run(
        self,
        clock: Callable[[], float],
        session: Callable[[aiomqtt.Client], Awaitable[None]],
    ) -> None:
        """Connect, ``await session(client)``, reconnect, until cancelled; never returns.

        ``clock`` (monotonic seconds) times the warnings. ``session`` ends by raising
        ``aiomqtt.MqttError`` (or a group of them); anything else propagates.
        """
        if self._running:
            raise self.error(f"this {self.role} is already running")
        self._running = True
        cfg = self.config
        try:
            self._started()
            delays = backoff_delays(cfg.backoff_initial_s, cfg.backoff_max_s)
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
                        await session(client)
                    except* aiomqtt.MqttError as group:
                        why = group.exceptions[0]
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
            self._stopped()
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
            max_queued_incoming_messages=self._max_queued_incoming(),
            logger=self.logger,
        )

    def _connected(self) -> None:
        s = self.stats
        if s.connects:
            s.reconnects += 1
            self.logger.info(
                "%s: reconnected to %s (reconnect %d)", self.log_name, self.url, s.reconnects
            )
        else:
            self.logger.info("%s: connected to %s", self.log_name, self.url)
        s.connects += 1
        s.connected = True
        self._notify()

    def _trouble(self, message: str, now_s: float) -> None:
        """Keep ``message`` as ``last_error``; log it unless a warning went out lately."""
        self.stats.last_error = message
        self._notify()
        if now_s - self._last_log_s < self.config.log_interval_s:
            return
        self._last_log_s = now_s
        self.logger.warning("%s: %s (%s)", self.log_name, message, self._counters())
