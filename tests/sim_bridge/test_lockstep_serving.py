"""While sim-bridge runs in lockstep (the answer read straight from the socket), everything
else is still served: a ground station on the second link gets its telemetry and answers to
its commands, and the MQTT publisher publishes (real loopback UDP, real Mosquitto)."""

from __future__ import annotations

import asyncio
import socket
import threading

import aiomqtt

from companion.link.codec import MavlinkCodec, MavMessage
from companion.obstacles.schema import ObstacleFeed, decode_payload
from sim_bridge.lockstep_client import LockstepClient, LockstepResult
from sim_bridge.scenario import load_scenario
from sim_bridge.server import ServerConfig, serve

SCENARIO = load_scenario("paper")
SECONDS = 40.0


async def test_lockstep_serves_a_ground_station_and_the_mqtt_publisher(mqtt_broker):
    peer = LockstepClient(rate_hz=50.0, timeout_s=10.0)
    gcs = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    gcs.bind(("127.0.0.1", 0))
    gcs.setblocking(False)
    codec = MavlinkCodec(system_id=255, component_id=190)
    cfg = ServerConfig(
        endpoints=[f"udpout:127.0.0.1:{peer.port}", f"udpout:127.0.0.1:{gcs.getsockname()[1]}"],
        lockstep=True,
        duration_s=SECONDS,
        mqtt={"url": mqtt_broker.url, "topic": "test/lockstep", "rate_hz": 1000.0},
    )
    result: dict[str, LockstepResult] = {}
    th = threading.Thread(target=lambda: result.update(r=peer.run(round(SECONDS * 1000))))
    feeds: list[ObstacleFeed] = []
    arrived = asyncio.Event()  # set at every payload the subscriber gets
    got: list[MavMessage] = []
    ready = asyncio.Event()
    addrs: list[tuple[str, int]] = []

    async def mqtt_listener() -> None:
        async with aiomqtt.Client(hostname="127.0.0.1", port=mqtt_broker.port) as client:
            await client.subscribe("test/lockstep")
            ready.set()
            async for message in client.messages:
                feeds.append(decode_payload(bytes(message.payload)))
                arrived.set()

    async def received(n: int) -> None:
        while len(feeds) < n:
            arrived.clear()
            await arrived.wait()

    async def ground_station() -> None:
        loop = asyncio.get_running_loop()
        asked = False
        while True:
            data = await loop.sock_recv(gcs, 65535)
            got.extend(codec.receive_datagram(data))
            if not asked and addrs:
                asked = True  # REQUEST_MESSAGE AUTOPILOT_VERSION, mid-run
                cmd = codec.encode(
                    "COMMAND_LONG",
                    target_system=1,
                    target_component=1,
                    command=512,
                    confirmation=0,
                    param1=148.0,
                    param2=0.0,
                    param3=0.0,
                    param4=0.0,
                    param5=0.0,
                    param6=0.0,
                    param7=0.0,
                )
                await loop.sock_sendto(gcs, cmd, addrs[1])

    listener = asyncio.create_task(mqtt_listener())
    await asyncio.wait_for(ready.wait(), 10)
    station = asyncio.create_task(ground_station())
    th.start()
    try:
        stats = await asyncio.wait_for(serve(SCENARIO, cfg, on_ready=addrs.extend), 60)
        # every payload the publisher completed reaches the subscriber: waited for (bounded)
        await asyncio.wait_for(received(stats.mqtt["published"]), 10)
        await asyncio.sleep(0.3)  # the ground station's last datagrams in flight
    finally:
        th.join(10)
        listener.cancel()
        station.cancel()
        gcs.close()
        peer.close()
    assert stats.lockstep_timeouts == 0
    assert stats.lockstep_frames == stats.frames - 1 == round(SECONDS / 0.02) - 1
    assert result["r"].last_time_boot_ms == round(SECONDS * 1000)
    types = [m.get_type() for m in got]
    assert types.count("HEARTBEAT") >= SECONDS - 2  # the ground station's link streams
    acks = [m for m in got if m.get_type() == "COMMAND_ACK" and m.command == 512]
    assert [a.result for a in acks] == [0]
    assert "AUTOPILOT_VERSION" in types
    assert len(feeds) >= 10
    ts = [f.t_s for f in feeds]
    assert ts == sorted(ts)
    # the publisher's own accounting, read after the server stopped it: every payload
    # offered was published, dropped, expired, or is still pending (PublisherStats). A
    # publish the stop cancelled in mid-flight is not counted published though its bytes
    # may have reached the broker already (it is the pending one, or it counts as dropped
    # and a newer one is pending): what the subscriber got is every payload published and
    # at most that one more
    mqtt = stats.mqtt
    print(f"lockstep serving: {len(feeds)} payloads received; publisher {mqtt}")
    pending = mqtt["offered"] - mqtt["published"] - mqtt["dropped"] - mqtt["expired"]
    assert pending in (0, 1)
    assert mqtt["published"] <= len(feeds) <= mqtt["published"] + pending
