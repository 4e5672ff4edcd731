"""Whole flights in memory: the companion's sans-IO core against the SITL session, in
lockstep, with no sockets, no asyncio and no wall clock (a test helper, not a test file).

Theory of operation
-------------------
A :class:`CoreFlight` wires a :class:`~sim_bridge.session.SitlSession` (link 0, the
lockstep link; a ground station's link 1 when asked for) to a
:class:`~companion.core.CompanionCore` the way the asyncio edges do,
and drives both from one loop in simulated time. Each frame (``frame_s``, sim-bridge's 20 ms):

1. the companion's watchdog first: whenever ``1 / min_rate_hz`` has passed since the last
   control step, a step at that instant (the service's ``_control``: a stale position then
   brakes and holds), its messages sent to the vehicle at once;
2. the session advances one frame and its frames are batched into datagrams of at most
   1,400 bytes (sim-bridge's ``send_frames_nowait``);
3. each datagram goes through the companion's own :class:`~companion.link.codec.MavlinkCodec`
   (built as ``CompanionService`` builds it) and is taken in split after its last
   LOCAL_POSITION_NED (the link's ``split_after``): a part that brought a position is
   stepped at once, and what the step returns is encoded by that codec and received by the
   session (``SitlSession.receive``), so the vehicle has the answer before the next frame:
   lockstep with depth 1, as ``sim-bridge --lockstep`` runs it;
4. the frame's MQTT payloads, when the flight has MQTT, are applied to the core's store
   with the subscriber's :class:`~companion.obstacles.feed.FeedApplier` (after the frame's
   datagrams, as they arrive through a broker), announced with ``core.feed_mark``.

The companion's ``now`` is the simulated time, so every timer (stale position, watchdog,
obstacle TTLs, feed-lost) counts in simulated seconds and a flight is bit-for-bit the same
on every run.

Faults sit between the two sides, as a wire or a broker would make them:
:meth:`CoreFlight.telemetry_cut` drops every datagram of the vehicle's (the companion's
setpoints still reach it), :meth:`CoreFlight.feed_cut` drops the obstacle messages
(OBSTACLE_DISTANCE(_3D), ADSB_VEHICLE) and the MQTT payloads, and
:meth:`CoreFlight.planner_raises` makes the planner's ``step`` raise (a fresh exception per
call). Each is a context manager: the fault lasts while the block runs the flight.

What the test judges is collected as it flies: every message the companion sent, decoded
from its bytes by an independent codec (:attr:`CoreFlight.sent`, the setpoints in
:meth:`CoreFlight.setpoints`), the reason of every control step (from
``core.control.stats.by_reason``: :attr:`CoreFlight.steps`), the vehicle's positions,
heartbeats and STATUSTEXTs as they left it (dropped ones too: :attr:`CoreFlight.vehicle`),
the tlog-only record frames (:attr:`CoreFlight.records`, when ``recording``), and the frames
the lockstep would have held because the last position was not answered
(:attr:`CoreFlight.unanswered`). Log records are the test's, through ``caplog``.

The judging helpers :func:`is_brake` and :func:`hspeed` (and :data:`PX4_OFFBOARD`) are pure
and shared with the whole-flight tests (``tests/e2e/harness.py`` re-exports them).
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Final

from companion.control import Reason
from companion.core import CompanionCore
from companion.link.codec import MavlinkCodec, MavMessage
from companion.link.engage import EngageConfig
from companion.link.setpoints import BRAKE_HOLD_TYPE_MASK
from companion.obstacles.feed import FeedApplier
from companion.records import (
    FEED_SOURCE_MQTT,
    MSG_HEARTBEAT,
    MSG_LOCAL_POSITION_NED,
    MSG_SET_POSITION_TARGET_LOCAL_NED,
    MSG_STATUSTEXT,
    OBSTACLE_MESSAGE_IDS,
)
from companion.settings import CompanionConfig, RecordConfig
from sim_bridge.autopilot.core import SitlConfig
from sim_bridge.broadcast import BroadcastConfig
from sim_bridge.scenario import Scenario, load_scenario
from sim_bridge.session import PersonalityName, SessionConfig, SitlSession

__all__ = [
    "ARDUPILOT_GUIDED",
    "FRAME_S",
    "MAX_DATAGRAM",
    "PX4_OFFBOARD",
    "CoreFlight",
    "Seen",
    "Sent",
    "Step",
    "VehicleLog",
    "flight_config",
    "hspeed",
    "is_brake",
]

PX4_OFFBOARD: Final = 6 << 16  # custom_mode of PX4's OFFBOARD (main mode 6)
ARDUPILOT_GUIDED: Final = 4  # custom_mode of ArduCopter's GUIDED
#: sim-bridge's frame (ServerConfig.frame_s), simulated s
FRAME_S: Final = 0.02
#: sim-bridge batches a frame's messages into datagrams of at most this many bytes
MAX_DATAGRAM: Final = 1400
#: the vehicle's messages the flight keeps (decoded by an observer, dropped ones too)
_WATCHED: Final = frozenset({MSG_LOCAL_POSITION_NED, MSG_HEARTBEAT, MSG_STATUSTEXT})
_COMPANION_MODE: Final[dict[str, int]] = {"px4": PX4_OFFBOARD, "ardupilot": ARDUPILOT_GUIDED}


# ---------------------------------------------------------------------------- judging
def is_brake(sp: Any) -> bool:
    """A SET_POSITION_TARGET_LOCAL_NED that brakes and holds: zero velocity and acceleration."""
    return (
        int(sp.type_mask) == BRAKE_HOLD_TYPE_MASK
        and sp.vx == 0.0
        and sp.vy == 0.0
        and sp.vz == 0.0
        and sp.afx == 0.0
        and sp.afy == 0.0
        and sp.afz == 0.0
    )


def hspeed(msg: Any) -> float:
    """The horizontal speed of a message with ``vx``, ``vy`` (a setpoint, a position)."""
    return math.hypot(float(msg.vx), float(msg.vy))


# ---------------------------------------------------------------------------- records
@dataclass(frozen=True, slots=True)
class Sent:
    """A message the companion sent, as decoded from its bytes."""

    t_s: float  # simulated time it was sent at (the companion's now)
    msg: Any
    watchdog: bool  # sent by a watchdog step (not in answer to a position)


@dataclass(frozen=True, slots=True)
class Step:
    """One control step of the core."""

    t_s: float
    reason: Reason  # the control loop's decision (one per step)
    watchdog: bool
    messages: int  # how many messages it sent
    feed_lost: bool  # the feed-lost speed cap was in force (core.feed_lost)


@dataclass(frozen=True, slots=True)
class Seen:
    """A message of the vehicle's as it left the vehicle (before any fault)."""

    t_s: float
    msg: Any
    dropped: bool  # it never reached the companion


