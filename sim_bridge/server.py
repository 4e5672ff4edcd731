"""The asyncio edge of sim-bridge: UDP links, pacing, lockstep, shutdown.

Theory of operation
-------------------
One :class:`~sim_bridge.session.SitlSession` (all simulation and MAVLink logic, sans-IO)
sits behind one :class:`~companion.io.udp.UdpLink` per endpoint. One ``TaskGroup`` runs the
pacing loop, which, like an autopilot's main loop, takes in everything the links queued,
advances simulated time by one frame of ``frame_s`` and sends what the session queued
(several frames per datagram), plus the MQTT publisher when one is configured.

Pacing:

* **real time** (default) and **``speed`` N**: frame k is computed when the wall clock
  reaches ``k * frame_s / N`` after start, so simulated time runs N times faster than the
  wall clock (a late frame is not skipped: the simulation catches up, frames never drop);
* **lockstep**: simulated time advances only as fast as the companion answers. The
  handshake: every LOCAL_POSITION_NED carries ``time_boot_ms``; the companion answers each
  one with a message stamped with that ``time_boot_ms`` (normally the
  SET_POSITION_TARGET_LOCAL_NED it planned from that position; any message with a
  ``time_boot_ms`` field counts, e.g. a NAMED_VALUE_FLOAT, so a companion that is not
  commanding can still keep time). After each frame that sent a position on the lockstep
  link (the first endpoint) the loop waits until the answer is back, sending everything
  the companion sent before its answer into the simulation first, then advances at once,
  with no wall-clock sleep: a deterministic companion gives a bit-identical flight. The
  peer should listen before sim-bridge starts; it has ``lockstep_start_timeout_s`` to
  answer the first position. Whenever it falls silent for ``lockstep_timeout_s`` of wall
  time, the loop paces at ``speed`` instead, so a peer that does not take part (MAVSDK, a
  ground station) never stalls it, and a lockstep peer that answers again re-engages.

Stopping: ``stop`` (an Event the CLI sets on SIGINT/SIGTERM), or ``duration_s`` of
simulated time; both end every task cleanly and close the sockets.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from pydantic import Field

from companion.config import StrictModel
from companion.io import LinkClosedError
from companion.io.udp import UdpLink
from companion.link.endpoints import Endpoint
from companion.scenario.models import Scenario
from sim_bridge.io.mqtt import MqttPublisher, MqttPublisherConfig
from sim_bridge.session import SessionConfig, SitlSession

__all__ = ["ServerConfig", "ServerStats", "serve"]

logger = logging.getLogger(__name__)


class ServerConfig(StrictModel):
    endpoints: list[str] = Field(
        default_factory=lambda: ["udpout:127.0.0.1:14540", "udpout:127.0.0.1:14550"],
        min_length=1,
        description="pymavlink spelling; the first is the offboard/companion (lockstep) link",
    )
    speed: float = Field(1.0, gt=0, le=10_000, description="simulated s per wall s")
    lockstep: bool = False
    lockstep_timeout_s: float = Field(
        2.0, gt=0, description="wall time without an answer before pacing resumes, s"
    )
    lockstep_start_timeout_s: float = Field(
        10.0, gt=0, description="wall time the peer has to answer the first position, s"
    )
    frame_s: float = Field(0.02, gt=0, le=1.0, description="simulated time per frame, s")
    duration_s: float | None = Field(None, gt=0, description="stop after this, s (sim)")
    mqtt: MqttPublisherConfig | None = Field(
        None, description="publish the obstacles on this broker (None: MAVLink only)"
    )
    session: SessionConfig = SessionConfig()

    def parsed_endpoints(self) -> list[Endpoint]:
        return [Endpoint.parse(e) for e in self.endpoints]


@dataclass(slots=True)
class ServerStats:
    frames: int = 0
    lockstep_frames: int = 0
    lockstep_timeouts: int = 0
    wall_s: float = 0.0
    sim_s: float = 0.0
    session: dict[str, Any] = field(default_factory=dict)  # per-link counters at the end
    mqtt: dict[str, Any] = field(default_factory=dict)  # publisher counters at the end


async def serve(
    scenario: Scenario,
    config: ServerConfig,
    *,
    stop: asyncio.Event | None = None,
    on_ready: Callable[[list[tuple[str, int]]], None] | None = None,
    session: SitlSession | None = None,
) -> ServerStats:
    """Run sim-bridge until ``stop`` is set or ``duration_s`` of simulated time has passed.

    ``on_ready`` receives the local (host, port) of every link once they are open.
    """
    endpoints = config.parsed_endpoints()
    session_cfg = config.session
    if config.mqtt is None and session_cfg.broadcast.mqtt.enabled:
        # no broker: do not build the JSON payloads nobody will publish
        cast = session_cfg.broadcast
        session_cfg = session_cfg.model_copy(
            update={
                "broadcast": cast.model_copy(
                    update={"mqtt": cast.mqtt.model_copy(update={"enabled": False})}
                )
            }
        )
    sess = session or SitlSession(
        scenario,
        session_cfg,
        n_links=len(endpoints),
        lockstep_link=0,
        signing_clock=time.time,  # signing timestamps are compared with the peers' clocks
    )
    stop = stop or asyncio.Event()
    stats = ServerStats()
    links = [
        UdpLink(endpoint=ep, codec=sess.codec(i), name=f"link{i}", queue_size=5000)
        for i, ep in enumerate(endpoints)
    ]
    publisher = MqttPublisher(config=config.mqtt) if config.mqtt is not None else None
    async with contextlib.AsyncExitStack() as stack:
        for link in links:
            await stack.enter_async_context(link)
        if on_ready is not None:
            on_ready([lk.local_address for lk in links])

        def take_in() -> None:
            """Everything the links have queued goes into the simulation, in arrival order."""
            for i, link in enumerate(links):
                for msg in link.drain():
                    sess.receive_message(i, msg)

        async def wait_answer(timeout_s: float) -> bool:
            """Wait (wall time) until the last position sent on the lockstep link is answered."""
            loop = asyncio.get_running_loop()
            deadline = loop.time() + timeout_s
            while True:
                take_in()
                if sess.lockstep_answered:
                    return True
                remaining = deadline - loop.time()
                if remaining <= 0:
                    return False
                try:
                    async with asyncio.timeout(remaining):  # cheaper than wait_for
                        msg = await links[0].receive()
                except TimeoutError:
                    return False
                sess.receive_message(0, msg)

        def flush() -> None:
            per_link: dict[int, list[Any]] = {}
            for i, msg in sess.outgoing_messages():
                per_link.setdefault(i, []).append(msg)
            for i, msgs in per_link.items():
                links[i].send_batch_nowait(msgs)
            for payload in sess.take_payloads():
                if publisher is not None:
                    publisher.offer(payload)  # never waits: a latest-value slot

        async def pace() -> None:
            loop = asyncio.get_running_loop()
            wall0 = loop.time()
            sim0 = sess.t_s
            t0 = time.perf_counter()
            if config.lockstep:
                sess.engage_lockstep()
            flush()
            first = True
            try:
                while not stop.is_set():
                    if config.duration_s is not None and sess.t_s >= config.duration_s - 1e-9:
                        break
                    # lockstep needs a position to answer: an autopilot that streams nothing
                    # until asked (ArduPilot) is paced by the clock until it does
                    if config.lockstep and sess.lockstep_engaged and sess.lockstep_has_position:
                        limit = (
                            config.lockstep_start_timeout_s if first else config.lockstep_timeout_s
                        )
                        first = False
                        if not await wait_answer(limit):
                            stats.lockstep_timeouts += 1
                            sess.disengage_lockstep()
                            wall0, sim0 = loop.time(), sess.t_s
                        else:
                            stats.lockstep_frames += 1
                            wall0, sim0 = loop.time(), sess.t_s
                    else:
                        due = wall0 + (sess.t_s + config.frame_s - sim0) / config.speed
                        delay = due - loop.time()
                        if delay > 0:
                            with contextlib.suppress(TimeoutError):
                                await asyncio.wait_for(stop.wait(), delay)
                            if stop.is_set():
                                break
                    take_in()
                    sess.advance(sess.t_s + config.frame_s)
                    stats.frames += 1
                    flush()
            except LinkClosedError:
                pass  # stopping: the links were closed under a wait
            finally:
                stats.wall_s = time.perf_counter() - t0
                stats.sim_s = sess.t_s
                stats.session = sess.stats()
                stop.set()

        async def watch_stop() -> None:
            await stop.wait()
            for link in links:
                await link.aclose()
            if publisher_task is not None:
                publisher_task.cancel()

        async with asyncio.TaskGroup() as tg:
            tg.create_task(pace(), name="sim-bridge pace")
            publisher_task = (
                tg.create_task(publisher.run(), name="sim-bridge mqtt")
                if publisher is not None
                else None
            )
            tg.create_task(watch_stop(), name="sim-bridge stop")
    if publisher is not None:
        pub = dataclasses.asdict(publisher.stats)
        stats.mqtt = {k: v for k, v in pub.items() if isinstance(v, int | bool)}
    return stats
