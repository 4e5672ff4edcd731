"""sim-bridge publishes the scenario's obstacles: MAVLink telemetry over UDP, and JSON on
a real Mosquitto broker (started by the test on a free port)."""

from __future__ import annotations

import asyncio
import socket
import time
from pathlib import Path

import aiomqtt

from companion.link.codec import MavlinkCodec, MavMessage
from companion.obstacles.schema import ObstacleFeed, decode_payload
from sim_bridge.scenario import load_scenario
from sim_bridge.server import ServerConfig, serve

SCENARIO = load_scenario("paper")


def udp_client() -> tuple[socket.socket, int]:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    s.setblocking(False)
    return s, int(s.getsockname()[1])


async def test_obstacles_on_mavlink_and_mqtt(mqtt_broker):
    sock, port = udp_client()
    codec = MavlinkCodec(system_id=255, component_id=190)
    cfg = ServerConfig(
        endpoints=[f"udpout:127.0.0.1:{port}"],
        speed=5.0,
        duration_s=6.0,
        mqtt={"url": mqtt_broker.url, "topic": "test/obstacles", "rate_hz": 20.0},
    )
    got: dict[str, list[MavMessage]] = {
        "OBSTACLE_DISTANCE_3D": [],
        "ADSB_VEHICLE": [],
        "OBSTACLE_DISTANCE": [],
    }
    feeds: list[ObstacleFeed] = []

    async def mqtt_listener() -> None:
        async with aiomqtt.Client(hostname="127.0.0.1", port=mqtt_broker.port) as client:
            await client.subscribe("test/obstacles")
            ready.set()
            async for message in client.messages:
                feeds.append(decode_payload(bytes(message.payload)))
                if len(feeds) >= 3:
                    return

    async def udp_listener() -> None:
        loop = asyncio.get_running_loop()
        end = time.monotonic() + 10
        while time.monotonic() < end and not all(len(v) >= 3 for v in got.values()):
            data = await loop.sock_recv(sock, 65535)
            for m in codec.receive_datagram(data):
                if m.get_type() in got:
                    got[m.get_type()].append(m)

    ready = asyncio.Event()
    listener = asyncio.create_task(mqtt_listener())
    await asyncio.wait_for(ready.wait(), 10)
    server = asyncio.create_task(serve(SCENARIO, cfg))
    await asyncio.wait_for(udp_listener(), 15)
    await asyncio.wait_for(listener, 15)
    stats = await asyncio.wait_for(server, 15)
    sock.close()

    ids = {o.id for o in SCENARIO.obstacles}
    # MAVLink: one OBSTACLE_DISTANCE_3D per obstacle, stable ids; ADS-B for the transponder
    # mover only; a 72-sector range scan
    ids_3d = {m.obstacle_id for m in got["OBSTACLE_DISTANCE_3D"]}
    assert ids_3d <= set(range(len(ids)))
    assert len(ids_3d) == len(ids)
    callsigns = {m.callsign for m in got["ADSB_VEHICLE"]}
    assert callsigns == {"DRONE2"}
    assert all(len(m.distances) == 72 for m in got["OBSTACLE_DISTANCE"])
    # MQTT: the schema's snapshots, every obstacle with its geometry
    assert len(feeds) >= 3
    assert {o.id for o in feeds[-1].obstacles} == ids
    tree = next(o for o in feeds[-1].obstacles if o.id == "tree_1")
    assert (tree.radius_m, tree.half_height_m) == (1.2, 20.0)
    assert [f.seq for f in feeds] == sorted(f.seq for f in feeds)
    assert stats.mqtt["published"] >= 3


def test_sim_bridge_with_mqtt_stops_cleanly_when_faster_than_real_time(mqtt_broker):
    """Regression: a publisher cancelled inside aiomqtt's publish used to hang the exit."""
    import subprocess
    import sys

    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "sim_bridge.cli",
            "--speed",
            "20",
            "--duration",
            "30",
            "--endpoint",
            "udpout:127.0.0.1:9",
            "--mqtt",
            mqtt_broker.url,
            "--stats",
        ],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
        cwd=Path(__file__).resolve().parents[2],
    )
    assert proc.returncode == 0, proc.stderr
    import json

    stats = json.loads(proc.stdout)
    assert stats["mqtt"]["published"] > 200  # every 10 Hz payload of 30 s, not thinned
