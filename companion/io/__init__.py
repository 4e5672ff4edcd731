"""asyncio edges: MAVLink transports (UDP, serial) and the tlog writer and reader.

Theory of operation
-------------------
A transport carries the bytes of one :class:`~companion.link.codec.MavlinkCodec` over one
OS resource (a UDP socket, a serial device) and does nothing else: all MAVLink logic is in
the codec. Every transport is a :class:`MessageLink`:

* ``async with link:`` opens the resource and ``__aexit__`` closes it; a link is reusable
  (enter it again after it closed, e.g. to reconnect a serial port) but not reentrant
  (entering it while open raises :class:`TransportError`). Constructors are keyword-only and
  validate everything before any I/O.
* Received messages go into a bounded inbox (``queue_size``). When it is full the *oldest*
  message is dropped and counted (``stats.queue_dropped``): for telemetry the newest state
  matters, and memory stays bounded whatever the peer does. ``await link.receive()``,
  ``async for msg in link.messages()`` and ``link.drain()`` (everything queued, no waiting)
  take from it. After the link closes, what is still queued can be drained, then
  :class:`LinkClosedError` is raised (``messages()`` simply ends).
* ``link.send_nowait(msg)`` encodes and hands the frame to the OS at once and returns
  whether it did; it drops (and counts, ``stats.tx_dropped``) rather than queue without
  bound when the OS pushes back or a ``udpin`` link has not heard a peer yet. ``await
  link.send(msg)`` first waits for the OS to accept more (flow control), then does the same.
* ``link.on_messages = callback`` hands each received batch (the messages of one datagram
  or one serial read) to ``callback`` synchronously, in the transport's read callback,
  instead of the inbox: a consumer that must act on a message before anything else is
  read (the daemon plans as soon as a position arrives) does not wait for a task switch,
  and what it records as received is exactly what it has taken in. The inbox stays empty;
  ``receive`` still raises :class:`LinkClosedError` when the link closes. With
  ``link.split_after = predicate`` a batch goes over in two parts: up to and including the
  last message the predicate holds for, then the rest, each recorded just before it is
  handed over (the daemon plans on the datagram's position before it parses the obstacle
  messages that follow it, and its tlog shows them after its answer).
* ``raw_hook(direction, frame)`` is called with the bytes of every valid frame received and
  every frame sent, exactly as on the wire, so a tlog recorder needs no re-encoding. Frames
  the codec dropped are not passed on; they are counted in ``link.codec.stats``.
* Drops are logged at a bounded rate (one warning per ``log_interval_s`` at most, with the
  counters and the last error) and never stop the link.

:func:`open_link` picks the transport for an :class:`~companion.link.endpoints.Endpoint`.
"""

from __future__ import annotations

import asyncio
import enum
import logging
from collections import deque
from collections.abc import AsyncIterator, Callable
from dataclasses import dataclass, replace
from types import TracebackType
from typing import Any, Final, Self

from companion.link.codec import LinkError, LocalProtocolError, MavlinkCodec, MavMessage
from companion.link.endpoints import Endpoint, EndpointKind

__all__ = [
    "Direction",
    "LinkClosedError",
    "LinkStats",
    "MessageLink",
    "RawHook",
    "TransportError",
    "open_link",
]

logger = logging.getLogger(__name__)


class Direction(enum.StrEnum):
    """Which way a raw frame went, for the ``raw_hook``."""

    IN = "in"
    OUT = "out"


RawHook = Callable[[Direction, bytes], None]
#: for the read callback: an enum member looked up on its class costs ~10 times a global
_IN: Final = Direction.IN


class TransportError(LinkError):
    """A transport could not be opened or was used in a state that does not allow it."""


class LinkClosedError(TransportError):
    """The link is closed (by us, or because the device or socket went away: ``cause``)."""

    def __init__(self, name: str, cause: BaseException | None = None) -> None:
        self.name = name
        self.cause = cause
        why = f": {cause!r}" if cause is not None else ""
        super().__init__(f"link {name} is closed{why}")


@dataclass(slots=True)
class LinkStats:
    """Transport counters (the MAVLink-level counters are in ``link.codec.stats``)."""

    rx_chunks: int = 0  # datagrams, or reads from a serial device
    rx_bytes: int = 0
    tx_frames: int = 0
    tx_bytes: int = 0
    tx_dropped: int = 0  # flow control pushed back, or no peer to send to yet
    queue_dropped: int = 0  # oldest received messages dropped because the inbox was full
    os_errors: int = 0

    def snapshot(self) -> LinkStats:
        return replace(self)


class _State(enum.Enum):
    IDLE = "idle"
    OPENING = "opening"
    OPEN = "open"
    CLOSED = "closed"