@dataclass
class VehicleLog:
    positions: list[Seen] = field(default_factory=list)
    heartbeats: list[Seen] = field(default_factory=list)  # the autopilot's (component 1)
    texts: list[Seen] = field(default_factory=list)
    dropped_datagrams: int = 0
    dropped_obstacle_frames: int = 0
    dropped_payloads: int = 0


def flight_config(**sections: dict[str, Any]) -> CompanionConfig:
    """The companion's defaults (``companion.settings``), allowed to arm and take off like
    the demo's configuration, without a tlog file; ``sections`` update them by section
    (``failsafe={"position_stale_s": 0.3}``)."""
    engage = EngageConfig(allow_arm=True, allow_takeoff=True).model_dump()
    engage.update(sections.pop("engage", {}))
    record = RecordConfig(tlog=None).model_dump()
    record.update(sections.pop("record", {}))
    return CompanionConfig.model_validate({"engage": engage, "record": record, **sections})


def _msg_id(frame: bytes) -> int:
    """The message id from a MAVLink frame's header (v2: bytes 7..9; v1: byte 5)."""
    if frame[0] == 0xFD:
        return frame[7] | frame[8] << 8 | frame[9] << 16
    return frame[5]


def _reason(before: dict[str, int], after: dict[str, int]) -> Reason:
    """The one reason whose counter a decision incremented."""
    changed = [k for k, n in after.items() if n != before.get(k, 0)]
    assert len(changed) == 1, (before, after)
    return Reason(changed[0])


