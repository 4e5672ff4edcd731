"""Entering and leaving an aiomqtt client safely: shared by every MQTT edge (the
companion's obstacle subscriber, sim-bridge's publisher).

aiomqtt's connect runs in an executor thread and cannot be abandoned half-way, and
aiomqtt 2.5 leaves the socket of an attempt that timed out waiting for CONNACK open and
registered with the event loop. These three functions keep a reconnecting client from
leaking connections whatever fails or is cancelled.
"""

from __future__ import annotations

import asyncio
import contextlib

import aiomqtt

__all__ = ["abandon_client", "enter_client", "leave_client"]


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
    through aiomqtt's own socket callbacks; with no socket it does nothing. The paho client
    is aiomqtt's private ``_client``: reached with ``getattr`` so that a change in aiomqtt
    costs a leak, never a crash.
    """
    paho = getattr(client, "_client", None)
    disconnect = getattr(paho, "disconnect", None)
    if callable(disconnect):
        with contextlib.suppress(Exception):
            disconnect()
