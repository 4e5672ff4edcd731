"""sd_notify over a real AF_UNIX datagram socket, as systemd listens."""

from __future__ import annotations

import socket

from companion.io.systemd import Notifier


def test_ready_and_watchdog_reach_the_socket(tmp_path):
    path = str(tmp_path / "notify.sock")
    with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as srv:
        srv.bind(path)
        srv.settimeout(2)
        n = Notifier({"NOTIFY_SOCKET": path, "WATCHDOG_USEC": "5000000"})
        assert n.enabled
        assert n.watchdog_interval_s == 2.5
        assert n.ready("flying")
        assert srv.recv(100) == b"READY=1\nSTATUS=flying"
        assert n.watchdog()
        assert srv.recv(100) == b"WATCHDOG=1"
        assert n.stopping()
        assert srv.recv(100) == b"STOPPING=1"
        assert n.sent == 3


def test_outside_systemd_everything_is_a_no_op(tmp_path):
    n = Notifier({})
    assert not n.enabled
    assert n.watchdog_interval_s is None
    assert n.ready() is False
    gone = Notifier({"NOTIFY_SOCKET": str(tmp_path / "missing.sock")})
    assert gone.ready() is False
    assert gone.errors == 1
