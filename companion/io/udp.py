"""UDP MAVLink transport (asyncio ``DatagramProtocol``), for ``udpin`` and ``udpout``.

Theory of operation
-------------------
One socket per link both sends and receives: PX4 SITL, ArduPilot SITL, MAVProxy and MAVSDK
all answer the address and port a datagram came from, so replies must come back to the
port we send from.

* ``udpin:HOST:PORT`` binds HOST:PORT. The peer is learned from the source address of the
  last datagram that carried at least one valid MAVLink message, and everything is sent
  there (MAVProxy's behaviour; a datagram of pure garbage does not redirect the link).
  Until a peer is known, :meth:`~companion.io.MessageLink.send_nowait` drops and counts.
  ``await link.wait_for_peer()`` waits for the first one.
* ``udpout:HOST:PORT`` resolves HOST once when the link opens, binds an ephemeral port (on
  loopback when the destination is loopback, else on every interface), and sends every frame
  to the destination. Datagrams from any source are accepted, as pymavlink does, because a
  peer reached at a broadcast or wildcard address answers from its own address.

Each datagram is fed to :meth:`~companion.link.codec.MavlinkCodec.receive_datagram`, which
never carries a partial frame from one datagram to the next, so one codec serves every
peer. The OS send buffer is watched through ``pause_writing``/``resume_writing``: while it
is above its high-water mark, ``send_nowait`` drops and counts and ``send`` waits.
"""

from __future__ import annotations

import asyncio
import ipaddress
import logging
import socket
from typing import Any

from companion.io import MessageLink, RawHook, TransportError
from companion.link.codec import MavlinkCodec
from companion.link.endpoints import Endpoint, EndpointError, EndpointKind

__all__ = ["UdpLink", "udp_port_bound"]

_PROC_UDP = ("/proc/net/udp", "/proc/net/udp6")
_WILDCARD_HEX = frozenset({"00000000", "0" * 32})
_LOOPBACK6_HEX = "00000000000000000000000001000000"  # ::1 as /proc/net/udp6 writes it


def udp_port_bound(host: str, port: int) -> bool | None:
    """Is a UDP socket bound to ``port`` at ``host`` (a loopback address) or at the wildcard,
    on this machine? From ``/proc/net/udp`` and ``udp6``: reading them disturbs nothing,
    where trying to bind the port would, for a moment, take it from the process about to.
    None where they cannot be read (not Linux)."""
    try:
        ip = ipaddress.ip_address(host)
    except ValueError:
        return None
    if ip.version == 4:
        want = {bytes(reversed(ip.packed)).hex().upper()}
    else:
        want = {_LOOPBACK6_HEX} if ip == ipaddress.IPv6Address("::1") else set()
    suffix = f":{port:04X}"
    found = False
    for table in _PROC_UDP:
        try:
            with open(table, encoding="ascii") as fh:  # noqa: PTH123 (a proc table)
                lines = fh.readlines()[1:]
        except OSError:
            continue
        found = True
        for line in lines:
            fields = line.split(None, 2)
            if len(fields) < 2 or not fields[1].endswith(suffix):
                continue
            addr = fields[1][: -len(suffix)]
            if addr in want or addr in _WILDCARD_HEX:
                return True
    return False if found else None


logger = logging.getLogger(__name__)

Address = tuple[Any, ...]  # (host, port) for IPv4, (host, port, flowinfo, scope_id) for IPv6


class _Protocol(asyncio.DatagramProtocol):
    def __init__(self, link: UdpLink) -> None:
        self._link = link

    def datagram_received(self, data: bytes, addr: Address) -> None:
        self._link._on_datagram(data, addr)  # noqa: SLF001 (the link's own protocol)

    def error_received(self, exc: Exception) -> None:
        self._link._on_os_error(exc)  # noqa: SLF001

    def connection_lost(self, exc: Exception | None) -> None:
        self._link._on_lost(exc)  # noqa: SLF001

    def pause_writing(self) -> None:
        self._link._writing.clear()  # noqa: SLF001

    def resume_writing(self) -> None:
        self._link._writing.set()  # noqa: SLF001


