"""UDP transport over real loopback sockets (127.0.0.1, ports chosen by the OS)."""

from __future__ import annotations

import asyncio
import socket

import pytest

from companion.io import Direction, LinkClosedError, TransportError, open_link
from companion.io.serial import SerialLink
from companion.io.udp import UdpLink
from companion.link.codec import LocalProtocolError, MavlinkCodec, build_message
from companion.link.endpoints import EndpointError
from tests.fresh import fresh

TIMEOUT_S = 5.0


def codec(system_id: int = 255, **kw) -> MavlinkCodec:
    return MavlinkCodec(system_id=system_id, component_id=kw.pop("component_id", 1), **kw)


def heartbeat(custom_mode: int = 0):
    return build_message("HEARTBEAT", type=2, autopilot=12, base_mode=0,
                         custom_mode=custom_mode, system_status=4, mavlink_version=3)  # fmt: skip


async def recv(link: UdpLink):
    return await asyncio.wait_for(link.receive(), TIMEOUT_S)


def server() -> UdpLink:
    return UdpLink(endpoint="udpin:127.0.0.1:0", codec=codec(1))


def client(port: int, **kw) -> UdpLink:
    return UdpLink(endpoint=f"udpout:127.0.0.1:{port}", codec=codec(255), **kw)


def raw_socket() -> socket.socket:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    return s


async def test_two_links_talk_and_udpin_learns_the_peer():
    async with server() as vehicle:
        host, port = vehicle.local_address
        assert host == "127.0.0.1"
        assert port > 0
        assert fresh(vehicle).peer is None
        async with client(port) as gcs:
            assert gcs.peer == ("127.0.0.1", port)
            assert gcs.send_nowait(heartbeat(1))
            msg = await recv(vehicle)
            assert (msg.get_type(), msg.custom_mode, msg.get_srcSystem()) == ("HEARTBEAT", 1, 255)
            assert vehicle.peer == gcs.local_address
            assert await vehicle.wait_for_peer() == gcs.local_address
            assert await vehicle.send(heartbeat(2))
            reply = await recv(gcs)
            assert (reply.custom_mode, reply.get_srcSystem()) == (2, 1)
        assert gcs.stats.tx_frames == 1
        assert vehicle.stats.rx_chunks == 1


async def test_udpin_drops_sends_until_it_has_a_peer():
    async with server() as vehicle:
        assert not vehicle.send_nowait(heartbeat())
        assert vehicle.stats.tx_dropped == 1
        assert vehicle.codec.tx_stats.messages == 0  # nothing encoded, no sequence number used


async def test_udpin_replies_to_whoever_sent_last():
    async with server() as vehicle:
        port = vehicle.local_address[1]
        async with client(port) as c1, client(port) as c2:
            c1.send_nowait(heartbeat(1))
            await recv(vehicle)
            vehicle.send_nowait(heartbeat(10))
            assert (await recv(c1)).custom_mode == 10
            c2.send_nowait(heartbeat(2))
            await recv(vehicle)
            assert vehicle.peer == c2.local_address
            vehicle.send_nowait(heartbeat(20))
            assert (await recv(c2)).custom_mode == 20
            c1.send_nowait(heartbeat(3))  # c1 sends again and gets the next reply
            await recv(vehicle)
            vehicle.send_nowait(heartbeat(30))
            assert (await recv(c1)).custom_mode == 30
            assert c1.drain() == []


