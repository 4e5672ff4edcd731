"""The daemon's per-tick logic, sans-IO: one object that the asyncio service drives from
its sockets, the replay from a tlog, and the tests directly.

Theory of operation
-------------------
:class:`CompanionCore` holds everything the daemon decides with: the engagement machine
(which keeps the vehicle state, with the age of every part), the vehicle clock, the
obstacle store with the mission's static obstacles, the MAVLink obstacle parser, the
planner inside the failsafe control loop, and the recorders of what goes into the tlog
only. It never reads a clock, opens a socket or writes a file: every call takes ``now``
(the daemon's monotonic clock, seconds) and returns what is to be sent (pymavlink
messages) or recorded (MAVLink frames of the recorder's component, bytes).

The service calls, per received batch (a datagram's messages up to its last position, or
the rest of them), :meth:`take`; when it brought a position, at once :meth:`step`, sends
what it returns, then writes :meth:`records` into the tlog (off the hot path: after the
send). Its watchdog calls :meth:`step` when ``1 / min_rate_hz`` passed without one (a
stale position then brakes and holds), and :meth:`stop_brake` when stopping. The MQTT
subscriber applies payloads to :attr:`store` directly and announces each with
:meth:`feed_mark`, whose marker frame is recorded at once.

:meth:`decide` (the failsafe decision on the store's snapshot) and :meth:`take_obstacle`
(one obstacle message into the store, placed with the vehicle's pose and home) are the
two pieces the replay drives too, with its own choice of when: a rule written once.

Clocks: the engagement's timers and the vehicle state's ages run on :attr:`vclock` (never
slower than the vehicle's ``time_boot_ms``: a SITL faster than real time is followed);
obstacles (TTLs, feed loss) on the daemon's clock, ``now`` itself.

Failsafes are logged when they start and when they end, not every tick: stale position
(warning, braking), planning failure (error, with the traceback, braking), obstacle feed
lost while movers are expected (warning, speed capped).

The planner's state of mind (k_a, k_b, zeta, e, de, e_m) is sent after every plan as
NAMED_VALUE_FLOAT stamped with the plan's ``time_boot_ms``: FPID_KA on the link (a ground
station can plot it, and in lockstep it is the answer even while the companion is not
commanding), the other five into the tlog only, from the recorder's component, after the
send (all six at 50 Hz would take about a tenth of a 921,600-baud UART).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field
from typing import Any

from companion.control import ControlLoop, Decision, Reason
from companion.geo import ned_to_global
from companion.link.clock import VehicleClock
from companion.link.codec import MavMessage, build_message
from companion.link.engage import Engagement
from companion.link.framing import FrameEncoder
from companion.link.vehicle import Part
from companion.mission.models import Mission
from companion.obstacles.feed_record import TUNNEL_PROTOTYPE, FeedRecorder
from companion.obstacles.mavlink import (
    MavlinkObstacleConfig,
    MavlinkObstacleParser,
    ObstacleUpdate,
    VehiclePose,
)
from companion.obstacles.record import RECORDER_COMPONENT_ID, ObstacleRecorder
from companion.obstacles.store import ObstacleStore
from companion.planner.build import build_planner
from companion.planner.planner import Planner
from companion.planner.types import ObstacleSet
from companion.records import (
    DIAGNOSTIC_NAMES,
    FEED_SOURCE_MAVLINK,
    FEED_SOURCE_MQTT,
    MISSION_PREFIX,
    MSG_LOCAL_POSITION_NED,
    OBSTACLE_MESSAGE_IDS,
)
from companion.settings import CompanionConfig, ObstaclesConfig

__all__ = ["CompanionCore", "CoreStats", "Gains", "new_obstacle_parser", "new_obstacle_store"]

logger = logging.getLogger("companion")

_BRAKE_REASONS = frozenset({Reason.STALE_POSITION, Reason.PLANNER_ERROR})
#: recorded MQTT payloads waiting for their data to be written: beyond this many (a starved
#: control task), their frames come with the next marker
_MAX_PENDING_FEEDS = 64
#: the diagnostics as sent: k_a, k_b, zeta, e, de, e_m (NaN before the first plan -> 0)
Gains = tuple[float, float, float, float, float, float]


@dataclass(slots=True)
class CoreStats:
    messages_in: int = 0
    plans: int = 0
    setpoints_sent: int = 0
    brakes: int = 0
    engage_events: list[str] = field(default_factory=list)


def new_obstacle_store(config: ObstaclesConfig, mission: Mission) -> ObstacleStore:
    """The daemon's obstacle store: the mission's static obstacles, its movers expected."""
    store = ObstacleStore(default_ttl_s=config.default_ttl_s, max_obstacles=config.max_obstacles)
    store.set_static(o for o in mission.obstacles if o.motion is None)
    store.expect_moving(any(o.motion is not None for o in mission.obstacles))
    return store


def new_obstacle_parser(config: ObstaclesConfig) -> MavlinkObstacleParser:
    """The daemon's parser of OBSTACLE_DISTANCE(_3D) and ADSB_VEHICLE."""
    return MavlinkObstacleParser(
        config=MavlinkObstacleConfig(
            point_radius_m=config.mavlink_point_radius_m,
            adsb_radius_by_emitter_m={"uav": config.adsb_radius_m},
        )
    )