# ---------------------------------------------------------------------------- the flight
class CoreFlight:
    """A SITL session and the companion's core, in lockstep in memory (module notes).

    ``scenario``: a name from ``configs/scenarios`` (or a path, or a loaded Scenario); the
    companion flies its mission (``scenario.mission()``). ``config``: the companion's
    (default :func:`flight_config`). ``mqtt``: the movers also come as MQTT payloads;
    ``mavlink_obstacles``: sim-bridge's obstacle broadcasts on MAVLink (on by default, as
    sim-bridge runs). ``prearm_delay_s``: the SITL's pre-arm checks (sim-bridge's 4 s by
    default would cost three arming retries, 7 s of flight, before the takeoff).
    ``start_on_ground``: sim-bridge boots the vehicle landed below the path start (else in
    the air at the start: PX4's engagement then arms it and skips the takeoff; ArduPilot
    refuses a takeoff in the air). ``gcs``: a second link, a ground station's
    (:meth:`gcs_send`). ``recording``: the core makes its tlog-only records (collected in
    :attr:`records`).
    """

    def __init__(
        self,
        scenario: str | Path | Scenario = "crossing",
        *,
        personality: PersonalityName = "px4",
        config: CompanionConfig | None = None,
        mqtt: bool = False,
        mavlink_obstacles: bool = True,
        prearm_delay_s: float = 0.0,
        start_on_ground: bool = True,
        gcs: bool = False,
        recording: bool = False,
        frame_s: float = FRAME_S,
    ) -> None:
        sc = scenario if isinstance(scenario, Scenario) else load_scenario(scenario)
        self.scenario = sc
        self.personality = personality
        self.companion_mode = _COMPANION_MODE[personality]
        self.config = cfg = config if config is not None else flight_config()
        off = {"enabled": False}
        cast = BroadcastConfig.model_validate(
            {
                "mqtt": {"enabled": mqtt},
                **(
                    {}
                    if mavlink_obstacles
                    else {"obstacle_distance": off, "obstacle_distance_3d": off, "adsb": off}
                ),
            }
        )
        self.session = SitlSession(
            sc,
            SessionConfig(
                personality=personality,
                sitl=SitlConfig(prearm_delay_s=prearm_delay_s),
                broadcast=cast,
                start_on_ground=start_on_ground,
            ),
            n_links=2 if gcs else 1,
            lockstep_link=0,
        )
        self.core = CompanionCore(cfg, sc.mission())
        self.core.recording = recording
        lk = cfg.link
        # the companion's codec, as CompanionService builds it (no signing key here)
        self.codec = MavlinkCodec(system_id=lk.system_id, component_id=lk.component_id)
        self.feed = FeedApplier(source=FEED_SOURCE_MQTT, default_ttl_s=cfg.obstacles.default_ttl_s)
        self.frame_s = frame_s
        self.watchdog_s = 1.0 / cfg.failsafe.min_rate_hz
        # observers: independent codecs decoding what went over the wire, each way
        self._up = MavlinkCodec(system_id=253, component_id=1)
        self._down = MavlinkCodec(system_id=254, component_id=1)
        # a ground station on link 1 (QGroundControl's ids), when the flight has one
        self._gcs = MavlinkCodec(system_id=255, component_id=190) if gcs else None
        self.sent: list[Sent] = []
        self.steps: list[Step] = []
        self.vehicle = VehicleLog()
        self.records: list[tuple[float, bytes]] = []
        self.payloads: list[tuple[float, bytes]] = []  # the MQTT payloads applied
        self.unanswered: list[float] = []  # frames the lockstep would have held
        self.watchdog_wakeups = 0
        self.drop_downlink = False
        self.drop_feed = False
        self._last_step_s = 0.0  # the watchdog's: the service starts it at start-up

    # ------------------------------------------------------------------ reading
    @property
    def t_s(self) -> float:
        """Simulated time now (the companion's clock)."""
        return self.session.t_s

    def setpoints(self, since: float = -math.inf, until: float = math.inf) -> list[Sent]:
        """The SET_POSITION_TARGET_LOCAL_NED sent in ``[since, until)``."""
        return [
            s
            for s in self.sent
            if since <= s.t_s < until and s.msg.get_msgId() == MSG_SET_POSITION_TARGET_LOCAL_NED
        ]

    def steps_between(self, since: float = -math.inf, until: float = math.inf) -> list[Step]:
        return [s for s in self.steps if since <= s.t_s < until]

    def x(self) -> float:
        """The vehicle's north position as the companion knows it (NaN: none yet)."""
        loc = self.core.vehicle.local
        return math.nan if loc is None else float(loc.position_ned_m[0])

    def speed(self) -> float:
        """The vehicle's horizontal speed as the companion knows it."""
        loc = self.core.vehicle.local
        return 0.0 if loc is None else math.hypot(*loc.velocity_ned_mps[:2])

    def cruising(self, min_speed_mps: float = 2.0) -> bool:
        """Engaged (in the companion's mode) and flying the path at speed."""
        return self.core.engage.engaged and self.speed() > min_speed_mps

    # ------------------------------------------------------------------ driving
    def fly(self, seconds: float) -> Iterator[float]:
        """Fly ``seconds`` of simulated time (whole frames), yielding the time after each
        frame (to sample what the test watches)."""
        end = self.t_s + seconds - 1e-9
        while self.t_s < end:
            self._frame()
            yield self.t_s

    def run(self, seconds: float) -> None:
        """Fly ``seconds`` of simulated time (whole frames)."""
        for _ in self.fly(seconds):
            pass

    def run_until(self, pred: Callable[[], bool], limit_s: float, what: str) -> float:
        """Fly until ``pred()`` holds (checked after every frame); the time it did."""
        end = self.t_s + limit_s
        while not pred():
            if self.t_s >= end:
                raise AssertionError(
                    f"{what}: not within {limit_s} s of flight (t = {self.t_s:.2f} s, "
                    f"engagement {self.core.engage.state}, events {self.core.stats.engage_events})"
                )
            self._frame()
        return self.t_s

    def stop(self) -> list[Sent]:
        """The daemon stopping (SIGTERM): the core's brakes, sent; the setpoints among them."""
        n = len(self.sent)
        self._send(self.core.stop_brake(self.t_s), self.t_s, watchdog=False)
        return [s for s in self.sent[n:] if s.msg.get_msgId() == MSG_SET_POSITION_TARGET_LOCAL_NED]

    def gcs_send(self, msg: MavMessage) -> None:
        """The ground station (link 1) sends ``msg`` to the vehicle now."""
        assert self._gcs is not None, "a flight with gcs=True"
        self.session.receive(1, self._gcs.send(msg))

    # ------------------------------------------------------------------ faults
    @contextlib.contextmanager
    def telemetry_cut(self) -> Iterator[None]:
        """Every datagram of the vehicle's is lost (the setpoints still reach it)."""
        self.drop_downlink = True
        try:
            yield
        finally:
            self.drop_downlink = False

    @contextlib.contextmanager
    def feed_cut(self) -> Iterator[None]:
        """No obstacle message on MAVLink and no MQTT payload reaches the companion."""
        self.drop_feed = True
        try:
            yield
        finally:
            self.drop_feed = False

    @contextlib.contextmanager
    def planner_raises(
        self, message: str = "injected planner fault", kind: type[Exception] = RuntimeError
    ) -> Iterator[None]:
        """The planner's ``step`` raises ``kind(message)`` (a new one each call)."""
        planner = self.core.planner

        def broken(*_args: object, **_kwargs: object) -> Any:
            raise kind(message)

        planner.step = broken  # type: ignore[method-assign]
        try:
            yield
        finally:
            del planner.step  # the class's method again

    # ------------------------------------------------------------------ internals
    def _frame(self) -> None:
        sess = self.session
        t_next = sess.t_s + self.frame_s
        self._watchdog(t_next)
        if not sess.lockstep_answered:
            self.unanswered.append(sess.t_s)
        sess.advance(t_next)
        now = sess.t_s
        frames = [f for link, f in sess.outgoing() if link == 0]  # the GCS's go nowhere
        self._observe(frames, now)
        if self.drop_feed:
            kept = [f for f in frames if _msg_id(f) not in OBSTACLE_MESSAGE_IDS]
            self.vehicle.dropped_obstacle_frames += len(frames) - len(kept)
            frames = kept
        for datagram in self._datagrams(frames):
            if self.drop_downlink:
                self.vehicle.dropped_datagrams += 1
            else:
                self._deliver(datagram, now)
        for payload in sess.take_payloads():
            if self.drop_feed:
                self.vehicle.dropped_payloads += 1
                continue
            if self.core.recording:
                self.records.extend((now, f) for f in self.core.feed_mark(payload, now))
            self.payloads.append((now, payload))
            self.feed.apply(self.core.store, payload, now)

    def _watchdog(self, until: float) -> None:
        """The service's watchdog: a step whenever a period passed without one."""
        while self._last_step_s + self.watchdog_s <= until + 1e-9:
            self.watchdog_wakeups += 1
            self._step(self._last_step_s + self.watchdog_s, watchdog=True)

    @staticmethod
    def _datagrams(frames: list[bytes]) -> list[bytes]:
        out: list[bytes] = []
        chunk: list[bytes] = []
        size = 0
        for f in frames:
            if chunk and size + len(f) > MAX_DATAGRAM:
                out.append(b"".join(chunk))
                chunk, size = [], 0
            chunk.append(f)
            size += len(f)
        if chunk:
            out.append(b"".join(chunk))
        return out

    def _observe(self, frames: list[bytes], now: float) -> None:
        log = self.vehicle
        dropped = self.drop_downlink
        for f in frames:
            mid = _msg_id(f)
            if mid not in _WATCHED:
                continue
            msg = self._down.receive_frame(f)
            if msg is None:
                continue
            seen = Seen(now, msg, dropped)
            if mid == MSG_LOCAL_POSITION_NED:
                log.positions.append(seen)
            elif mid == MSG_HEARTBEAT:
                if msg.get_srcComponent() == 1:
                    log.heartbeats.append(seen)
            else:
                log.texts.append(seen)

    def _deliver(self, datagram: bytes, now: float) -> None:
        """One datagram into the companion: taken in split after its last position (the
        link's ``split_after``), a part with a position stepped at once."""
        msgs = self.codec.receive_datagram(datagram)
        cut = len(msgs)
        for i in range(len(msgs) - 1, -1, -1):
            if msgs[i].get_msgId() == MSG_LOCAL_POSITION_NED:
                cut = i + 1
                break
        for part in (msgs[:cut], msgs[cut:]) if cut < len(msgs) else (msgs,):
            if part and self.core.take(part, now):
                self._step(now, watchdog=False)

    def _step(self, now: float, *, watchdog: bool) -> None:
        """The service's control step: the core's step, sent, then its records."""
        self._last_step_s = now
        core = self.core
        before = dict(core.control.stats.by_reason)
        out = core.step(now)
        reason = _reason(before, core.control.stats.by_reason)
        self.steps.append(Step(now, reason, watchdog, len(out), core.feed_lost))
        self._send(out, now, watchdog=watchdog)
        records = core.records(sent=True)
        if core.recording:
            self.records.extend((now, f) for f in records)

    def _send(self, out: list[MavMessage], now: float, *, watchdog: bool) -> None:
        if not out:
            return
        frames = [self.codec.send(m) for m in out]
        for f in frames:
            msg = self._up.receive_frame(f)
            assert msg is not None, "the companion sent a frame that does not decode"
            self.sent.append(Sent(now, msg, watchdog))
        self.session.receive(0, b"".join(frames))