async def test_malformed_datagrams_are_counted_and_dropped_while_good_traffic_flows():
    async with server() as vehicle:
        port = vehicle.local_address[1]
        async with client(port) as gcs:
            gcs.send_nowait(heartbeat(1))
            await recv(vehicle)
            assert vehicle.peer == gcs.local_address
            good = codec(7).send(heartbeat(5))
            bad_crc = good[:-1] + bytes([good[-1] ^ 0xFF])
            with raw_socket() as junk:
                for datagram in (b"\x00garbage\xff" * 3, bad_crc, good[:9], b"", good):
                    junk.sendto(datagram, ("127.0.0.1", port))
                # datagrams from one socket arrive in order on loopback: once the good one
                # is here, the bad ones before it have been through the codec
                msg = await recv(vehicle)
                assert (msg.get_srcSystem(), msg.custom_mode) == (7, 5)
                stats = vehicle.codec.stats
                assert stats.garbage_bytes == len(b"\x00garbage\xff" * 3)
                assert stats.bad_crc == 1
                assert stats.truncated == 1
                assert stats.messages == 2
                assert vehicle.codec.last_error is not None
                assert vehicle.peer == junk.getsockname()  # the last *valid* datagram's source
            gcs.send_nowait(heartbeat(6))
            assert (await recv(vehicle)).custom_mode == 6
            assert vehicle.peer == gcs.local_address


async def test_garbage_does_not_redirect_the_peer():
    async with server() as vehicle:
        port = vehicle.local_address[1]
        async with client(port) as gcs:
            gcs.send_nowait(heartbeat(1))
            await recv(vehicle)
            with raw_socket() as junk:
                junk.sendto(b"\x55" * 40, ("127.0.0.1", port))
            gcs.send_nowait(heartbeat(2))
            await recv(vehicle)
            assert vehicle.codec.stats.garbage_bytes == 40
            assert vehicle.peer == gcs.local_address


async def test_raw_hook_sees_every_frame_both_ways():
    seen: list[tuple[Direction, bytes]] = []
    async with (
        UdpLink(
            endpoint="udpin:127.0.0.1:0",
            codec=codec(1),
            raw_hook=lambda d, frame: seen.append((d, frame)),
        ) as vehicle,
        client(vehicle.local_address[1]) as gcs,
    ):
        sent_out: list[bytes] = []
        gcs.raw_hook = lambda d, f: sent_out.append(f) if d is Direction.OUT else None
        gcs.send_nowait(heartbeat(1))
        gcs.send_nowait(heartbeat(2))
        await recv(vehicle)
        await recv(vehicle)
        vehicle.send_nowait(heartbeat(3))
        reply = await recv(gcs)
    assert [d for d, _ in seen] == [Direction.IN, Direction.IN, Direction.OUT]
    assert [f for _, f in seen[:2]] == sent_out
    assert seen[2][1] == bytes(reply.get_msgbuf())


async def test_on_messages_splits_a_datagram_after_its_last_marked_message():
    """With ``split_after``, one datagram's messages go over in two parts: up to and
    including the last message the predicate holds for, then the rest; the raw hook records
    each part just before it is handed over (so a recorder sees the consumer's order)."""
    events: list[tuple[str, bytes | list[int]]] = []  # ("hook", frame) or ("take", modes)
    vehicle = UdpLink(
        endpoint="udpin:127.0.0.1:0",
        codec=codec(1),
        raw_hook=lambda d, f: events.append(("hook", f)) if d is Direction.IN else None,
    )
    vehicle.on_messages = lambda part: events.append(("take", [m.custom_mode for m in part]))
    vehicle.split_after = lambda m: m.custom_mode >= 100  # the "positions" of this test
    async with vehicle, client(vehicle.local_address[1]) as gcs:
        sock = raw_socket()
        enc = codec(255)
        cases = ([1, 100, 2, 3], [1, 2], [1, 100], [100, 1, 101, 2], [5])
        for modes in cases:
            events.clear()
            sock.sendto(b"".join(enc.send(heartbeat(m)) for m in modes), vehicle.local_address)
            deadline = asyncio.get_running_loop().time() + TIMEOUT_S
            while sum(len(p) for k, p in events if k == "take") < len(modes):
                assert asyncio.get_running_loop().time() < deadline
                await asyncio.sleep(0.005)
            takes = [p for k, p in events if k == "take"]
            kinds = [k for k, _ in events]
            if modes == [1, 100, 2, 3]:
                assert takes == [[1, 100], [2, 3]]
                assert kinds == ["hook", "hook", "take", "hook", "hook", "take"]
            elif modes == [100, 1, 101, 2]:
                assert takes == [[100, 1, 101], [2]]  # after the last one
            else:
                assert takes == [modes]  # nothing after a marked message: one part
        sock.close()
        assert gcs.stats.tx_frames == 0
    assert vehicle.stats.queue_dropped == 0