class CompanionCore:
    """The daemon's tick (module docstring)."""

    def __init__(
        self, config: CompanionConfig, mission: Mission, *, planner: Planner | None = None
    ) -> None:
        self.config = config
        self.mission = mission
        self.planner = planner if planner is not None else build_planner(mission)
        self.control = ControlLoop(self.planner, config.failsafe)
        lk = config.link
        self.engage = Engagement(
            config.engage,
            companion_system_id=lk.system_id,
            companion_component_id=lk.component_id,
        )
        self.vehicle = self.engage.vehicle
        start_alt = -self.planner.path.sample(0.0)[0][2]
        if 0 < start_alt <= 120:
            self.engage.set_takeoff_altitude(start_alt)
        self.store = new_obstacle_store(config.obstacles, mission)
        self.obstacle_parser = new_obstacle_parser(config.obstacles)
        self.vclock = VehicleClock()
        self.stats = CoreStats()
        #: whether the tlog-only records are wanted (the daemon records to a tlog)
        self.recording = False
        # frames that go only into the tlog (the obstacles used, the MQTT feeds, the
        # diagnostics but FPID_KA): their own component and sequence, so the autopilot's
        # view of our sequence numbers has no gaps
        self._record_enc = FrameEncoder(system_id=lk.system_id, component_id=RECORDER_COMPONENT_ID)
        self.feed_recorder = FeedRecorder()
        self._feeds_to_record: list[tuple[int, bytes]] = []
        self.obstacle_recorder = ObstacleRecorder(config.record.obstacles_hz)
        self._to_record: tuple[ObstacleSet, int] | None = None
        self._was_streaming = False
        self._feed_lost = False  # as last logged
        #: whether the last decision had the feed-lost cap in force
        self.feed_lost = False
        self._brake_reason: Reason | None = None  # the failsafe braking now, for the log
        self._diag_msgs: list[Any] = []  # NAMED_VALUE_FLOAT, updated in place
        self._diag_to_record: list[MavMessage] = []  # FPID_KB..FPID_EM, for the tlog only

    # ------------------------------------------------------------------ intake
    def take(self, batch: list[MavMessage], now: float) -> bool:
        """Received messages into the engagement machine (the vehicle state) and the
        obstacle store; True if a LOCAL_POSITION_NED was among them (then :meth:`step`)."""
        self.stats.messages_in += len(batch)
        vclock = self.vclock
        engage = self.engage
        vehicle = self.vehicle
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
                if mid in OBSTACLE_MESSAGE_IDS:
                    self.take_obstacle(msg, now)
        if batch:  # the engagement's state logic once per batch (a datagram, or its part)
            engage.step(vclock.now(now))
        return position

    def take_obstacle(
        self,
        msg: MavMessage,
        now: float,
        *,
        fallback_position: tuple[float, float, float] | None = None,
        fallback_origin: tuple[float, float, float] | None = None,
    ) -> ObstacleUpdate | None:
        """OBSTACLE_DISTANCE(_3D) or ADSB_VEHICLE into the store (bad ones are counted by
        the parser), placed with the vehicle's pose and around its local origin. Where the
        vehicle state has neither, the fallbacks (the replay's, from GLOBAL_POSITION_INT)."""
        v = self.vehicle
        position = v.local.position_ned_m if v.local is not None else fallback_position
        pose = None
        if position is not None:
            r, p, y = v.attitude_rad or (0.0, 0.0, 0.0)
            pose = VehiclePose.from_euler(position, r, p, y)
        origin = fallback_origin
        if v.home is not None:
            # the parser converts around a WGS-84 point: give it the local origin's, so the
            # obstacles land in the same LOCAL_NED frame as the vehicle
            hx, hy, hz = v.home.position_ned_m
            origin = ned_to_global(
                -hx, -hy, -hz, v.home.latitude_deg, v.home.longitude_deg, v.home.altitude_amsl_m
            )
        update = self.obstacle_parser.parse(msg, pose=pose, home_wgs84=origin)
        if update is not None and update.obstacles.count:
            self.store.upsert(FEED_SOURCE_MAVLINK, update.obstacles, now, scan=update.scan)
        return update

    # ------------------------------------------------------------------ decisions
    def decide(self, state: Any, position_age_s: float, now: float) -> tuple[Decision, ObstacleSet]:
        """The failsafe decision on the store's obstacles at ``now`` (expired ones dropped;
        the feed-lost cap when every feed of movers is silent), and the obstacles used."""
        store = self.store
        store.expire(now)
        obstacles = store.snapshot(now)
        stale = self.config.failsafe.obstacle_feed_stale_s
        feed_lost = store.moving_expected and all(
            store.feed_lost(src, now, stale) for src in (FEED_SOURCE_MQTT, FEED_SOURCE_MAVLINK)
        )
        self.feed_lost = feed_lost
        return self.control.decide(state, position_age_s, obstacles, feed_lost=feed_lost), obstacles

    def gains(self) -> Gains:
        """The planner's state of mind after its last plan, as sent (NaN -> 0)."""
        g = self.planner.diagnostics
        a, b, c, e, de, em = (
            v if math.isfinite(v) else 0.0
            for v in (
                float(g.k_a),
                float(g.k_b),
                float(g.zeta),
                float(g.e_norm),
                float(g.de_norm),
                float(g.e_m),
            )
        )
        return (a, b, c, e, de, em)

    def step(self, now: float) -> list[MavMessage]:
        """Plan and tick the engagement machine: what to send now (heartbeat, telemetry
        requests, mode and arming commands, the setpoint, FPID_KA)."""
        eng = self.engage
        vnow = self.vclock.now(now)  # the engagement's and the vehicle state's clock
        eng.tick(vnow)
        for ev in eng.drain_events():
            text = str(ev)
            self.stats.engage_events.append(text)
            logger.info("engage: %s", text)
        v = self.vehicle
        age = v.age_s(Part.LOCAL_POSITION, vnow)
        state = v.to_vehicle_state(vnow)
        d, obstacles = self.decide(state, age, now)
        self.stats.plans += 1
        self._log_feed(self.feed_lost)
        self._log_failsafe(d, age)
        if self.recording and state is not None:
            self._to_record = (obstacles, d.time_boot_ms)  # written after the send
        # every tick: the planner's setpoint while streaming, PX4's keep-alive brake while
        # HELD (so the pilot can hand the vehicle back by switching to OFFBOARD), else none
        if eng.setpoint(d.setpoint, d.time_boot_ms, vnow) is not None:
            self.stats.setpoints_sent += 1
            self._was_streaming = self._was_streaming or eng.should_stream()
        out = eng.drain()
        if state is not None:
            out.append(self._diagnostics(d))
        return out

    def stop_brake(self, now: float) -> list[MavMessage]:
        """Stopping: three brakes (zero velocity, hold) if we were streaming, so the vehicle
        holds instead of flying the last setpoint; else nothing."""
        if not (self._was_streaming and self.engage.should_stream()):
            return []
        vnow = self.vclock.now(now)
        d = self.control.decide(None, math.inf, ObstacleSet.empty(), feed_lost=False)
        local = self.vehicle.local
        stamp = local.time_boot_ms if local is not None else 0
        for _ in range(3):
            self.engage.setpoint(d.setpoint, stamp, vnow)
        self.stats.brakes += 1
        return self.engage.drain()

    # ------------------------------------------------------------------ records
    def mission_record(self) -> bytes:
        """The tlog's first record: ``FPID mission: <name>`` (STATUSTEXT, severity INFO)."""
        msg = build_message(
            "STATUSTEXT", severity=6, text=f"{MISSION_PREFIX}{self.mission.name}"[:50]
        )
        return self._record_enc.encode(msg)

    def records(self, *, sent: bool) -> list[bytes]:
        """The tlog-only frames of the last step, to write after its send: FPID_KB..FPID_EM
        (only if ``sent``: with the FPID_KA that went out, or not at all), the obstacle set
        it used (when due), and the data of the MQTT payloads marked since."""
        frames: list[bytes] = []
        if self._diag_to_record:
            if sent:
                encode = self._record_enc.encode
                frames.extend(encode(m) for m in self._diag_to_record)
            self._diag_to_record = []
        if self._to_record is not None:
            obstacles, stamp = self._to_record
            self._to_record = None
            frames.extend(
                self.obstacle_recorder.maybe_record_frames(obstacles, stamp, self._record_enc)
            )
        if self._feeds_to_record:
            frames.extend(self.feed_frames())
        return frames

    def feed_mark(self, raw: bytes, now: float) -> list[bytes]:
        """The MQTT subscriber is applying ``raw`` at ``now``: its marker frame (to record
        at once: a few microseconds), and normally nothing more (its data comes with the
        next :meth:`records`); past :data:`_MAX_PENDING_FEEDS` waiting, their data too."""
        n, mark, keep = self.feed_recorder.mark(len(raw), now, self.stats.messages_in)
        frames = [self._record_enc.frame(TUNNEL_PROTOTYPE, mark)]
        if keep:
            self._feeds_to_record.append((n, raw))
            if len(self._feeds_to_record) > _MAX_PENDING_FEEDS:
                frames.extend(self.feed_frames())
        return frames

    def feed_frames(self) -> list[bytes]:
        """The data of the MQTT payloads marked and not yet recorded (at exit too)."""
        pending, self._feeds_to_record = self._feeds_to_record, []
        frame, rec = self._record_enc.frame, self.feed_recorder
        return [frame(TUNNEL_PROTOTYPE, p) for n, raw in pending for p in rec.data(n, raw)]

    def counters(self) -> dict[str, Any]:
        """The core's counters: decisions by reason, and each obstacle source's."""
        import dataclasses  # noqa: PLC0415 - only at exit

        c = self.control.stats
        return {
            "control": {
                "by_reason": dict(c.by_reason),
                "planner_errors": c.planner_errors,
                "last_error": c.last_error,
            },
            "obstacles": {
                src: {
                    k: v
                    for k, v in dataclasses.asdict(self.store.source_stats(src)).items()
                    if k != "last_update_s"
                }
                for src in self.store.sources
            },
        }

    # ------------------------------------------------------------------ internals
    def _diagnostics(self, d: Decision) -> MavMessage:
        """FPID_KA (returned, to send) and FPID_KB..FPID_EM (for :meth:`records`)."""
        msgs = self._diag_msgs
        if not msgs:
            # built once and updated in place: they are packed before the next step
            msgs.extend(
                build_message("NAMED_VALUE_FLOAT", time_boot_ms=0, name=name, value=0.0)
                for name in DIAGNOSTIC_NAMES
            )
        for m, value in zip(msgs, self.gains(), strict=True):
            m.time_boot_ms = d.time_boot_ms
            m.value = value
        self._diag_to_record = msgs[1:]
        ka: MavMessage = msgs[0]
        return ka

    def _log_feed(self, feed_lost: bool) -> None:
        if feed_lost == self._feed_lost:
            return
        self._feed_lost = feed_lost
        if feed_lost:
            logger.warning(
                "obstacle feed lost while movers are expected: speed capped at %.1f m/s",
                self.config.failsafe.feed_lost_speed_cap_mps,
            )
        else:
            logger.info("obstacle feed back: speed cap lifted")

    def _log_failsafe(self, d: Decision, position_age_s: float) -> None:
        """Log each braking failsafe once when it starts and once when it ends."""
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