def _split_point(msgs: list[MavMessage], split: Callable[[MavMessage], bool]) -> int:
    """Where :attr:`MessageLink.split_after` cuts a batch: just after the last message it
    holds for (the whole batch, ``len(msgs)``, when it holds for none)."""
    for i in range(len(msgs) - 1, -1, -1):
        if split(msgs[i]):
            return i + 1
    return len(msgs)


class _MessageIterator:
    def __init__(self, link: MessageLink) -> None:
        self._link = link

    def __aiter__(self) -> Self:
        return self

    async def __anext__(self) -> MavMessage:
        try:
            return await self._link.receive()
        except LinkClosedError:
            raise StopAsyncIteration from None


class MessageLink:
    """Base of the transports: inbox, sending, raw hook, lifecycle. See the module notes."""

    def __init__(
        self,
        *,
        codec: MavlinkCodec,
        queue_size: int = 1000,
        raw_hook: RawHook | None = None,
        name: str = "link",
        log_interval_s: float = 10.0,
    ) -> None:
        if not isinstance(codec, MavlinkCodec):
            raise LocalProtocolError(f"codec: must be a MavlinkCodec, got {type(codec).__name__}")
        if isinstance(queue_size, bool) or not isinstance(queue_size, int) or queue_size < 1:
            raise LocalProtocolError(f"queue_size = {queue_size!r}: must be an int >= 1")
        if raw_hook is not None and not callable(raw_hook):
            raise LocalProtocolError("raw_hook: must be callable or None")
        if not log_interval_s >= 0:
            raise LocalProtocolError(f"log_interval_s = {log_interval_s!r}: must be >= 0")
        self.codec = codec
        self.name = name
        self.raw_hook = raw_hook
        #: when set, called with each received batch (one datagram's or read's messages)
        #: as it arrives, after the raw hook, instead of queueing them (see the notes)
        self.on_messages: Callable[[list[MavMessage]], None] | None = None
        #: with :attr:`on_messages`: a batch is handed over in two parts, up to and including
        #: the last message this is true of, then the rest (each recorded by the raw hook just
        #: before it is handed over; see the notes)
        self.split_after: Callable[[MavMessage], bool] | None = None
        self.stats = LinkStats()
        self._inbox: deque[MavMessage] = deque(maxlen=queue_size)
        self._ready = asyncio.Event()
        self._state = _State.IDLE
        self._error: BaseException | None = None
        self._log_interval_s = log_interval_s
        self._last_log_s: float | None = None
        self._logged_drops = 0

    # -- lifecycle ------------------------------------------------------------------------

    @property
    def is_open(self) -> bool:
        return self._state is _State.OPEN

    @property
    def error(self) -> BaseException | None:
        """Why the link closed by itself (device gone, socket error), if it did."""
        return self._error

    async def __aenter__(self) -> Self:
        if self._state in (_State.OPENING, _State.OPEN):
            raise TransportError(f"link {self.name} is already open (links are not reentrant)")
        self._state = _State.OPENING
        self._inbox.clear()
        self._ready = asyncio.Event()  # bound to this event loop, which may be a new one
        self._error = None
        try:
            await self._open()
        except BaseException:
            self._state = _State.CLOSED
            raise
        self._state = _State.OPEN
        return self

    async def __aexit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        await self.aclose()

    async def aclose(self) -> None:
        """Close the link (idempotent); queued messages can still be drained."""
        if self._state is _State.OPEN:
            self._state = _State.CLOSED
            self._shutdown()
            self._ready.set()
        await self._wait_closed()

    def _fail(self, exc: BaseException) -> None:
        """Close from inside a callback because the OS resource failed."""
        if self._state is not _State.OPEN:
            return
        logger.error("%s: closing after %r", self.name, exc)
        self._error = exc
        self._state = _State.CLOSED
        self._shutdown()
        self._ready.set()

    # -- receiving ------------------------------------------------------------------------

    async def receive(self) -> MavMessage:
        """The oldest queued message, waiting for one; LinkClosedError once closed and empty."""
        inbox = self._inbox
        while not inbox:
            if self._state is not _State.OPEN:
                raise LinkClosedError(self.name, self._error)
            self._ready.clear()
            await self._ready.wait()
        return inbox.popleft()

    def drain(self) -> list[MavMessage]:
        """Everything queued now, oldest first, without waiting (for a control tick)."""
        out = list(self._inbox)
        self._inbox.clear()
        return out

    def messages(self) -> AsyncIterator[MavMessage]:
        """``async for msg in link.messages()``: ends when the link closes."""
        return _MessageIterator(self)

    def _deliver(self, msgs: list[MavMessage]) -> None:
        take = self.on_messages
        if take is None:
            self._enqueue(msgs)
        else:  # the consumer takes them as they come, nothing is queued
            hook = self.raw_hook
            split = self.split_after
            cut = len(msgs) if split is None else _split_point(msgs, split)
            for part in (msgs[:cut], msgs[cut:]) if cut < len(msgs) else (msgs,):
                if hook is not None:
                    for msg in part:
                        hook(_IN, bytes(msg.get_msgbuf()))
                if part:
                    take(part)
        self._maybe_log()

    def _enqueue(self, msgs: list[MavMessage]) -> None:
        """Into the inbox (each recorded by the raw hook first), the oldest dropped if full."""
        inbox = self._inbox
        hook = self.raw_hook
        for msg in msgs:
            if hook is not None:
                hook(_IN, bytes(msg.get_msgbuf()))
            if len(inbox) == inbox.maxlen:
                self.stats.queue_dropped += 1
            inbox.append(msg)
        if msgs:
            self._ready.set()

    def _maybe_log(self) -> None:
        cs = self.codec.stats
        drops = cs.dropped_frames + cs.garbage_bytes + self.stats.queue_dropped
        if drops == self._logged_drops:
            return
        now = asyncio.get_running_loop().time()
        last = self._last_log_s
        if last is not None and now - last < self._log_interval_s:
            return
        self._last_log_s = now
        self._logged_drops = drops
        logger.warning(
            "%s: dropping input: %s, queue_dropped=%d, last: %s",
            self.name,
            {k: v for k, v in cs.as_dict().items() if v and k not in ("bytes_in", "messages")},
            self.stats.queue_dropped,
            self.codec.last_error,
        )

    # -- sending --------------------------------------------------------------------------

    def send_nowait(self, msg: MavMessage) -> bool:
        """Encode ``msg`` and hand it to the OS now; False (and counted) if it was dropped."""
        if self._state is not _State.OPEN:
            raise LinkClosedError(self.name, self._error)
        if not self._can_send():
            self.stats.tx_dropped += 1
            return False
        return self._transmit(self.codec.send(msg))

    def send_batch_nowait(self, msgs: list[MavMessage], max_write: int = 1400) -> int:
        """Encode ``msgs`` and hand them to the OS in as few writes as fit ``max_write``
        bytes each (several frames per UDP datagram, as PX4 sends them); returns how many
        frames went out. Each frame is still counted and shown to the raw hook on its own.
        """
        if self._state is not _State.OPEN:
            raise LinkClosedError(self.name, self._error)
        if not msgs:
            return 0
        if not self._can_send():
            self.stats.tx_dropped += len(msgs)
            return 0
        frames = [self.codec.send(m) for m in msgs]
        sent = 0
        chunk: list[bytes] = []
        size = 0
        for frame in [*frames, b""]:
            if chunk and (not frame or size + len(frame) > max_write):
                if self._write(b"".join(chunk)):
                    sent += len(chunk)
                    for f in chunk:
                        self.stats.tx_frames += 1
                        self.stats.tx_bytes += len(f)
                        if self.raw_hook is not None:
                            self.raw_hook(Direction.OUT, f)
                else:
                    self.stats.tx_dropped += len(chunk)
                chunk, size = [], 0
            if frame:
                chunk.append(frame)
                size += len(frame)
        return sent

    async def send(self, msg: MavMessage) -> bool:
        """Wait until the OS accepts more data, then :meth:`send_nowait`."""
        await self._writable()
        return self.send_nowait(msg)

    def _transmit(self, data: bytes) -> bool:
        if not self._write(data):
            self.stats.tx_dropped += 1
            return False
        self.stats.tx_frames += 1
        self.stats.tx_bytes += len(data)
        if self.raw_hook is not None:
            self.raw_hook(Direction.OUT, data)
        return True

    # -- what a transport provides ---------------------------------------------------------

    async def _open(self) -> None:
        raise NotImplementedError

    def _shutdown(self) -> None:
        """Release the OS resource (synchronous, idempotent, never raises)."""
        raise NotImplementedError

    async def _wait_closed(self) -> None:
        """Wait until the OS resource is fully released."""

    def _can_send(self) -> bool:
        return True

    def _write(self, data: bytes) -> bool:
        raise NotImplementedError

    async def _writable(self) -> None:
        """Return when the transport can take more data (flow control)."""


def open_link(endpoint: Endpoint | str, codec: MavlinkCodec, **options: Any) -> MessageLink:
    """The transport for ``endpoint`` (not opened yet: use ``async with``)."""
    ep = endpoint if isinstance(endpoint, Endpoint) else Endpoint.parse(endpoint)
    # Imported here: the transport modules build on this package's base class.
    if ep.kind in (EndpointKind.UDPIN, EndpointKind.UDPOUT):
        from companion.io.udp import UdpLink  # noqa: PLC0415

        return UdpLink(endpoint=ep, codec=codec, **options)
    if ep.kind is EndpointKind.SERIAL:
        from companion.io.serial import SerialLink  # noqa: PLC0415

        return SerialLink(endpoint=ep, codec=codec, **options)
    raise TransportError(f"{ep}: no transport for {ep.kind} endpoints yet (udpin, udpout, serial)")