async def test_full_inbox_drops_the_oldest_and_counts():
    arrived = asyncio.Event()
    count = {"n": 0}

    def hook(direction: Direction, frame: bytes) -> None:
        count["n"] += 1
        if count["n"] == 10:
            arrived.set()

    async with (
        UdpLink(
            endpoint="udpin:127.0.0.1:0", codec=codec(1), queue_size=3, raw_hook=hook
        ) as vehicle,
        client(vehicle.local_address[1]) as gcs,
    ):
        for i in range(10):
            gcs.send_nowait(heartbeat(i))
        await asyncio.wait_for(arrived.wait(), TIMEOUT_S)
        assert [m.custom_mode for m in vehicle.drain()] == [7, 8, 9]
        assert vehicle.stats.queue_dropped == 7
        assert vehicle.drain() == []


async def test_close_wakes_receivers_and_ends_iteration():
    link = server()
    async with link:
        waiter = asyncio.create_task(link.receive())
        iterated: list[object] = []

        async def consume() -> None:
            iterated.extend([msg async for msg in link.messages()])

        consumer = asyncio.create_task(consume())
        await asyncio.sleep(0)  # let both start waiting
    with pytest.raises(LinkClosedError):
        await asyncio.wait_for(waiter, TIMEOUT_S)
    await asyncio.wait_for(consumer, TIMEOUT_S)
    assert iterated == []
    assert not link.is_open
    with pytest.raises(LinkClosedError):
        link.send_nowait(heartbeat())
    with pytest.raises(LinkClosedError):
        await link.receive()
    current = asyncio.current_task()
    assert {t for t in asyncio.all_tasks() if not t.done()} == {current}


async def test_queued_messages_can_be_drained_after_close():
    both = asyncio.Event()
    vehicle = server()
    vehicle.raw_hook = lambda d, f: both.set() if vehicle.codec.stats.messages == 2 else None
    async with vehicle, client(vehicle.local_address[1]) as gcs:
        gcs.send_nowait(heartbeat(1))
        gcs.send_nowait(heartbeat(2))
        await asyncio.wait_for(both.wait(), TIMEOUT_S)  # both queued, none taken
    assert (await vehicle.receive()).custom_mode == 1
    assert (await vehicle.receive()).custom_mode == 2
    with pytest.raises(LinkClosedError):
        await vehicle.receive()


async def test_reusable_but_not_reentrant():
    link = server()
    async with link:
        first_port = link.local_address[1]
        with pytest.raises(TransportError, match="not reentrant"):
            await link.__aenter__()
    async with link:  # opens a fresh socket
        assert link.is_open
        assert link.local_address[1] > 0
        async with client(link.local_address[1]) as gcs:
            gcs.send_nowait(heartbeat(4))
            assert (await recv(link)).custom_mode == 4
    assert first_port > 0
    await link.aclose()  # idempotent


async def test_open_failure_is_a_transport_error():
    async with server() as vehicle:
        port = vehicle.local_address[1]
        taken = UdpLink(endpoint=f"udpin:127.0.0.1:{port}", codec=codec(2))
        with pytest.raises(TransportError, match="cannot open UDP socket"):
            async with taken:
                pass
        assert not taken.is_open


async def test_signed_link_over_udp():
    key = bytes(range(32))
    clock = lambda: 10**12  # noqa: E731

    async with UdpLink(
        endpoint="udpin:127.0.0.1:0",
        codec=codec(1, signing_key=key, timestamp_source=clock),
    ) as vehicle:
        port = vehicle.local_address[1]
        async with (
            UdpLink(
                endpoint=f"udpout:127.0.0.1:{port}",
                codec=codec(255, signing_key=key, timestamp_source=clock),
            ) as gcs,
            client(port) as intruder,
        ):
            intruder.send_nowait(build_message("COMMAND_LONG", target_system=1,
                                               target_component=1, command=400,
                                               confirmation=0, param1=0.0, param2=0.0,
                                               param3=0.0, param4=0.0, param5=0.0,
                                               param6=0.0, param7=0.0))  # fmt: skip
            gcs.send_nowait(heartbeat(9))
            msg = await recv(vehicle)
            assert msg.get_signed()
            assert msg.custom_mode == 9
            assert vehicle.codec.stats.unsigned_rejected == 1


