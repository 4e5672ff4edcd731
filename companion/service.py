"""The companion daemon: a thin asyncio shell, one ``asyncio.TaskGroup`` around the sans-IO
core (:class:`~companion.core.CompanionCore`: intake, engagement, obstacle store,
failsafe control loop, diagnostics and record frames). This file has the sockets, the
clocks, the tlog file, the MQTT task and the signals; the decisions are the core's.

Theory of operation
-------------------
Intake and the control step: the link hands each received datagram's messages to
:meth:`CompanionService._on_messages` as it reads them (``MessageLink.on_messages``), which
gives them to the core (:meth:`~companion.core.CompanionCore.take`) and, if they brought a
LOCAL_POSITION_NED, runs the control step at once: the core plans and ticks the engagement
machine, this sends what it returns (heartbeat, telemetry requests, mode and arming
commands, the setpoint, FPID_KA), then writes the core's tlog-only records (off the hot
path). Nothing else runs between a position's arrival and its setpoint (no task switch, no
MQTT payload), and the tlog's order of frames in and out is the order of intake and
decisions, which the replay relies on.

Tasks (named): ``control`` is the watchdog: it steps whenever ``1 / min_rate_hz`` has
passed without a step (a stale position then brakes and holds) and brakes when stopping;
``rx`` watches the link; ``mqtt`` feeds the obstacle store when a broker is configured;
``stop`` ends everything on SIGINT/SIGTERM. A link that closes by itself (a USB UART
unplugged) is reopened by ``rx`` with back-off (0.5 s doubling to 5 s) while ``control``
keeps deciding (nothing is sent meanwhile): the daemon does not crash, and the engagement
machine, seeing the autopilot's HEARTBEAT stop, holds. An exception in the intake (a bug:
the planner's own errors are failsafes) stops the daemon and is raised by :meth:`run`.

Pacing follows the vehicle: each setpoint is stamped with the ``time_boot_ms`` of the
position it was planned from, and the planner steps in the vehicle's time, so the daemon
follows a SITL faster than real time, and sim-bridge's lockstep (it waits for that stamp).
The planner's state of mind goes out as FPID_KA on the link and FPID_KB..FPID_EM into the
tlog only (the core's notes). The tlog keeps all six.

Recording: every frame in and out (the transport's raw hook) goes to the tlog with the
wall-clock time, MAVProxy's link bits 0 (received) / 3 (sent); flushed at least every
``flush_interval_s`` so a kill loses at most that. The obstacle set each plan used goes
into the tlog only (never on the link), from component 155 (MAV_COMP_ID_LOG), when it
changes, at most ``record.obstacles_hz`` (companion.obstacles.record). Every MQTT payload
goes there too, exactly (companion.obstacles.feed_record: TUNNEL frames, tlog only, from
component 155), so that ``companion replay`` re-applies it: a one-frame marker at the
moment the subscriber applies it (the daemon's clock value it is applied with and how many
received messages the ``rx`` task had taken in, so the replay puts it in the same order),
and the payload itself, compressed, after the next setpoint went out (like the obstacle
record: off the hot path), or at exit. The record-only frames share one sequence (a
FrameEncoder: pymavlink's bytes, cheaper), so readers see no gaps.

Failsafes (companion.control) are logged by the core when they start and when they end,
not every tick.

Stopping: SIGTERM/SIGINT -> brake (zero velocity, sent while we were streaming), stop
streaming, log every counter (:meth:`CompanionService.counters`: frames dropped on the link
by reason, bad MQTT payloads by kind, decisions by reason, per obstacle source) as one JSON
object on a ``counters:`` line, flush and close the tlog, exit 0.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import json
import logging
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from companion.core import CompanionCore, CoreStats
from companion.io import Direction, LinkClosedError, MessageLink, TransportError, open_link
from companion.io.keys import read_signing_key
from companion.io.mqtt import MqttObstacleSubscriber, MqttSubscriberConfig
from companion.io.systemd import Notifier
from companion.io.tlog import LINK_RECEIVED, LINK_SENT, TlogWriter
from companion.link.codec import MavlinkCodec, signing_timestamp_from_unix
from companion.mission.models import load_mission
from companion.records import FEED_SOURCE_MQTT, MSG_LOCAL_POSITION_NED
from companion.settings import CompanionConfig

__all__ = ["CompanionService", "ServiceStats"]

logger = logging.getLogger("companion")


def _is_position(msg: Any) -> bool:
    return bool(msg.get_msgId() == MSG_LOCAL_POSITION_NED)


#: reopening a link that closed by itself: first wait, longest wait (doubling), s
REOPEN_BACKOFF_S = (0.5, 5.0)


@dataclass(slots=True)
class ServiceStats(CoreStats):
    """The core's counters (it counts into this very object) and the shell's own."""

    watchdog_wakeups: int = 0
    link_losses: int = 0  # the link closed by itself (device gone) and was reopened


class CompanionService:
    def __init__(
        self,
        config: CompanionConfig,
        *,
        clock: Callable[[], float] = time.monotonic,
        wall_clock: Callable[[], float] = time.time,
        notifier: Notifier | None = None,
    ) -> None:
        self.config = config
        self.mission = load_mission(config.mission.scenario)
        self.core = CompanionCore(config, self.mission)
        # the core's pieces, by their names (tests and tools read them)
        self.planner = self.core.planner
        self.control = self.core.control
        self.engage = self.core.engage
        self.store = self.core.store
        self.vclock = self.core.vclock
        lk = config.link
        key = read_signing_key(lk.signing_key_file) if lk.signing_key_file else None
        self.codec = MavlinkCodec(
            system_id=lk.system_id,
            component_id=lk.component_id,
            signing_key=key,
            timestamp_source=(
                (lambda: signing_timestamp_from_unix(wall_clock())) if key is not None else None
            ),
        )
        self._clock = clock
        self._wall = wall_clock
        self.notifier = notifier or Notifier()
        self.stats = ServiceStats()
        self.core.stats = self.stats
        self.tlog: TlogWriter | None = None
        self._wake = asyncio.Event()
        self._mqtt_task: asyncio.Task[None] | None = None
        self.mqtt: MqttObstacleSubscriber | None = None
        self._link: MessageLink | None = None  # while running
        self._stop: asyncio.Event | None = None
        self._fatal: Exception | None = None  # what stopped the daemon from a callback
        self._last_step_s = 0.0  # event-loop time of the last control step
        self._next_notify_s = 0.0  # the daemon's clock of the next systemd WATCHDOG

    # ------------------------------------------------------------------ edges
    def _record(self, direction: Direction, frame: bytes) -> None:
        if self.tlog is None:
            return
        link = LINK_RECEIVED if direction is Direction.IN else LINK_SENT
        self.tlog.write_valid(int(self._wall() * 1e6), frame, link=link)

    async def run(self, stop: asyncio.Event) -> ServiceStats:
        cfg = self.config
        if cfg.record.tlog is not None:
            self.tlog = TlogWriter(
                path=cfg.record.tlog,
                append=True,
                flush_interval_us=round(cfg.record.flush_interval_s * 1e6),
            ).open()
            self.core.recording = True
            self._write_records([self.core.mission_record()])
        link = open_link(
            cfg.link.parsed_endpoint(), self.codec, raw_hook=self._record, queue_size=2000
        )
        link.on_messages = self._on_messages
        # a datagram's messages after its (last) position are taken in after the plan: the
        # setpoint does not wait for the obstacle messages that follow the position (about a
        # tenth of the datagrams; they are in the next plan, 20 ms later)
        link.split_after = _is_position
        self._link, self._stop, self._fatal = link, stop, None
        try:
            async with link:
                self.notifier.ready(f"link {cfg.link.endpoint}")
                async with asyncio.TaskGroup() as tg:
                    tg.create_task(self._rx(link, stop), name="companion rx")
                    tg.create_task(self._control(link, stop), name="companion control")
                    tg.create_task(self._stopper(stop), name="companion stop")
                    mqtt_task = None
                    if cfg.mqtt.enabled:
                        mqtt_task = tg.create_task(
                            self._mqtt_subscriber().run(self.store, self._clock),
                            name="companion mqtt",
                        )
                    self._mqtt_task = mqtt_task
        finally:
            self.notifier.stopping()
            logger.info("counters: %s", json.dumps(self.counters(link), separators=(",", ":")))
            if self.tlog is not None:
                self._write_records(self.core.feed_frames())
                self.tlog.close()
            self._link = None
        if self._fatal is not None:
            raise self._fatal
        return self.stats

    def counters(self, link: MessageLink | None = None) -> dict[str, Any]:
        """Every counter of the daemon (logged at exit): what came in and what was dropped
        on the link (by reason), the MQTT feed's (bad payloads by kind), the control loop's
        decisions by reason, and each obstacle source's."""
        s = self.stats
        out: dict[str, Any] = {
            "service": {
                "messages_in": s.messages_in,
                "plans": s.plans,
                "setpoints_sent": s.setpoints_sent,
                "brakes": s.brakes,
                "link_losses": s.link_losses,
            },
            "mavlink_rx": self.codec.stats.as_dict(),
        }
        if link is not None:
            out["link"] = dataclasses.asdict(link.stats)
        core = self.core.counters()
        out["control"] = core["control"]
        if self.mqtt is not None:
            m = self.mqtt.stats
            out["mqtt"] = {
                "messages": m.messages,
                "valid": m.valid,
                "bad": {k.value: v for k, v in m.bad.items()},
                "rejected": m.rejected,
                "static_shadowed": m.static_shadowed,
                "seq_gaps": m.seq_gaps,
                "connects": m.connects,
                "reconnects": m.reconnects,
                "connect_failures": m.connect_failures,
                "disconnects": m.disconnects,
            }
        out["obstacles"] = core["obstacles"]
        return out

    async def _stopper(self, stop: asyncio.Event) -> None:
        await stop.wait()
        self._wake.set()
        await asyncio.sleep(0)
        if self._mqtt_task is not None:
            self._mqtt_task.cancel()

    def _mqtt_subscriber(self) -> MqttObstacleSubscriber:
        m = self.config.mqtt
        self.mqtt = MqttObstacleSubscriber(
            config=MqttSubscriberConfig(
                url=m.url,
                topic=m.topic,
                qos=m.qos,
                username=m.username,
                password=m.password,
                ca_file=m.ca_file,
                client_id=m.client_id,
                default_ttl_s=self.config.obstacles.default_ttl_s,
                source=FEED_SOURCE_MQTT,
            ),
            on_payload=self._feed_mark,
        )
        return self.mqtt

    async def _rx(self, link: Any, stop: asyncio.Event) -> None:
        """Watches the link: received messages are taken in as they arrive
        (:meth:`_on_messages`, the link's ``on_messages``); this task reopens the link when
        it closes by itself, and takes in anything left queued (none, normally)."""
        while not stop.is_set():
            batch = link.drain()
            if not batch:
                try:
                    async with asyncio.timeout(0.2):
                        batch = [await link.receive()]
                except TimeoutError:
                    continue
                except LinkClosedError as exc:
                    if stop.is_set():
                        return
                    await self._reopen(link, stop, exc)
                    continue
                batch.extend(link.drain())
            self._on_messages(batch)

    def _on_messages(self, batch: list[Any]) -> None:
        """One received batch (a datagram's messages up to its last position, or the rest of
        them: ``link.split_after``), in the link's read callback: taken in, then, if it
        brought a position, planned from at once (the setpoint goes out before anything else
        is read, the rest of the datagram included). No exception escapes into the transport, where
        asyncio would only log it: one stops the daemon and :meth:`run` raises it."""
        try:
            position = self._take(batch)
            link, stop = self._link, self._stop
            if position and link is not None and stop is not None and not stop.is_set():
                self._control_step(link)
        except Exception as exc:
            logger.exception("taking in received messages failed: stopping")
            if self._fatal is None:
                self._fatal = exc
            if self._stop is not None:
                self._stop.set()

    def _take(self, batch: list[Any]) -> bool:
        """Received messages into the core; True if a LOCAL_POSITION_NED was among them."""
        return self.core.take(batch, self._clock())

    async def _reopen(self, link: MessageLink, stop: asyncio.Event, exc: LinkClosedError) -> None:
        """The link closed by itself (a USB UART unplugged, a pty gone): open it again, with
        back-off, until it opens or the daemon stops. Meanwhile nothing can be sent (the
        autopilot's offboard-loss failsafe takes over) and the engagement machine sees the
        autopilot's HEARTBEAT go silent, so it holds; the daemon itself keeps running."""
        self.stats.link_losses += 1
        logger.error("link %s lost (%r): reopening it", link.name, exc.cause or exc)
        delay = REOPEN_BACKOFF_S[0]
        failures = 0
        while not stop.is_set():
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(stop.wait(), delay)
            if stop.is_set():
                return
            try:
                await link.__aenter__()
            except TransportError as err:
                failures += 1
                if failures == 1 or failures % 10 == 0:
                    logger.warning(
                        "link %s: cannot reopen yet (%d tries): %s", link.name, failures, err
                    )
                delay = min(delay * 2.0, REOPEN_BACKOFF_S[1])
                continue
            logger.info("link %s reopened after %d failed tries", link.name, failures)
            return

    async def _control(self, link: Any, stop: asyncio.Event) -> None:
        """The watchdog: a step whenever ``1 / min_rate_hz`` has passed since the last one
        (positions drive the steps, :meth:`_on_messages`; without them a stale position
        brakes and holds), and the brake when stopping."""
        period = 1.0 / self.config.failsafe.min_rate_hz
        loop = asyncio.get_running_loop()
        self._last_step_s = loop.time()
        while not stop.is_set():
            delay = self._last_step_s + period - loop.time()
            if delay > 0.0:
                with contextlib.suppress(TimeoutError):
                    async with asyncio.timeout(delay):
                        await self._wake.wait()  # set when stopping
                continue
            self.stats.watchdog_wakeups += 1
            self._control_step(link)
        # stopping: brake, so the vehicle holds instead of flying the last setpoint
        if link.is_open:
            brakes = self.core.stop_brake(self._clock())
            if brakes:
                link.send_batch_nowait(brakes)

    def _control_step(self, link: Any) -> None:
        """The core's step: send what it returns, then write its records (off the hot
        path), flush the tlog when due and feed the systemd watchdog."""
        self._last_step_s = asyncio.get_running_loop().time()
        now = self._clock()
        out = self.core.step(now)
        sent = link.is_open  # not while a lost link is being reopened
        if sent:
            link.send_batch_nowait(out)
        records = self.core.records(sent=sent)
        if self.tlog is not None:
            self._write_records(records)
            self.tlog.maybe_flush(int(self._wall() * 1e6))
        interval = self.notifier.watchdog_interval_s
        if interval is not None and now >= self._next_notify_s:
            self.notifier.watchdog()
            self._next_notify_s = now + interval

    def _write_records(self, frames: list[bytes]) -> None:
        """The core's tlog-only frames, into the tlog (stamped now, as sent)."""
        if self.tlog is None or not frames:
            return
        stamp = int(self._wall() * 1e6)
        write = self.tlog.write_valid
        for f in frames:
            write(stamp, f, link=LINK_SENT)

    def _feed_mark(self, raw: bytes, now_s: float) -> None:
        """The MQTT subscriber is applying ``raw`` at ``now_s``: its marker into the tlog
        now (a few microseconds); its data after the next setpoint (the core's records)."""
        if self.tlog is not None:
            self._write_records(self.core.feed_mark(raw, now_s))