class UdpLink(MessageLink):
    """MAVLink over one UDP socket; see the module notes. ``endpoint`` may be a URL string."""

    def __init__(
        self,
        *,
        endpoint: Endpoint | str,
        codec: MavlinkCodec,
        queue_size: int = 1000,
        raw_hook: RawHook | None = None,
        name: str | None = None,
        log_interval_s: float = 10.0,
    ) -> None:
        ep = endpoint if isinstance(endpoint, Endpoint) else Endpoint.parse(endpoint)
        if ep.kind not in (EndpointKind.UDPIN, EndpointKind.UDPOUT):
            raise EndpointError(str(ep), "UdpLink needs a udpin or udpout endpoint")
        super().__init__(
            codec=codec,
            queue_size=queue_size,
            raw_hook=raw_hook,
            name=name or str(ep),
            log_interval_s=log_interval_s,
        )
        self.endpoint = ep
        self._transport: asyncio.DatagramTransport | None = None
        self._closed: asyncio.Future[None] | None = None
        self._writing = asyncio.Event()
        self._peer_event = asyncio.Event()
        self._peer: Address | None = None
        self._local: Address | None = None

    @property
    def peer(self) -> tuple[str, int] | None:
        """Where frames are sent: the learned peer (udpin) or the destination (udpout)."""
        if self._peer is None:
            return None
        return (str(self._peer[0]), int(self._peer[1]))

    @property
    def local_address(self) -> tuple[str, int]:
        """The bound address; with ``udpin:HOST:0`` this is where the OS-chosen port shows."""
        if self._local is None:
            raise TransportError(f"link {self.name} is not open")
        return (str(self._local[0]), int(self._local[1]))

    async def wait_for_peer(self) -> tuple[str, int]:
        """Wait until a peer is known (immediately for udpout)."""
        await self._peer_event.wait()
        peer = self.peer
        assert peer is not None
        return peer

    async def _open(self) -> None:
        loop = asyncio.get_running_loop()
        self._writing = asyncio.Event()
        self._writing.set()
        self._peer_event = asyncio.Event()
        self._peer = None
        host, port = self.endpoint.address
        try:
            if self.endpoint.kind is EndpointKind.UDPIN:
                local: Address = (host, port)
                family = 0
            else:
                infos = await loop.getaddrinfo(host, port, type=socket.SOCK_DGRAM)
                if not infos:
                    raise TransportError(f"{self.endpoint}: {host!r} did not resolve")
                family, _, _, _, dest = infos[0]
                loopback = ipaddress.ip_address(dest[0]).is_loopback
                if family == socket.AF_INET6:
                    local = ("::1" if loopback else "::", 0)
                else:
                    local = ("127.0.0.1" if loopback else "0.0.0.0", 0)  # noqa: S104
                self._peer = dest
                self._peer_event.set()
            transport, _ = await loop.create_datagram_endpoint(
                lambda: _Protocol(self), local_addr=local, family=family
            )
        except OSError as exc:
            raise TransportError(f"{self.endpoint}: cannot open UDP socket: {exc}") from exc
        self._closed = loop.create_future()
        self._transport = transport
        self._local = transport.get_extra_info("sockname")

    def _shutdown(self) -> None:
        transport = self._transport
        if transport is not None:
            self._transport = None
            transport.close()
        self._writing.set()  # release senders waiting on flow control

    async def _wait_closed(self) -> None:
        closed = self._closed
        if closed is not None:
            await closed
            self._closed = None

    def _on_lost(self, exc: Exception | None) -> None:
        closed = self._closed
        if closed is not None and not closed.done():
            closed.set_result(None)
        if exc is not None:
            self._fail(exc)

    def _on_datagram(self, data: bytes, addr: Address) -> None:
        stats = self.stats
        stats.rx_chunks += 1
        stats.rx_bytes += len(data)
        msgs = self.codec.receive_datagram(data)
        if msgs and self.endpoint.kind is EndpointKind.UDPIN and addr != self._peer:
            self._peer = addr
            self._peer_event.set()
        self._deliver(msgs)

    def _on_os_error(self, exc: Exception) -> None:
        # e.g. ICMP port unreachable while the peer is not up yet: count, keep going
        self.stats.os_errors += 1
        if self.stats.os_errors == 1 or self.stats.os_errors % 1000 == 0:
            logger.warning("%s: socket error %r (%d so far)", self.name, exc, self.stats.os_errors)

    def _can_send(self) -> bool:
        return self._peer is not None and self._writing.is_set()

    def _write(self, data: bytes) -> bool:
        transport = self._transport
        if transport is None or self._peer is None:
            return False
        transport.sendto(data, self._peer)
        return True

    async def _writable(self) -> None:
        await self._writing.wait()
