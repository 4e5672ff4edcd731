"""Garbage on the MAVLink port and malformed MQTT payloads during a whole flight: counted,
dropped, the flight unaffected.

The companion runs as a task of the test's event loop (the service ``companion run``
runs, so its counters can be read), sim-bridge as its own process in lockstep, flying the
``crossing`` scenario to the end with the movers published on a Mosquitto of the test's
own. Meanwhile the test sends, from a socket of its own, datagrams of random bytes,
truncated frames and frames with a broken CRC (one of them a LOCAL_POSITION_NED that would
teleport the vehicle if it were believed) to the companion's UDP port, and publishes on
the obstacle topic payloads that are not UTF-8, not JSON, another schema, NaN, out of
range and over the size limit. The random bytes are checked beforehand to hold no valid
frame: a valid frame from another address would, by design (MAVProxy's ``udpin``), become
the companion's peer.
"""

from __future__ import annotations

import asyncio
import json
import random
import socket
from collections import Counter

import aiomqtt

from companion.link.codec import MavlinkCodec, build_message
from companion.obstacles.schema import PayloadProblem
from fpid_harness.demo import metrics_from_tlog
from sim_bridge.io.mqtt import DEFAULT_TOPIC
from sim_bridge.scenario import load_scenario
from tests.e2e.harness import (
    finish_sim_bridge,
    is_brake,
    read_tlog,
    reaped,
    running_service,
    start_sim_bridge,
    write_companion_toml,
)
from tests.helpers import free_udp_port

GOOD = {
    "schema": "fpid-apfm/obstacles",
    "version": 1,
    "seq": 0,
    "t_s": 0.0,
    "frame": "LOCAL_NED",
    "source": "intruder",
    "obstacles": [
        {"id": "x", "position_ned_m": [0.0, 0.0, -15.0], "velocity_ned_mps": [0.0, 0.0, 0.0],
         "radius_m": 1.0},
    ],
}  # fmt: skip


def _variant(**obstacle: object) -> bytes:
    feed = json.loads(json.dumps(GOOD))
    feed["obstacles"][0].update(obstacle)
    return json.dumps(feed).encode()


BAD_PAYLOADS: list[tuple[PayloadProblem, bytes]] = [
    (PayloadProblem.NOT_UTF8, b"\xff\xfe\x00obstacles"),
    (PayloadProblem.NOT_JSON, b'{"schema": "fpid-apfm/obstacles", '),
    (PayloadProblem.WRONG_SCHEMA, json.dumps({**GOOD, "schema": "other"}).encode()),
    (PayloadProblem.WRONG_SCHEMA, json.dumps({**GOOD, "version": 99}).encode()),
    # a NaN radius right on the vehicle's path: must be refused, never planned with
    (PayloadProblem.INVALID, _variant(radius_m=float("nan"))),
    (PayloadProblem.INVALID, _variant(position_ned_m=[1e300, 0.0, -15.0])),
    (PayloadProblem.INVALID, _variant(radius_m="1.0")),
    (PayloadProblem.WRONG_SCHEMA, json.dumps([1, 2, 3]).encode()),
    (PayloadProblem.TOO_LARGE, b'{"pad": "' + b"x" * (1 << 20) + b'"}'),
]


