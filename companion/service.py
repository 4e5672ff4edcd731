"""The companion daemon: one ``asyncio.TaskGroup`` wiring link, engagement, planner,
obstacles and recorder (the edges are thin; the logic is in the pure modules).

Theory of operation
-------------------
Intake and the control step: the link hands each received datagram's messages to
:meth:`CompanionService._on_messages` as it reads them (``MessageLink.on_messages``), which
takes them into the engagement machine (which keeps the vehicle state with the age of every
part; its state logic steps once per datagram) and the obstacle parser, and, if they
brought a LOCAL_POSITION_NED, runs the control step at once: plan, tick the engagement
machine, send what it queued (heartbeat, telemetry requests, mode and arming commands,
the setpoint, the diagnostics), then the records that are off the hot path. Nothing else
runs between a position's arrival and its setpoint (no task switch, no MQTT payload), and
the tlog's order of frames in and out is the order of intake and decisions, which the
replay relies on.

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
The planner's state of mind (k_a, k_b, zeta, e, de, e_m) is written after every plan as
NAMED_VALUE_FLOAT stamped the same way: FPID_KA on the link (a ground station can plot it,
and in lockstep it is the answer even while the companion is not commanding), the other
five into the tlog only, from the recorder's component 155, right after the send (all six
at 50 Hz would take about a tenth of a 921,600-baud UART). The tlog keeps all six.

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

Failsafes (companion.control) are logged when they start and when they end, not every
tick: stale position (warning, braking), planning failure (error, with the traceback,
braking), obstacle feed lost while movers are expected (warning, speed capped).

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
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from companion.control import ControlLoop, Decision, Reason
from companion.geo import ned_to_global
from companion.io import Direction, LinkClosedError, MessageLink, TransportError, open_link
from companion.io.keys import read_signing_key
from companion.io.mqtt import MqttObstacleSubscriber, MqttSubscriberConfig
from companion.io.systemd import Notifier
from companion.io.tlog import LINK_RECEIVED, LINK_SENT, TlogWriter
from companion.link.clock import VehicleClock
from companion.link.codec import MavlinkCodec, build_message, signing_timestamp_from_unix
from companion.link.engage import Engagement
from companion.link.framing import FrameEncoder
from companion.link.vehicle import Part
from companion.obstacles.feed_record import TUNNEL_PROTOTYPE, FeedRecorder
from companion.obstacles.mavlink import MavlinkObstacleConfig, MavlinkObstacleParser, VehiclePose
from companion.obstacles.record import MISSION_PREFIX, RECORDER_COMPONENT_ID, ObstacleRecorder
from companion.obstacles.store import ObstacleStore
from companion.planner.types import ObstacleSet
from companion.scenario.models import load_scenario
from companion.settings import CompanionConfig
from companion.sim.runner import build_planner

__all__ = ["CompanionService", "ServiceStats"]

logger = logging.getLogger("companion")

MSG_LOCAL_POSITION_NED = 32
OBSTACLE_MESSAGES = frozenset({11037, 330, 246})  # OBSTACLE_DISTANCE_3D, _DISTANCE, ADSB
FEED_SOURCE_MQTT = "mqtt"
FEED_SOURCE_MAVLINK = "mavlink"
_BRAKE_REASONS = frozenset({Reason.STALE_POSITION, Reason.PLANNER_ERROR})


def _is_position(msg: Any) -> bool:
    return bool(msg.get_msgId() == MSG_LOCAL_POSITION_NED)


#: reopening a link that closed by itself: first wait, longest wait (doubling), s
REOPEN_BACKOFF_S = (0.5, 5.0)
#: recorded MQTT payloads waiting for their data to be written: beyond this many (a starved
#: control task), written at once
_MAX_PENDING_FEEDS = 64
#: NAMED_VALUE_FLOAT names of the planner's state of mind, in this order: k_a, k_b, zeta,
#: the normalised error and its rate, and the error scale e_m
_DIAGNOSTIC_NAMES = ("FPID_KA", "FPID_KB", "FPID_ZETA", "FPID_E", "FPID_DE", "FPID_EM")


@dataclass(slots=True)
class ServiceStats:
    messages_in: int = 0
    plans: int = 0
    setpoints_sent: int = 0
    brakes: int = 0
    watchdog_wakeups: int = 0
    link_losses: int = 0  # the link closed by itself (device gone) and was reopened
    engage_events: list[str] = field(default_factory=list)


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
        self.scenario = load_scenario(config.mission.scenario)
        self.planner = build_planner(self.scenario)
        self.control = ControlLoop(self.planner, config.failsafe)
        lk = config.link
        self.engage = Engagement(
            config.engage,
            companion_system_id=lk.system_id,
            companion_component_id=lk.component_id,
        )
        start_alt = -self.planner.path.sample(0.0)[0][2]
        if 0 < start_alt <= 120:
            self.engage.set_takeoff_altitude(start_alt)
        ob = config.obstacles
        self.store = ObstacleStore(default_ttl_s=ob.default_ttl_s, max_obstacles=ob.max_obstacles)
        self.store.set_static(o for o in self.scenario.obstacles if o.motion is None)
        self.store.expect_moving(any(o.motion is not None for o in self.scenario.obstacles))
        self.obstacle_parser = MavlinkObstacleParser(
            config=MavlinkObstacleConfig(
                point_radius_m=ob.mavlink_point_radius_m,
                adsb_radius_by_emitter_m={"uav": ob.adsb_radius_m},
            )
        )
        key = read_signing_key(lk.signing_key_file) if lk.signing_key_file else None
        self.codec = MavlinkCodec(
            system_id=lk.system_id,
            component_id=lk.component_id,
            signing_key=key,
            timestamp_source=(
                (lambda: signing_timestamp_from_unix(wall_clock())) if key is not None else None
            ),
        )
        # frames that go only into the tlog (the obstacles used, the MQTT feeds): their own
        # component and sequence, so the autopilot's view of our sequence numbers has no gaps
        self._record_enc = FrameEncoder(system_id=lk.system_id, component_id=RECORDER_COMPONENT_ID)
        self.feed_recorder = FeedRecorder()
        self._feeds_to_record: list[tuple[int, bytes]] = []
        self.obstacle_recorder = ObstacleRecorder(config.record.obstacles_hz)
        self._to_record: tuple[ObstacleSet, int] | None = None
        self._clock = clock
        self._wall = wall_clock
        # the engagement's timers and the vehicle state's ages: never slower than the
        # vehicle (a SITL faster than real time); obstacles keep the companion's clock
        self.vclock = VehicleClock()
        self.notifier = notifier or Notifier()
        self.stats = ServiceStats()
        self.tlog: TlogWriter | None = None
        self._wake = asyncio.Event()
        self._was_streaming = False
        self._feed_lost = False
        self._brake_reason: Reason | None = None  # the failsafe braking now, for the log
        self._extra: list[Any] = []  # diagnostics, sent after the engagement's messages
        self._diag_msgs: list[Any] = []
        self._diag_to_record: list[Any] = []  # FPID_KB..FPID_EM, for the tlog only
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
            self._record_text(f"{MISSION_PREFIX}{self.scenario.name}")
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
                self._record_feeds()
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
        c = self.control.stats
        out["control"] = {
            "by_reason": dict(c.by_reason),
            "planner_errors": c.planner_errors,
            "last_error": c.last_error,
        }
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
        out["obstacles"] = {
            src: {
                k: v
                for k, v in dataclasses.asdict(self.store.source_stats(src)).items()
                if k != "last_update_s"
            }
            for src in self.store.sources
        }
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
            on_payload=self._record_feed_mark,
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
        """Received messages into the engagement machine (the vehicle state) and the
        obstacle store; True if a LOCAL_POSITION_NED was among them."""
        now = self._clock()
        self.stats.messages_in += len(batch)
        vclock = self.vclock
        engage = self.engage
        vehicle = engage.vehicle
        position = False
        for msg in batch:
            mid = msg.get_msgId()
            if mid == MSG_LOCAL_POSITION_NED:
                if msg.get_srcSystem() == vehicle.system_id:
                    vclock.observe(msg.time_boot_ms, now)
                position = True
                engage.handle(msg, vclock.now(now), step=False)
            else:
                engage.handle(msg, vclock.now(now), step=False)
                if mid in OBSTACLE_MESSAGES:
                    self._obstacle_message(msg, now)
        if batch:  # the engagement's state logic once per batch (a datagram, or its part)
            engage.step(vclock.now(now))
        return position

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

    def _obstacle_message(self, msg: Any, now: float) -> None:
        """OBSTACLE_DISTANCE(_3D) and ADSB_VEHICLE into the store (bad ones are counted)."""
        v = self.engage.vehicle
        pose = None
        if v.local is not None:
            r, p, y = v.attitude_rad or (0.0, 0.0, 0.0)
            pose = VehiclePose.from_euler(v.local.position_ned_m, r, p, y)
        origin = None
        if v.home is not None:
            # the parser converts around a WGS-84 point: give it the local origin's, so the
            # obstacles land in the same LOCAL_NED frame as the vehicle
            hx, hy, hz = v.home.position_ned_m
            origin = ned_to_global(
                -hx,
                -hy,
                -hz,
                v.home.latitude_deg,
                v.home.longitude_deg,
                v.home.altitude_amsl_m,
            )
        update = self.obstacle_parser.parse(msg, pose=pose, home_wgs84=origin)
        if update is not None and update.obstacles.count:
            self.store.upsert(FEED_SOURCE_MAVLINK, update.obstacles, now, scan=update.scan)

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
        if self._was_streaming and self.engage.should_stream() and link.is_open:
            now = self.vclock.now(self._clock())
            d = self.control.decide(None, float("inf"), ObstacleSet.empty(), feed_lost=False)
            stamp = self.engage.vehicle.local.time_boot_ms if self.engage.vehicle.local else 0
            for _ in range(3):
                self.engage.setpoint(d.setpoint, stamp, now)
            link.send_batch_nowait(self.engage.drain())
            self.stats.brakes += 1

    def _control_step(self, link: Any) -> None:
        """Plan, send what the engagement queued (heartbeat, commands, the setpoint) and the
        diagnostics, then the records that are off the hot path."""
        self._last_step_s = asyncio.get_running_loop().time()
        now = self._clock()
        self._step(now)
        out = self.engage.drain()
        out.extend(self._extra)
        self._extra.clear()
        if link.is_open:  # not while a lost link is being reopened
            link.send_batch_nowait(out)
        if self._diag_to_record:
            if link.is_open:  # with the FPID_KA that went out, or not at all
                self._record_diagnostics()
            self._diag_to_record = []
        if self._to_record is not None:
            self._record_obstacles(*self._to_record)
            self._to_record = None
        if self._feeds_to_record:
            self._record_feeds()
        if self.tlog is not None:
            self.tlog.maybe_flush(int(self._wall() * 1e6))
        interval = self.notifier.watchdog_interval_s
        if interval is not None and now >= self._next_notify_s:
            self.notifier.watchdog()
            self._next_notify_s = now + interval

    def _step(self, now: float) -> None:
        eng = self.engage
        vnow = self.vclock.now(now)  # the engagement's and the vehicle state's clock
        eng.tick(vnow)
        for ev in eng.drain_events():
            text = str(ev)
            self.stats.engage_events.append(text)
            logger.info("engage: %s", text)
        v = eng.vehicle
        age = v.age_s(Part.LOCAL_POSITION, vnow)
        state = v.to_vehicle_state(vnow)
        self.store.expire(now)
        obstacles = self.store.snapshot(now)
        stale = self.config.failsafe.obstacle_feed_stale_s
        feed_lost = self.store.moving_expected and all(
            self.store.feed_lost(src, now, stale) for src in (FEED_SOURCE_MQTT, FEED_SOURCE_MAVLINK)
        )
        d = self.control.decide(state, age, obstacles, feed_lost=feed_lost)
        self.stats.plans += 1
        self._log_failsafes(d, age, feed_lost)
        if self.tlog is not None and state is not None:
            # written after the setpoint went out (_control): it is not on the hot path
            self._to_record = (obstacles, d.time_boot_ms)
        # every tick: the planner's setpoint while streaming, PX4's keep-alive brake while
        # HELD (so the pilot can hand the vehicle back by switching to OFFBOARD), else none
        if eng.setpoint(d.setpoint, d.time_boot_ms, vnow) is not None:
            self.stats.setpoints_sent += 1
            self._was_streaming = self._was_streaming or eng.should_stream()
        if state is not None:
            self._diagnostics(d)

    def _log_failsafes(self, d: Decision, position_age_s: float, feed_lost: bool) -> None:
        """Log each failsafe once when it starts and once when it ends (not every tick)."""
        if feed_lost != self._feed_lost:
            self._feed_lost = feed_lost
            if feed_lost:
                logger.warning(
                    "obstacle feed lost while movers are expected: speed capped at %.1f m/s",
                    self.config.failsafe.feed_lost_speed_cap_mps,
                )
            else:
                logger.info("obstacle feed back: speed cap lifted")
        if d.reason in (Reason.REPEAT, Reason.NO_POSITION):
            return  # a watchdog repeat, or no position yet (start-up): nothing changed
        brake = d.reason if d.reason in _BRAKE_REASONS else None
        if brake is self._brake_reason:
            return
        old, self._brake_reason = self._brake_reason, brake
        if brake is Reason.STALE_POSITION:
            logger.warning(
                "position telemetry stale (%.2f s old, limit %.2f s): braking and holding",
                position_age_s,
                self.config.failsafe.position_stale_s,
            )
        elif brake is Reason.PLANNER_ERROR:
            exc = self.control.last_exception
            logger.error(
                "planning failed: %s; braking and holding",
                self.control.stats.last_error,
                exc_info=(type(exc), exc, exc.__traceback__) if exc is not None else None,
            )
        elif old is not None:
            logger.info(
                "%s cleared: planning again (%d planner errors so far)",
                old.value,
                self.control.stats.planner_errors,
            )

    def _record_text(self, text: str) -> None:
        """A STATUSTEXT (severity INFO) into the tlog only, from the recorder's component."""
        if self.tlog is not None:
            msg = build_message("STATUSTEXT", severity=6, text=text[:50])
            self.tlog.write_valid(
                int(self._wall() * 1e6), self._record_enc.encode(msg), link=LINK_SENT
            )

    def _record_diagnostics(self) -> None:
        """FPID_KB .. FPID_EM of the last plan, into the tlog only (after the setpoint and
        FPID_KA went out), from the recorder's component."""
        msgs, self._diag_to_record = self._diag_to_record, []
        if self.tlog is None:
            return
        stamp = int(self._wall() * 1e6)
        write, encode = self.tlog.write_valid, self._record_enc.encode
        for m in msgs:
            write(stamp, encode(m), link=LINK_SENT)

    def _record_obstacles(self, obstacles: ObstacleSet, time_boot_ms: int) -> None:
        """The obstacle set this plan used, into the tlog only (companion.obstacles.record)."""
        if self.tlog is None:
            return
        frames = self.obstacle_recorder.maybe_record_frames(
            obstacles, time_boot_ms, self._record_enc
        )
        if not frames:
            return
        stamp = int(self._wall() * 1e6)
        write = self.tlog.write_valid
        for f in frames:
            write(stamp, f, link=LINK_SENT)

    def _record_feed_mark(self, raw: bytes, now_s: float) -> None:
        """The MQTT subscriber is applying ``raw`` at ``now_s``: its marker, into the tlog
        only, now (a few microseconds); its data after the next setpoint (_record_feeds)."""
        if self.tlog is None:
            return
        n, mark, keep = self.feed_recorder.mark(len(raw), now_s, self.stats.messages_in)
        frame = self._record_enc.frame(TUNNEL_PROTOTYPE, mark)
        self.tlog.write_valid(int(self._wall() * 1e6), frame, link=LINK_SENT)
        if keep:
            self._feeds_to_record.append((n, raw))
            if len(self._feeds_to_record) > _MAX_PENDING_FEEDS:
                self._record_feeds()

    def _record_feeds(self) -> None:
        """The data of the MQTT payloads marked since the last call, into the tlog only."""
        pending, self._feeds_to_record = self._feeds_to_record, []
        if self.tlog is None or not pending:
            return
        stamp = int(self._wall() * 1e6)
        write, frame, rec = self.tlog.write_valid, self._record_enc.frame, self.feed_recorder
        for n, raw in pending:
            for payload in rec.data(n, raw):
                write(stamp, frame(TUNNEL_PROTOTYPE, payload), link=LINK_SENT)

    def _diagnostics(self, d: Decision) -> None:
        g = self.planner.diagnostics
        msgs = self._diag_msgs
        if not msgs:
            # built once and updated in place: they are packed before the next tick
            msgs.extend(
                build_message("NAMED_VALUE_FLOAT", time_boot_ms=0, name=name, value=0.0)
                for name in _DIAGNOSTIC_NAMES
            )
        for m, value in zip(msgs, (g.k_a, g.k_b, g.zeta, g.e_norm, g.de_norm, g.e_m), strict=True):
            v = float(value)
            m.time_boot_ms = d.time_boot_ms
            m.value = v if math.isfinite(v) else 0.0  # NaN before the first plan
        # FPID_KA goes on the link (a ground station sees the gain; in lockstep it is the
        # answer while the companion is not commanding); the other five go into the tlog
        # only, after the send: six NAMED_VALUE_FLOAT at 50 Hz would take about a tenth of
        # a 921,600-baud UART, and the autopilot would parse them for nothing
        self._extra.append(msgs[0])
        self._diag_to_record = msgs[1:]
