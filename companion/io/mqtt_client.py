"""Entering and leaving an aiomqtt client safely: shared by every MQTT edge (the
companion's obstacle subscriber, sim-bridge's publisher).

aiomqtt's connect runs in an executor thread and cannot be abandoned half-way, and
aiomqtt 2.5 leaves the socket of an attempt that timed out waiting for CONNACK open and
registered with the event loop. These three functions keep a reconnecting client from
leaking connections whatever fails or is cancelled.

Two things here need aiomqtt's paho-mqtt client, which aiomqtt 2.5 keeps private (its
``_client``; no accessor, no socket hook, and it owns every paho callback): the socket, to
re-arm TCP_QUICKACK (:func:`quick_ack`), and paho's ``disconnect()``, to close the socket
of a failed attempt (:func:`abandon_client`). Both go through :func:`_paho_client`, the
one place that reaches it.
"""

from __future__ import annotations

import asyncio
import contextlib
import socket
from collections.abc import Callable
from typing import Final

import aiomqtt

__all__ = [
    "TCP_NODELAY_OPTIONS",
    "abandon_client",
    "enter_client",
    "leave_client",
    "quick_ack",
]

#: socket options for every MQTT client here (aiomqtt's ``socket_options``): without
#: TCP_NODELAY, Nagle's algorithm holds each small publish until the previous one is
#: acknowledged, and with QoS 0 the broker has nothing to send back, so the ACK waits for
#: the delayed-ACK timer (40 ms on Linux): obstacle payloads arrived up to that late
TCP_NODELAY_OPTIONS: Final = ((socket.IPPROTO_TCP, socket.TCP_NODELAY, 1),)


def quick_ack(client: aiomqtt.Client) -> Callable[[], None]:
    """A function that asks the kernel to acknowledge what ``client`` receives at once.

    The same stall in the other direction: a broker that does not set TCP_NODELAY on its
    own sockets (Mosquitto's ``set_tcp_nodelay`` is off by default) holds each small
    message for the subscriber until the previous one is acknowledged, and a subscriber
    with nothing to send acknowledges on the delayed-ACK timer. Linux's TCP_QUICKACK makes
    the next acknowledgements immediate; it is not permanent, so the subscriber calls this
    after every message (one setsockopt). A no-op where the option or the socket is not
    there (another OS, a WebSocket transport).
    """
    option = getattr(socket, "TCP_QUICKACK", None)
    paho = _paho_client(client)
    get_socket = getattr(paho, "socket", None)
    sock = get_socket() if callable(get_socket) else None
    if option is None or not isinstance(sock, socket.socket):
        return lambda: None

    def arm() -> None:
        with contextlib.suppress(OSError):  # closed under us: the reader will notice
            sock.setsockopt(socket.IPPROTO_TCP, option, 1)

    arm()
    return arm


async def enter_client(client: aiomqtt.Client) -> None:
    """``client.__aenter__``, leaving nothing open when it fails or is cancelled.

    Cancelled, it lets the attempt finish and then closes what it opened.
    """
    attempt = asyncio.ensure_future(client.__aenter__())
    try:
        await asyncio.shield(attempt)
    except asyncio.CancelledError:
        try:
            await attempt
        except aiomqtt.MqttError:
            abandon_client(client)
        else:
            await leave_client(client)
        raise
    except aiomqtt.MqttError:
        abandon_client(client)
        raise


async def leave_client(client: aiomqtt.Client) -> None:
    """``client.__aexit__``, a broker already gone included."""
    with contextlib.suppress(aiomqtt.MqttError):
        await client.__aexit__(None, None, None)


def abandon_client(client: aiomqtt.Client) -> None:
    """Close the socket of a connection attempt that failed.

    paho's ``disconnect()`` queues a DISCONNECT and closes the socket once it is written,
    through aiomqtt's own socket callbacks; with no socket it does nothing. (aiomqtt's
    public ``__aexit__`` would call it too, but it logs a warning for every refused attempt,
    which has no socket, and waits for the disconnection.)
    """
    disconnect = getattr(_paho_client(client), "disconnect", None)
    if callable(disconnect):
        with contextlib.suppress(Exception):
            disconnect()


def _paho_client(client: aiomqtt.Client) -> object:
    """aiomqtt's paho-mqtt client, or None: the one reach into aiomqtt's privates.

    aiomqtt 2.5.1 offers no public way to the connection's socket or to paho's
    ``disconnect()``: ``socket_options`` are fixed tuples applied once after connecting,
    and the paho callbacks that see the socket (``on_socket_open`` ...) are aiomqtt's own,
    set in its constructor. So this reads the private ``_client``, with ``getattr``, so
    that a change in aiomqtt costs TCP_QUICKACK or a leaked socket, never a crash.
    """
    return getattr(client, "_client", None)