def _garbage_datagrams(rng: random.Random) -> tuple[list[bytes], Counter[str]]:
    """One round of bad datagrams, by kind."""
    evil = MavlinkCodec(system_id=1, component_id=1)  # poses as the autopilot
    teleport = evil.send(
        build_message(
            "LOCAL_POSITION_NED",
            time_boot_ms=1,
            x=500.0,
            y=500.0,
            z=-300.0,
            vx=30.0,
            vy=0.0,
            vz=0.0,
        )
    )
    beat = evil.send(
        build_message(
            "HEARTBEAT",
            type=2,
            autopilot=12,
            base_mode=0,
            custom_mode=0,
            system_status=4,
            mavlink_version=3,
        )
    )
    out: list[bytes] = []
    kinds: Counter[str] = Counter()
    probe = MavlinkCodec(system_id=9, component_id=9)
    while True:  # random bytes that hold no valid frame (seeded: the same every run)
        data = rng.randbytes(rng.randrange(1, 300))
        if not probe.receive_datagram(data):
            break
    out.append(data)
    kinds["random"] += 1
    for frame in (teleport, beat):
        broken = bytearray(frame)
        broken[-1] ^= 0x5A  # CRC
        out.append(bytes(broken))
        kinds["bad_crc"] += 1
        out.append(frame[: len(frame) // 2])
        kinds["truncated"] += 1
    return out, kinds


async def test_garbage_and_malformed_payloads_are_counted_and_the_flight_is_unaffected(
    tmp_path, mqtt_broker, caplog
):
    caplog.set_level("INFO", logger="companion")
    port = free_udp_port()
    tlog = tmp_path / "flight.tlog"
    cfg = write_companion_toml(
        tmp_path / "companion.toml",
        endpoint=f"udpin:127.0.0.1:{port}",
        tlog=tlog,
        mqtt_url=mqtt_broker.url,
    )
    sc = load_scenario("crossing")
    sent_udp: Counter[str] = Counter()
    sent_mqtt: Counter[PayloadProblem] = Counter()
    stop_noise = asyncio.Event()

    async def udp_noise() -> None:
        rng = random.Random(5)
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.bind(("127.0.0.1", 0))
            s.setblocking(False)
            while not stop_noise.is_set():
                batch, kinds = _garbage_datagrams(rng)
                for d in batch:
                    s.sendto(d, ("127.0.0.1", port))
                sent_udp.update(kinds)
                await asyncio.sleep(0.01)  # a lockstep flight takes only seconds

    async def mqtt_noise() -> None:
        small = [(k, p) for k, p in BAD_PAYLOADS if k is not PayloadProblem.TOO_LARGE]
        huge = [(k, p) for k, p in BAD_PAYLOADS if k is PayloadProblem.TOO_LARGE]
        async with aiomqtt.Client(mqtt_broker.host, mqtt_broker.port) as client:
            i = 0
            while not stop_noise.is_set():
                # every small one each round; the 1 MiB one every 20th round
                for kind, payload in small + (huge if i % 20 == 0 else []):
                    await client.publish(DEFAULT_TOPIC, payload, qos=1)
                    sent_mqtt[kind] += 1
                i += 1
                await asyncio.sleep(0.1)

    async with running_service(cfg, port) as run:
        svc = run.service
        sim = start_sim_bridge(
            f"udpout:127.0.0.1:{port}",
            log=tmp_path / "sim_bridge.log",
            lockstep=True,
            duration_s=sc.duration_s,
            mqtt_url=mqtt_broker.url,
        )
        with reaped(sim):
            noise = [asyncio.create_task(udp_noise()), asyncio.create_task(mqtt_noise())]
            try:
                stats = await asyncio.to_thread(finish_sim_bridge, sim, 90)
            finally:
                stop_noise.set()
                await asyncio.gather(*noise)
        await asyncio.sleep(0.3)  # the last payloads arrive
    assert run.task.done()
    assert run.task.exception() is None

    # UDP: every bad datagram dropped and counted by kind; the real peer kept
    rx = svc.codec.stats
    assert sent_udp["random"] > 100
    assert rx.bad_crc >= sent_udp["bad_crc"]
    assert rx.truncated >= sent_udp["truncated"]
    assert rx.garbage_bytes > 0
    # MQTT: every malformed payload refused, counted by kind; sim-bridge's all taken
    m = svc.mqtt
    assert m is not None
    assert dict(m.stats.bad) == dict(sent_mqtt)
    assert m.stats.valid == m.stats.messages - sum(sent_mqtt.values()) > 100
    assert m.stats.connects == 1
    assert m.stats.reconnects == 0
    assert "x" not in svc.store  # nothing of the bad payloads reached the store
    # the counters are in the daemon's exit log too
    exit_lines = [r.getMessage() for r in caplog.records if "counters" in r.getMessage()]
    assert exit_lines, "the daemon did not log its counters at exit"
    assert f'"bad_crc":{rx.bad_crc}' in exit_lines[-1]
    assert "not_json" in exit_lines[-1]

    # the flight: completed, no collision, 50 Hz of setpoints, the vehicle never teleported
    assert stats["lockstep_timeouts"] == 0
    metrics = metrics_from_tlog(tlog, sc, sc.planner.vehicle_radius_m)
    print(
        f"bad input: {dict(sent_udp)} datagrams, {dict(sent_mqtt)} payloads; "
        f"flight {stats['wall_s']} s wall; {metrics}"
    )
    assert metrics["completed"]
    assert metrics["collisions"] == 0
    assert metrics["limit_violations"] == 0
    assert 45 <= metrics["setpoint_rate_hz"] <= 55
    assert metrics["max_speed_mps"] < 10
    assert svc.control.stats.planner_errors == 0
    # no brake while the vehicle's telemetry flowed (one may follow its end: stale)
    records, _, _ = read_tlog(tlog)
    last_rx = max(r.wall_s for r in records if r.msg.get_type() == "LOCAL_POSITION_NED")
    flight = [
        r.msg
        for r in records
        if r.sent and r.msg.get_type() == "SET_POSITION_TARGET_LOCAL_NED" and r.wall_s <= last_rx
    ]
    assert len(flight) > 3000
    assert not any(is_brake(m) for m in flight)
