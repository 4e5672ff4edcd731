"""The busy-polling event loop (companion.io.busypoll): same results as the standard loop,
never a wait longer than asked, and a spin that ends in a sleep when nothing comes."""

from __future__ import annotations

import asyncio
import socket
import threading
import time

import pytest

from companion.io.busypoll import BusyPollSelector, new_event_loop
from companion.settings import CompanionConfig


def _pair() -> tuple[socket.socket, socket.socket]:
    a = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    b = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    for s in (a, b):
        s.bind(("127.0.0.1", 0))
        s.setblocking(False)
    return a, b


def test_a_datagram_already_waiting_is_found_by_the_first_poll():
    a, b = _pair()
    sel = BusyPollSelector(0.05)
    try:
        sel.register(b, 1)  # EVENT_READ
        a.sendto(b"x", b.getsockname())
        t0 = time.perf_counter()
        ready = sel.select(1.0)
        assert time.perf_counter() - t0 < 0.04
        assert [k.fileobj for k, _ in ready] == [b]
        assert (sel.spins, sel.sleeps) == (1, 0)
    finally:
        sel.close()
        a.close()
        b.close()


def test_a_datagram_that_comes_during_the_spin_is_taken_without_sleeping():
    a, b = _pair()
    sel = BusyPollSelector(0.5)
    try:
        sel.register(b, 1)
        timer = threading.Timer(0.02, lambda: a.sendto(b"y", b.getsockname()))
        timer.start()
        ready = sel.select(2.0)
        timer.join()
        assert [k.fileobj for k, _ in ready] == [b]
        assert (sel.spins, sel.sleeps) == (1, 0)
    finally:
        sel.close()
        a.close()
        b.close()


@pytest.mark.parametrize(("spin_s", "timeout_s"), [(0.005, 0.05), (0.2, 0.03)])
def test_nothing_to_read_waits_the_timeout_not_longer(spin_s, timeout_s):
    _, b = _pair()
    sel = BusyPollSelector(spin_s)
    try:
        sel.register(b, 1)
        t0 = time.perf_counter()
        assert sel.select(timeout_s) == []
        took = time.perf_counter() - t0
        assert timeout_s * 0.9 <= took < timeout_s + 0.05
        # a spin shorter than the timeout goes on to sleep; a longer one is cut to it
        assert sel.sleeps == 1
        assert sel.spins == 0
        assert sel.select(0) == []  # a zero wait stays one poll
    finally:
        sel.close()
        b.close()


def test_a_spin_of_zero_and_bad_values():
    with pytest.raises(ValueError, match="spin_s"):
        BusyPollSelector(-1.0)
    with pytest.raises(ValueError, match="spin_s"):
        BusyPollSelector(float("nan"))
    with pytest.raises(ValueError, match="busy_poll_us"):
        new_event_loop(-5.0)
    loop = new_event_loop(0.0)
    try:
        assert not isinstance(getattr(loop, "_selector", None), BusyPollSelector)
    finally:
        loop.close()


def test_the_busy_poll_loop_runs_an_echo_and_timers_like_the_standard_one():
    async def echo_round_trips(n: int) -> list[bytes]:
        loop = asyncio.get_running_loop()
        got: asyncio.Queue[bytes] = asyncio.Queue()

        class Echo(asyncio.DatagramProtocol):
            def connection_made(self, transport):
                self.t = transport

            def datagram_received(self, data, addr):
                self.t.sendto(data, addr)

        class Sink(asyncio.DatagramProtocol):
            def datagram_received(self, data, addr):
                got.put_nowait(data)

        server, _ = await loop.create_datagram_endpoint(Echo, local_addr=("127.0.0.1", 0))
        client, _ = await loop.create_datagram_endpoint(Sink, local_addr=("127.0.0.1", 0))
        out = []
        try:
            for i in range(n):
                client.sendto(b"%d" % i, server.get_extra_info("sockname"))
                out.append(await asyncio.wait_for(got.get(), 2.0))
            t0 = loop.time()
            await asyncio.sleep(0.02)  # a timer still fires on time
            assert 0.019 <= loop.time() - t0 < 0.1
        finally:
            server.close()
            client.close()
        return out

    loop = new_event_loop(2000.0)
    try:
        selector = loop._selector  # type: ignore[attr-defined]
        assert isinstance(selector, BusyPollSelector)
        assert loop.run_until_complete(echo_round_trips(50)) == [b"%d" % i for i in range(50)]
        assert selector.spins > 0
    finally:
        loop.close()


def test_the_configuration_field_is_validated():
    assert CompanionConfig().link.busy_poll_us == 0.0
    assert CompanionConfig.model_validate({"link": {"busy_poll_us": 500}}).link.busy_poll_us == 500
    with pytest.raises(ValueError, match="busy_poll_us"):
        CompanionConfig.model_validate({"link": {"busy_poll_us": -1}})


def test_recv_polling_returns_a_datagram_or_none_after_the_spin():
    from companion.io.busypoll import recv_polling

    a, b = _pair()
    try:
        t0 = time.perf_counter()
        assert recv_polling(b, 0.02) is None
        assert time.perf_counter() - t0 >= 0.02
        a.sendto(b"z", b.getsockname())
        data, addr = recv_polling(b, 1.0) or (b"", None)
        assert (data, addr) == (b"z", a.getsockname())
    finally:
        a.close()
        b.close()
