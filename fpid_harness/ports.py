"""Free loopback ports for the processes the harness starts (the demo's links, the test
brokers). A port is free the moment it is looked up; the caller binds it soon after."""

from __future__ import annotations

import socket

__all__ = ["HOST", "free_tcp_port", "free_udp_port"]

HOST = "127.0.0.1"


def free_udp_port() -> int:
    """A UDP port on 127.0.0.1 that was free a moment ago."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind((HOST, 0))
        return int(s.getsockname()[1])


def free_tcp_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago (nothing listens on it)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((HOST, 0))
        return int(s.getsockname()[1])
