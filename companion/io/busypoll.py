"""An asyncio event loop that polls its sockets for a bounded time before it sleeps.

Theory of operation
-------------------
When an event loop has nothing to do it sleeps in ``epoll_wait`` until a socket is
readable or a timer is due. Waking a sleeping process is not free: the sender's kernel
has to signal the sleeping CPU, and on a virtual machine that costs a VM exit on each
side. Measured on the project's 2-core CI machine, a loopback UDP ping-pong between two
processes takes 70 us per round trip with blocking reads and 6 us when the reader polls
instead, and a lockstep flight (sim-bridge waits for the companion's answer to every
position, the companion for the next position) pays that twice per 20 ms frame.

:class:`BusyPollSelector` is the platform's default selector with one change: a wait
that would block first polls (``select(0)``) for up to ``spin_s`` of wall time, then
blocks for what remains of the timeout. It never waits longer than asked, and a wait of
zero stays one poll, so the event loop's behaviour is unchanged; it only trades CPU for
latency while it spins. That trade suits a lockstep simulation (``companion demo``), where
the peer answers within a millisecond; on a companion computer flying a real vehicle at
50 Hz the daemon would burn CPU for nothing, so :func:`new_event_loop` with
``busy_poll_us = 0`` (the configuration's default) gives the standard loop.
"""

from __future__ import annotations

import asyncio
import selectors
import socket
import time
from collections.abc import Callable
from typing import Any

__all__ = ["BusyPollSelector", "new_event_loop", "recv_polling"]

_Base: Any = selectors.DefaultSelector


class BusyPollSelector(_Base):  # type: ignore[misc]  # DefaultSelector is an alias
    """``selectors.DefaultSelector`` that spins up to ``spin_s`` before blocking."""

    def __init__(self, spin_s: float) -> None:
        if not spin_s >= 0.0:
            raise ValueError(f"spin_s must be >= 0, got {spin_s!r}")
        super().__init__()
        self.spin_s = float(spin_s)
        self.spins = 0  # waits that were answered while spinning
        self.sleeps = 0  # waits that went on to block

    def select(self, timeout: float | None = None) -> list[tuple[selectors.SelectorKey, int]]:
        if self.spin_s <= 0.0 or (timeout is not None and timeout <= 0.0):
            ready: list[tuple[selectors.SelectorKey, int]] = super().select(timeout)
            return ready
        clock = time.perf_counter
        start = clock()
        spin = self.spin_s if timeout is None else min(self.spin_s, timeout)
        end = start + spin
        poll: Callable[[float | None], list[tuple[selectors.SelectorKey, int]]] = super().select
        while True:
            ready = poll(0)
            if ready:
                self.spins += 1
                return ready
            if clock() >= end:
                break
        self.sleeps += 1
        if timeout is None:
            return poll(None)
        return poll(max(0.0, timeout - (clock() - start)))


def new_event_loop(busy_poll_us: float = 0.0) -> asyncio.AbstractEventLoop:
    """The standard event loop, or one on a :class:`BusyPollSelector` when
    ``busy_poll_us`` > 0 (wall microseconds of polling before each sleep)."""
    if busy_poll_us < 0:
        raise ValueError(f"busy_poll_us must be >= 0, got {busy_poll_us!r}")
    if busy_poll_us == 0:
        return asyncio.new_event_loop()
    return asyncio.SelectorEventLoop(BusyPollSelector(busy_poll_us * 1e-6))


def recv_polling(sock: socket.socket, spin_s: float) -> tuple[bytes, Any] | None:
    """A datagram from the non-blocking ``sock`` if one arrives within ``spin_s`` of wall
    time, polling ``recvfrom`` meanwhile (a bounded busy wait); None if none did. The
    callers then sleep in ``select`` for what is left of their own timeout."""
    clock = time.perf_counter
    end = clock() + spin_s
    recv = sock.recvfrom
    while True:
        try:
            return recv(65535)
        except BlockingIOError:
            if clock() >= end:
                return None
