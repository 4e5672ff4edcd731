"""A bug in the intake (an exception that is not a planner failure) in the link's read
callback: the daemon stops and run() raises it, rather than asyncio only logging it and the
daemon flying on without taking anything in."""

from __future__ import annotations

import asyncio
import socket

import pytest

from companion.link.codec import MavlinkCodec
from companion.service import CompanionService
from companion.settings import load_companion_config
from tests.e2e.harness import write_companion_toml
from tests.helpers import free_udp_port


async def test_an_exception_in_the_intake_stops_the_daemon_and_is_raised(tmp_path, caplog):
    port = free_udp_port()
    cfg = write_companion_toml(
        tmp_path / "companion.toml",
        endpoint=f"udpin:127.0.0.1:{port}",
        tlog=tmp_path / "flight.tlog",
    )
    svc = CompanionService(load_companion_config(cfg, environ={}))

    def broken(*_args: object, **_kwargs: object) -> None:
        raise RuntimeError("intake bug")

    svc.engage.handle = broken  # type: ignore[method-assign]
    stop = asyncio.Event()
    task = asyncio.create_task(svc.run(stop))
    autopilot = MavlinkCodec(system_id=1, component_id=1)
    heartbeat = autopilot.encode(
        "HEARTBEAT",
        type=2,
        autopilot=12,
        base_mode=29,
        custom_mode=0,
        system_status=3,
        mavlink_version=3,
    )
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        for _ in range(100):  # until the daemon's socket is up and takes it
            s.sendto(heartbeat, ("127.0.0.1", port))
            await asyncio.sleep(0.02)
            if task.done():
                break
    with pytest.raises(RuntimeError, match="intake bug"):
        await asyncio.wait_for(task, 10)
    assert stop.is_set()
    assert "taking in received messages failed" in caplog.text
    assert (tmp_path / "flight.tlog").exists()  # recorded and closed on the way out
