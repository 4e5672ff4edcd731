"""The tests' helpers, in one place: free loopback ports (the harness's own), a task that
runs while a block runs (an MQTT edge, a server), and two MAVLink codecs wired back to
back in memory.

:class:`ConnectionPair` is the MAVLink counterpart of the ``ConnectionPair`` helpers of h11 and
wsproto: what one end sends is fed straight into the other end, so protocol code is tested
without sockets, threads or clocks. An optional ``wire`` function sits in the middle to
corrupt, split or drop bytes, and ``chunk`` feeds the receiver in pieces of that many bytes
(1 = a serial line delivering one byte at a time).
"""

from __future__ import annotations

import asyncio
import contextlib
from collections.abc import AsyncIterator, Callable, Coroutine
from typing import Any

from companion.link.codec import LocalProtocolError, MavlinkCodec, MavMessage, build_message
from fpid_harness.ports import free_tcp_port, free_udp_port

__all__ = [
    "WAIT_S",
    "ConnectionPair",
    "free_tcp_port",
    "free_udp_port",
    "received_ack",
    "running_task",
]

#: the bound on every wait of a test (the conditions are normally met in milliseconds)
WAIT_S = 10.0


class ConnectionPair:
    """Two codecs, ``a`` and ``b``, connected in memory in both directions."""

    def __init__(
        self,
        *,
        a: MavlinkCodec,
        b: MavlinkCodec,
        wire: Callable[[bytes], bytes] | None = None,
        chunk: int | None = None,
    ) -> None:
        if chunk is not None and chunk < 1:
            raise LocalProtocolError(f"chunk = {chunk!r}: must be >= 1 or None")
        self.a = a
        self.b = b
        self.wire = wire
        self.chunk = chunk

    def a_to_b(self, *msgs: MavMessage) -> list[MavMessage]:
        """``a`` sends ``msgs``; return what ``b`` received."""
        return self._carry(self.a, self.b, msgs)

    def b_to_a(self, *msgs: MavMessage) -> list[MavMessage]:
        """``b`` sends ``msgs``; return what ``a`` received."""
        return self._carry(self.b, self.a, msgs)

    def _carry(
        self, sender: MavlinkCodec, receiver: MavlinkCodec, msgs: tuple[MavMessage, ...]
    ) -> list[MavMessage]:
        data = b"".join(sender.send(m) for m in msgs)
        if self.wire is not None:
            data = self.wire(data)
        if self.chunk is None:
            return receiver.receive_data(data)
        out: list[MavMessage] = []
        for i in range(0, len(data), self.chunk):
            out.extend(receiver.receive_data(data[i : i + self.chunk]))
        return out


@contextlib.asynccontextmanager
async def running_task(
    coro: Coroutine[Any, Any, None], name: str, *, stop_within_s: float = WAIT_S
) -> AsyncIterator[asyncio.Task[None]]:
    """``coro`` as a named task while the block runs; cancelled at its end and awaited (at
    most ``stop_within_s``), so no test leaves a client or a server running behind it."""
    task = asyncio.create_task(coro, name=name)
    try:
        yield task
    finally:
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            async with asyncio.timeout(stop_within_s):
                await task


def received_ack(
    command: int,
    result: int,
    *,
    src: tuple[int, int],
    target: tuple[int, int],
    receiver: tuple[int, int],
) -> list[MavMessage]:
    """A COMMAND_ACK sent by ``src`` to ``target`` (0, 0: broadcast), as ``receiver``
    decodes it off the wire."""
    msg = build_message(
        "COMMAND_ACK",
        command=command,
        result=result,
        progress=0,
        result_param2=0,
        target_system=target[0],
        target_component=target[1],
    )
    pair = ConnectionPair(
        a=MavlinkCodec(system_id=src[0], component_id=src[1]),
        b=MavlinkCodec(system_id=receiver[0], component_id=receiver[1]),
    )
    return pair.a_to_b(msg)