def test_constructor_validates_before_io():
    with pytest.raises(EndpointError, match="udpin or udpout"):
        UdpLink(endpoint="serial:/dev/ttyS0:57600", codec=codec())
    with pytest.raises(EndpointError, match="ambiguous"):
        UdpLink(endpoint="udp:127.0.0.1:14550", codec=codec())
    with pytest.raises(LocalProtocolError, match="queue_size"):
        UdpLink(endpoint="udpin:127.0.0.1:0", codec=codec(), queue_size=0)
    with pytest.raises(LocalProtocolError, match="codec"):
        UdpLink(endpoint="udpin:127.0.0.1:0", codec=object())  # type: ignore[arg-type]
    with pytest.raises(TypeError):
        UdpLink("udpin:127.0.0.1:0", codec())  # type: ignore[call-arg]  # the misuse under test
    link = UdpLink(endpoint="udpin:127.0.0.1:0", codec=codec())
    with pytest.raises(TransportError, match="not open"):
        _ = link.local_address


def test_open_link_picks_the_transport():
    assert isinstance(open_link("udpin:127.0.0.1:0", codec()), UdpLink)
    assert isinstance(open_link("serial:/dev/ttyS0:57600", codec()), SerialLink)
    with pytest.raises(TransportError, match="no transport for tcp"):
        open_link("tcp:127.0.0.1:5760", codec())


async def test_interoperates_with_pymavlink_mavutil(monkeypatch):
    """An independent UDP peer: mavutil's udpout talks to our udpin and gets the reply."""
    from pymavlink import mavutil

    saved = (mavutil.mavlink, mavutil.current_dialect)
    monkeypatch.setenv("MAVLINK20", "1")
    try:
        async with server() as vehicle:
            port = vehicle.local_address[1]
            conn = mavutil.mavlink_connection(
                f"udpout:127.0.0.1:{port}", source_system=200, dialect="ardupilotmega"
            )
            try:
                conn.mav.heartbeat_send(6, 8, 0, 0, 4)
                msg = await recv(vehicle)
                assert (msg.get_type(), msg.get_srcSystem()) == ("HEARTBEAT", 200)
                assert vehicle.send_nowait(heartbeat(42))
                reply = await asyncio.to_thread(
                    conn.recv_match, type="HEARTBEAT", blocking=True, timeout=TIMEOUT_S
                )
                assert reply is not None
                assert (reply.custom_mode, reply.get_srcSystem()) == (42, 1)
            finally:
                conn.close()
    finally:
        mavutil.mavlink, mavutil.current_dialect = saved


def test_udp_port_bound_reads_the_kernels_tables_without_binding():
    import socket

    from companion.io.udp import udp_port_bound

    lo = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    lo.bind(("127.0.0.1", 0))
    wild = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    wild.bind(("0.0.0.0", 0))
    six = socket.socket(socket.AF_INET6, socket.SOCK_DGRAM)
    six.bind(("::1", 0))
    free = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    free.bind(("127.0.0.1", 0))
    free_port = free.getsockname()[1]
    free.close()
    try:
        assert udp_port_bound("127.0.0.1", lo.getsockname()[1]) is True
        assert udp_port_bound("127.0.0.1", wild.getsockname()[1]) is True  # the wildcard
        assert udp_port_bound("::1", six.getsockname()[1]) is True
        assert udp_port_bound("::1", lo.getsockname()[1]) is False  # IPv4 only
        assert udp_port_bound("127.0.0.1", free_port) is False
        assert udp_port_bound("localhost", lo.getsockname()[1]) is None  # not an address
    finally:
        for s in (lo, wild, six):
            s.close()
