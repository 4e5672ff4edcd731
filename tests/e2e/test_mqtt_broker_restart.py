"""The MQTT broker goes away mid-flight and comes back: no crash, the subscriber reconnects
with back-off, MQTT obstacles expire by their TTL meanwhile, the feed-lost speed cap holds
while they are gone, and everything comes back after the reconnection.

The companion runs as a task of the test's event loop (the service ``companion run``
runs, so the test can watch its obstacle store and subscriber while it flies); sim-bridge
is its own process, publishing the movers on a Mosquitto the test started
(``mqtt_broker``: ``stop()``/``start()`` keep the port). sim-bridge's MAVLink obstacle
messages are turned off, so MQTT is the only source of movers and losing it is losing the
feed. Pacing is ``--speed 4``, not lockstep: the TTLs and the feed-stale timeout count on
the companion's clock, and in lockstep the vehicle's time runs as fast as the two
processes can go (about 9x here), with no fixed ratio to that clock; at a fixed 4x the
outage is 12 s of the vehicle's time, and the test stays near 13 s of wall time.
"""

from __future__ import annotations

import asyncio
import time

from companion.planner.types import ObstacleSet
from companion.settings import FailsafeConfig
from sim_bridge.broadcast import MqttFeedConfig
from tests.e2e.harness import (
    hspeed,
    read_tlog,
    reaped,
    running_service,
    start_sim_bridge,
    stop_process,
    wait_for,
    write_companion_toml,
)
from tests.helpers import free_udp_port

MOVERS = {"bird_a", "bird_b", "drone_c", "balloon"}  # the crossing scenario's moving ones
_FEED_TTL_S = MqttFeedConfig().ttl_s  # what sim-bridge puts in each obstacle (1 s)
assert _FEED_TTL_S is not None  # the default feed gives every obstacle a TTL
TTL_S: float = _FEED_TTL_S
FEED_STALE_S = FailsafeConfig().obstacle_feed_stale_s  # 2 s
CAP_MPS = FailsafeConfig().feed_lost_speed_cap_mps  # 1 m/s
OUTAGE_S = 3.0
SLACK_S = 0.35

SIM_BRIDGE_TOML = """
[session.broadcast.obstacle_distance]
enabled = false
[session.broadcast.obstacle_distance_3d]
enabled = false
[session.broadcast.adsb]
enabled = false
"""


async def test_broker_restart_mid_flight(tmp_path, mqtt_broker, caplog):
    caplog.set_level("INFO", logger="companion")
    port = free_udp_port()
    tlog = tmp_path / "flight.tlog"
    cfg = write_companion_toml(
        tmp_path / "companion.toml",
        endpoint=f"udpin:127.0.0.1:{port}",
        tlog=tlog,
        mqtt_url=mqtt_broker.url,
    )
    sim_cfg = tmp_path / "sim_bridge.toml"
    sim_cfg.write_text(SIM_BRIDGE_TOML)
    samples: list[tuple[float, bool, frozenset[str]]] = []

    async with running_service(cfg, port) as run:
        svc = run.service

        def movers() -> frozenset[str]:
            snap: ObstacleSet = svc.store.snapshot(svc._clock())
            return frozenset(snap.ids) & MOVERS

        async def sample() -> None:
            while True:
                m = svc.mqtt
                samples.append((time.time(), bool(m and m.stats.connected), movers()))
                await asyncio.sleep(0.02)

        sampler = asyncio.create_task(sample())
        sim = start_sim_bridge(
            f"udpout:127.0.0.1:{port}",
            log=tmp_path / "sim_bridge.log",
            speed=4.0,
            mqtt_url=mqtt_broker.url,
            config=sim_cfg,
        )
        with reaped(sim):
            await wait_for(
                lambda: svc.engage.engaged and movers() == MOVERS, 40, "engaged, movers known"
            )
            await asyncio.sleep(1.0)
            assert svc.mqtt is not None
            sub = svc.mqtt.stats
            assert sub.connects == 1
            t_stop = time.time()
            await asyncio.to_thread(mqtt_broker.stop)
            await asyncio.sleep(OUTAGE_S - (time.time() - t_stop))
            assert not run.task.done()
            gone = samples[-1]
            t_start = time.time()
            await asyncio.to_thread(mqtt_broker.start)
            t_up = await wait_for(lambda: sub.reconnects == 1, 10, "the subscriber to reconnect")
            t_back = await wait_for(lambda: movers() == MOVERS, 5, "the movers to come back")
            await asyncio.sleep(2.0)
            stop_process(sim)
        sampler.cancel()
    assert run.task.exception() is None

    # the subscriber: one session ended, a few refused attempts spaced by the back-off
    print(
        f"broker restart: reconnected {t_up - t_start:.2f} s after the broker came back; "
        f"movers back {t_back - t_start:.2f} s; {sub}"
    )
    assert not gone[1]
    assert sub.disconnects >= 1
    assert 1 <= sub.connect_failures <= 4  # 0.5, 1, 2 s apart: no tight retry loop
    assert sub.reconnects == 1
    assert t_up - t_start <= 5.0  # the next back-off slot (at most 4 s away here)

    # the movers expired by their TTL after the broker went, not before
    vanished = next(t for t, _, ids in samples if t > t_stop and not ids)
    assert TTL_S - 0.15 <= vanished - t_stop <= TTL_S + SLACK_S
    assert all(ids == MOVERS for t, _, ids in samples if t_stop - 1.0 < t < t_stop + TTL_S - 0.15)
    assert all(not ids for t, _, ids in samples if vanished <= t <= t_start)
    assert svc.store.source_stats("mqtt").expired >= len(MOVERS)

    # the setpoints: uncapped before, capped once the feed was stale, uncapped again after
    records, st, _ = read_tlog(tlog)
    assert st.bad_records == 0
    sps = [
        (r.wall_s, r.msg)
        for r in records
        if r.sent and r.msg.get_type() == "SET_POSITION_TARGET_LOCAL_NED"
    ]
    before = [hspeed(m) for t, m in sps if t_stop - 1.0 <= t < t_stop]
    capped = [hspeed(m) for t, m in sps if t_stop + FEED_STALE_S + SLACK_S <= t < t_start]
    after = [hspeed(m) for t, m in sps if t_back + 0.3 <= t]
    assert max(before) > CAP_MPS + 0.5
    assert len(capped) > 20
    assert max(capped) <= CAP_MPS + 1e-6
    assert svc.control.stats.capped > 0
    assert max(after) > CAP_MPS + 0.5
    # logged once as it started, once as it ended (the feed is also 'lost' at start-up,
    # until the first message)
    logged = [(r.created, r.getMessage()) for r in caplog.records if r.name == "companion"]
    lost = [t for t, m in logged if "obstacle feed lost" in m and t > t_stop]
    lifted = [t for t, m in logged if "speed cap lifted" in m and t > t_stop]
    assert len(lost) == 1
    assert t_stop + FEED_STALE_S - 0.1 <= lost[0] <= t_stop + FEED_STALE_S + SLACK_S
    assert len(lifted) == 1
    assert t_start <= lifted[0] <= t_back + SLACK_S
