"""The planner open loop over a timeline (pure: no I/O, time from the records).

Theory of operation
-------------------
:func:`run_open_loop` walks each :class:`~companion.replay.timeline.Session` of a timeline
in record order through the daemon's own core, a fresh
:class:`~companion.core.CompanionCore` for every session (built from the same configuration
and mission as the daemon's): its vehicle tracker for the vehicle state; its obstacle store,
holding the mission's static obstacles plus what the log's obstacle messages
(OBSTACLE_DISTANCE_3D, OBSTACLE_DISTANCE, ADSB_VEHICLE) say, taken in by the core's
:meth:`~companion.core.CompanionCore.take_obstacle` as the daemon takes them; the MQTT
payloads the daemon recorded (:mod:`companion.obstacles.feed_record`), applied through the
daemon's own :class:`~companion.obstacles.feed.FeedApplier` (its MQTT subscriber's); and its
decision, :meth:`~companion.core.CompanionCore.decide` (the planner inside the failsafe
:class:`~companion.control.ControlLoop`: stale position, planning error, obstacle feed
lost). The replay chooses *when* to decide (below); *what* is decided is the daemon's rule.
The clock of all of them is the record timestamp in seconds (never going back within a
session). The replayed companion is taken to have been running before the log began, as
the daemon is when it waits for its vehicle: one no-position decision (brake and hold)
precedes the first position.

When the planner decides (the *plan points*):

* **Recorded decisions** -- a session with a recorded companion (its ``FPID_KA``
  diagnostics are in the log: one of the project's own tlogs). Every decision the daemon
  made is in the log: the SET_POSITION_TARGET_LOCAL_NED it sent, if it was streaming, and
  the NAMED_VALUE_FLOAT FPID_KA..FPID_EM stamped with the ``time_boot_ms`` of the position
  it planned from. The replay decides at the same records, on the vehicle state and
  obstacles the log had delivered by then: with the same configuration it reproduces the
  recorded setpoints bit for bit. A recorded setpoint without diagnostics is a decision
  without a position (the daemon's brake when it stops): replayed as such.
* **Positions** -- any other log: a decision at every fresh position from the vehicle (as
  the daemon wakes on each LOCAL_POSITION_NED), and the watchdog's brake-and-hold once the
  position is older than ``position_stale_s`` at a later record.

Recorded MQTT feeds: each payload is applied at its marker's record (where the daemon's
MQTT task applied it: before every decision recorded after it, after every decision
recorded before it), at the marker's record time. With recorded decisions, the received
messages the daemon had taken in before the feed (the marker's count, against
``Timeline.rx_ordinal``) are taken in first, so the store sees MAVLink and MQTT updates in
the daemon's order (the snapshot's order, and with it the planner's sums, follow it);
what was received before it but taken in after it comes after, at no earlier time. TTLs
come from the payload (``ttl_s``) or the configured default, as in the daemon. A feed whose
record is damaged or missing is counted (``feed_problems``) and skipped.

Datagrams: the daemon takes in a datagram's messages in at most two batches (those up to
its last position; after its answer, the rest: the tlog records them in that order), so the
replay rebuilds the batches from the log: a new one after each of our answers, after a
record-only frame of the recorder (component 155: written between batches), when
:data:`DATAGRAM_BYTES` would be exceeded, or after a gap of more than
:data:`DATAGRAM_GAP_US` between received records.

Time: the replay's clock is the record timestamps; the daemon's was its monotonic clock.
Both count the same intervals, but a decision is stamped when its setpoint is written
(its planning latency after the daemon read its clock), a feed when it is applied. So a
decision the daemon made within its own latency (telemetry in to setpoint out, measured
0.7 to 1.1 ms p50 and 2.2 to 2.9 ms p99 on a loaded 2-core machine) *before* a boundary
of the store -- an MQTT obstacle's expiry (its last feed + its TTL),
a source falling silent for ``obstacle_feed_stale_s`` (the feed-lost cap), likewise for
MAVLink obstacles and ``position_stale_s`` -- is replayed as just after it: that decision
alone sees the obstacle gone or the cap on (and the planner's memory may carry a small
difference on). With decisions 20 ms apart (50 Hz) that is a chance of a few percent per
boundary (latency / period); steady feeds (at their rate, well inside their TTLs) never
meet one, an outage meets one per expiry instant and one for the cap (the 3 s broker
outage of the tests replays exactly in about two runs of three; otherwise 1 to 3 of its
~1,300 setpoints differ). Closing it needs the daemon's clock at each decision in the
record, and the replay's store on that clock (the feed markers already keep it, exact).

The position source is LOCAL_POSITION_NED when the session has any from the vehicle;
otherwise GLOBAL_POSITION_INT converted to local NED around a home: the session's first
HOME_POSITION (its local x, y, z added), else its first GPS fix (the origin).

Comparison with the log: each recorded setpoint that commands a velocity is compared with
the replay's decision at the same plan point (recorded decisions) or the latest one before
it (positions); per axis the largest absolute difference and the RMS of the velocity and
of the acceleration, and ``exact`` when every field sent is equal as sent (float32 bit
for bit, type mask, stamp). The recorded gains (k_a, k_b, zeta) are compared likewise.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass, field
from typing import Any, Final

import numpy as np

from companion.control import PLANNED_REASONS, ControlSnapshot, Reason
from companion.core import CompanionCore
from companion.geo import global_to_ned
from companion.link.codec import MavMessage
from companion.link.engage import setpoint_message
from companion.link.vehicle import Part
from companion.mission.models import Mission
from companion.obstacles.feed import FeedApplier
from companion.obstacles.feed_record import FeedProblem
from companion.obstacles.record import RECORDER_COMPONENT_ID
from companion.planner.planner import Planner
from companion.planner.types import FloatArray, ObstacleSet, VehicleState
from companion.records import (
    DIAGNOSTIC_NAMES,
    FEED_SOURCE_MQTT,
    MSG_GLOBAL_POSITION_INT,
    MSG_HOME_POSITION,
    MSG_LOCAL_POSITION_NED,
    MSG_NAMED_VALUE_FLOAT,
    MSG_SET_POSITION_TARGET_LOCAL_NED,
    MSG_TUNNEL,
    OBSTACLE_MESSAGE_IDS,
)
from companion.replay.timeline import (
    Event,
    Session,
    Source,
    Timeline,
)
from companion.settings import CompanionConfig, FailsafeConfig

__all__ = [
    "DiffStats",
    "ReplayDecision",
    "ReplayResult",
    "ReplaySetup",
    "SessionSummary",
    "run_open_loop",
]

_VELOCITY_IGNORE_BITS: Final = 0b111000  # type_mask bits 3..5: vx, vy, vz ignored
_F32: Final = struct.Struct("<f")
_SP_FLOAT_FIELDS: Final = ("vx", "vy", "vz", "afx", "afy", "afz", "yaw", "yaw_rate")
_SP_INT_FIELDS: Final = ("time_boot_ms", "type_mask", "coordinate_frame")
_GAIN_NAMES: Final = ("k_a", "k_b", "zeta")
#: The largest datagram a sender of this project packs frames into (send_batch_nowait).
DATAGRAM_BYTES: Final = 1400
#: Received records further apart than this were not in one datagram: the daemon records a
#: datagram's frames in one loop (a few us each), and the next datagram only after its event
#: loop came round again. Telemetry not paced by our answers (``companion run`` in real
#: time, sim-bridge ``--speed``) can bring two datagrams before the control task runs.
DATAGRAM_GAP_US: Final = 150

Gains = tuple[float, float, float, float, float, float]


def _f32(x: float) -> float:
    """``x`` as a MAVLink float field carries it (rounded to float32)."""
    try:
        v: float = _F32.unpack(_F32.pack(x))[0]
    except OverflowError:
        return math.copysign(math.inf, x)
    return v


def same_setpoint(recorded: MavMessage, ours: MavMessage) -> bool:
    """Is ``ours`` what ``recorded`` is, field for field as sent (float32)?"""
    if any(int(getattr(recorded, f)) != int(getattr(ours, f)) for f in _SP_INT_FIELDS):
        return False
    for f in _SP_FLOAT_FIELDS:
        a, b = float(getattr(recorded, f)), _f32(float(getattr(ours, f)))
        if not (a == b or (math.isnan(a) and math.isnan(b))):
            return False
    return True


@dataclass(frozen=True, slots=True)
class ReplaySetup:
    """What the replayed companion is: the daemon's configuration, its mission and planner
    (each session drives a fresh :class:`~companion.core.CompanionCore` built from them)."""

    config: CompanionConfig
    mission: Mission
    planner: Planner

    @classmethod
    def from_config(
        cls, config: CompanionConfig, mission: Mission, planner: Planner
    ) -> ReplaySetup:
        """As :class:`~companion.service.CompanionService` sets itself up from ``config``."""
        return cls(config=config, mission=mission, planner=planner)

    @property
    def failsafe(self) -> FailsafeConfig:
        return self.config.failsafe

    @property
    def companion_ids(self) -> Source:
        return (self.config.link.system_id, self.config.link.component_id)


@dataclass(slots=True)
class ReplayDecision:
    """One decision of the replayed companion and what it would have sent."""

    session: int
    anchor_index: int  # its messages go into replay.tlog before this record
    t_us: int
    reason: str
    time_boot_ms: int
    setpoint: MavMessage  # SET_POSITION_TARGET_LOCAL_NED
    gains: Gains | None  # FPID_KA..FPID_EM as sent (None: no position, none sent)


@dataclass(slots=True)
class DiffStats:
    """Replayed minus recorded, per axis (velocity and acceleration) and per gain."""

    compared: int = 0
    exact: int = 0
    vel_max: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])
    vel_sumsq: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])
    acc_max: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])
    acc_sumsq: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])
    gains_compared: int = 0
    gains_exact: int = 0
    gain_max: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])

    def add_setpoint(self, recorded: MavMessage, ours: MavMessage) -> None:
        self.compared += 1
        exact = same_setpoint(recorded, ours)
        for i, (fv, fa) in enumerate((("vx", "afx"), ("vy", "afy"), ("vz", "afz"))):
            dv = _f32(float(getattr(ours, fv))) - float(getattr(recorded, fv))
            da = _f32(float(getattr(ours, fa))) - float(getattr(recorded, fa))
            dv = abs(dv) if math.isfinite(dv) else math.inf
            da = abs(da) if math.isfinite(da) else math.inf
            if dv > self.vel_max[i]:
                self.vel_max[i] = dv
            if da > self.acc_max[i]:
                self.acc_max[i] = da
            self.vel_sumsq[i] += dv * dv
            self.acc_sumsq[i] += da * da
        if exact:
            self.exact += 1

    def add_gain(self, which: int, recorded: float, ours: float) -> None:
        d = abs(_f32(ours) - recorded)
        if not math.isfinite(d):
            d = math.inf
        if d > self.gain_max[which]:
            self.gain_max[which] = d

    @property
    def max_abs_diff_mps(self) -> float | None:
        return max(self.vel_max) if self.compared else None

    def summary(self) -> dict[str, Any]:
        n = self.compared

        def rms(v: list[float]) -> list[float] | None:
            return [math.sqrt(s / n) for s in v] if n else None

        return {
            "compared_setpoints": n,
            "exact_setpoints": self.exact,
            "velocity_max_abs_diff_mps": list(self.vel_max) if n else None,
            "velocity_rms_diff_mps": rms(self.vel_sumsq),
            "accel_max_abs_diff_mps2": list(self.acc_max) if n else None,
            "accel_rms_diff_mps2": rms(self.acc_sumsq),
            "compared_gains": self.gains_compared,
            "exact_gains": self.gains_exact,
            "gain_max_abs_diff": (
                dict(zip(_GAIN_NAMES, self.gain_max, strict=True)) if self.gains_compared else None
            ),
        }


@dataclass(slots=True)
class SessionSummary:
    number: int
    start_us: int
    duration_s: float
    messages: int
    vehicle: Source | None
    timing: str  # "recorded_decisions" | "positions"
    position_source: str | None  # "local_position_ned" | "global_position_int" | None
    decisions: int = 0
    planned_steps: int = 0
    recorded_setpoints: int = 0


@dataclass(slots=True)
class ReplayResult:
    decisions: list[ReplayDecision] = field(default_factory=list)
    sessions: list[SessionSummary] = field(default_factory=list)
    by_reason: dict[str, int] = field(default_factory=dict)
    planned_steps: int = 0
    recorded_setpoints: int = 0
    diff: DiffStats = field(default_factory=DiffStats)
    replaced_indices: set[int] = field(default_factory=set)  # recorded outputs replaced
    obstacle_messages: int = 0
    obstacles_parsed: int = 0
    obstacle_ids: set[str] = field(default_factory=set)
    planner_errors: list[str] = field(default_factory=list)
    late_intake_decisions: int = 0  # recorded decisions that had taken in more (see notes)
    mqtt_feeds: int = 0  # recorded MQTT payloads applied (FeedApplier.apply)
    mqtt_valid: int = 0  # of which the subscriber took
    mqtt_bad: dict[str, int] = field(default_factory=dict)  # refused, by PayloadProblem
    mqtt_obstacles: int = 0  # obstacles the store took from them
    feed_problems: dict[str, int] = field(default_factory=dict)  # not replayable, by kind


class _SessionRun:
    """One session through the replayed companion (see the module notes)."""

    def __init__(
        self, setup: ReplaySetup, timeline: Timeline, session: Session, out: ReplayResult
    ) -> None:
        self.setup = setup
        self.timeline = timeline
        self.session = session
        self.controller_keys = frozenset(a << 8 | b for a, b in session.controllers)
        self.out = out
        planner = setup.planner
        planner.reset()
        # the daemon's own core: its store (the mission's static obstacles, movers
        # expected), its obstacle parser, its failsafe control loop; its vehicle tracker
        # is fed here directly (the replay decides where the daemon decided, not the
        # engagement machine)
        core = CompanionCore(setup.config, setup.mission, planner=planner)
        self.core = core
        self.control = core.control
        self.tracker = core.vehicle
        self.store = core.store
        self.recorded = bool(session.controllers)
        self.mqtt = FeedApplier(
            source=FEED_SOURCE_MQTT, default_ttl_s=setup.config.obstacles.default_ttl_s
        )
        # the recorder's frames (tlog only) of the recorded companions' systems
        self.record_only = frozenset(a << 8 | RECORDER_COMPONENT_ID for a, _ in session.controllers)
        self.use_global = session.local_positions == 0 and session.global_positions > 0
        self.global_origin: tuple[float, float, float, float, float, float] | None = None
        if self.use_global:
            self.global_origin = _global_origin(session)
        self.global_state: VehicleState | None = None
        self.global_rx_s: float | None = None
        self.now = -math.inf
        self.last_position_s: float | None = None
        self.braked_since_position = False
        self.pending: Event | None = None
        self.backlog: list[Event] = []  # recorded decisions: received, not yet taken in
        self.handled_s = -math.inf
        self._gain_ok = True
        self.current: ReplayDecision | None = None
        self.summary = SessionSummary(
            number=session.number,
            start_us=session.start_us,
            duration_s=round(session.duration_s, 3),
            messages=session.messages,
            vehicle=session.vehicle,
            timing="recorded_decisions" if self.recorded else "positions",
            position_source=(
                "local_position_ned"
                if session.local_positions
                else "global_position_int"
                if session.global_positions
                else None
            ),
        )
        # the daemon waits for its vehicle before the log begins: no position, brake
        self.control.decide(None, math.inf, ObstacleSet.empty(), feed_lost=False)

    # ------------------------------------------------------------------ the walk
    def run(self) -> SessionSummary:
        controllers = self.session.controllers
        diag_recorders = {(a, RECORDER_COMPONENT_ID) for a, _ in controllers}
        for ev in self.session.events:
            t = ev.t_us / 1e6
            if t < self.now:
                t = self.now
            self.now = t
            msg = ev.msg
            mid = msg.get_msgId()
            src = (msg.get_srcSystem(), msg.get_srcComponent())
            if src in controllers or (mid == MSG_NAMED_VALUE_FLOAT and src in diag_recorders):
                # the daemon's outputs: its setpoints and FPID_* (FPID_KA on the link, the
                # rest from its recorder, tlog only)
                self._recorded_output(ev, mid, msg, t)
                continue
            if self.pending is not None:
                self._flush_pending()
            self._received(ev, mid, src, t)
        if self.pending is not None:
            self._flush_pending()
        self._catch_up(None)
        self._mqtt_stats()
        return self.summary

    def _received(self, ev: Event, mid: int, src: Source, t: float) -> None:
        """A record from anyone but the replayed companion: another controller's setpoint
        (compared), a recorded MQTT feed (applied), or the vehicle's and its sensors'
        messages: kept for the recorded decisions, or taken in and decided on."""
        if mid == MSG_SET_POSITION_TARGET_LOCAL_NED:
            self._foreign_setpoint(ev, ev.msg)
            return
        if mid == MSG_NAMED_VALUE_FLOAT:
            return
        if mid == MSG_TUNNEL:
            self._mqtt_feed(ev, t)
            return
        if self.recorded:
            self.backlog.append(ev)
            return
        self._watchdog(ev, t)
        tracker = self.tracker
        before = tracker.local
        tracker.handle(ev.msg, t)
        if mid in OBSTACLE_MESSAGE_IDS:
            self._obstacle_message(ev.msg, t)
        elif mid == MSG_LOCAL_POSITION_NED:
            if tracker.local is not before and not self.use_global:
                self._position_decision(ev, t, tracker.to_vehicle_state(t))
        elif mid == MSG_GLOBAL_POSITION_INT and self.use_global:
            self._global_position(ev, ev.msg, src, t)

    def _mqtt_feed(self, ev: Event, t: float) -> None:
        """A recorded MQTT payload: applied as the daemon applied it, at this record.

        Recorded decisions: first the received messages the daemon's receive task had taken
        in before it (the marker's count), then the payload through the daemon's own
        subscriber into the store, at the marker's record time; later take-ins are not
        earlier than it (as the daemon handled them after it).
        """
        rf = self.timeline.feeds.get(ev.record)
        if rf is None:
            return
        raw = rf.payload()
        if raw is FeedProblem.NOT_RECORDED:  # the daemon refused it unread (too large)
            self.out.mqtt_feeds += 1
            bad = self.out.mqtt_bad
            bad["too_large"] = bad.get("too_large", 0) + 1
            return
        if isinstance(raw, FeedProblem):
            fp = self.out.feed_problems
            fp[raw.value] = fp.get(raw.value, 0) + 1
            return
        if self.recorded:
            self._take_in_count(rf.taken_in)
            t = max(t, self.handled_s)
            self.handled_s = t
        self.out.mqtt_feeds += 1
        self.mqtt.apply(self.store, raw, t)

    def _mqtt_stats(self) -> None:
        st, out = self.mqtt.stats, self.out
        out.mqtt_valid += st.valid
        out.mqtt_obstacles += st.obstacles
        for kind, n in st.bad.items():
            out.mqtt_bad[kind.value] = out.mqtt_bad.get(kind.value, 0) + n

    def _take_in_count(self, taken_in: int) -> None:
        """Handle the received messages among the first ``taken_in`` of the daemon's run."""
        backlog = self.backlog
        ordinal = self.timeline.rx_ordinal
        upto = 0
        n = len(backlog)
        while upto < n and ordinal[backlog[upto].record] <= taken_in:
            upto += 1
        if upto:
            self._take_in(backlog[upto - 1].record)

    def _catch_up(self, stamp: int | None) -> None:
        """Recorded decisions: take in what the daemon had taken in when it decided.

        The daemon's receive task takes in a whole datagram at once and wakes the control
        task on a LOCAL_POSITION_NED; the control task then runs before the next datagram
        is taken in. So a decision stamped ``S`` saw the messages up to the end of the
        datagram that carried the position stamped ``S``, and not those recorded after it
        (received, and recorded, while the decision was pending). The datagrams are
        rebuilt from the log (module notes: sizes as the sender packs them, a fresh one
        after each of our answers, record-only frames and gaps in the record times). A
        decision without such a position (the watchdog's) saw everything received.
        """
        backlog = self.backlog
        if not backlog:
            return
        upto = len(backlog)
        if stamp is not None:
            vehicle = self.session.vehicle
            for j in range(len(backlog) - 1, -1, -1):
                m = backlog[j].msg
                if (
                    m.get_msgId() == MSG_LOCAL_POSITION_NED
                    and (m.get_srcSystem(), m.get_srcComponent()) == vehicle
                    and int(m.time_boot_ms) == stamp
                ):
                    end = self._datagram_end(backlog[j].record)
                    upto = j + 1
                    while upto < len(backlog) and backlog[upto].record <= end:
                        upto += 1
                    break
        self._take_in(backlog[upto - 1].record)

    def _take_in(self, last_record: int) -> None:
        """Handle the received messages up to record ``last_record`` (inclusive)."""
        backlog = self.backlog
        tracker = self.tracker
        upto = 0
        for ev in backlog:
            if ev.record > last_record:
                break
            upto += 1
            t = ev.t_us / 1e6
            if t < self.handled_s:
                t = self.handled_s
            self.handled_s = t
            msg = ev.msg
            tracker.handle(msg, t)
            if msg.get_msgId() in OBSTACLE_MESSAGE_IDS:
                self._obstacle_message(msg, t)
        del backlog[:upto]

    def _datagram_end(self, index: int) -> int:
        """Index of the last record in the datagram that carried record ``index``."""
        sizes = self.timeline.frame_sizes
        srcs = self.timeline.record_sources
        times = self.timeline.record_t_us
        timed = len(times) == len(sizes)
        ours = self.controller_keys
        record_only = self.record_only
        start = index
        while start > 0 and srcs[start - 1] not in ours and start - 1 > self.session.first_index:
            start -= 1
        size = 0
        i = start
        n = len(sizes)
        last = self.session.last_index
        while i <= last and i < n:
            s = srcs[i]
            if s in ours:
                return i - 1
            if s in record_only:
                # written between two datagrams (a datagram's frames are recorded at once)
                if i > index:
                    return i - 1
                size = 0
                i += 1
                continue
            f = sizes[i]
            if size and (
                size + f > DATAGRAM_BYTES or (timed and times[i] - times[i - 1] > DATAGRAM_GAP_US)
            ):
                if i > index:
                    return i - 1
                size = 0
            size += f
            i += 1
        return i - 1

    # ------------------------------------------------------------------ plan points
    def _decide(
        self, anchor: int, t_us: int, t: float, state: VehicleState | None, age_s: float
    ) -> ReplayDecision:
        errors_before = self.control.stats.planner_errors
        d, _ = self.core.decide(state, age_s, t)
        if self.control.stats.planner_errors != errors_before:
            self.out.planner_errors.append(str(self.control.stats.last_error))
        stamp = d.time_boot_ms
        if state is None and self.tracker.local is not None:
            stamp = self.tracker.local.time_boot_ms  # as the daemon stamps its stop brake
        tr = self.tracker
        target = (tr.system_id or 0, tr.component_id or 0)
        msg = setpoint_message(d.setpoint, stamp, target[0], target[1])
        gains = self.core.gains() if state is not None else None
        reason = d.reason.value
        dec = ReplayDecision(self.session.number, anchor, t_us, reason, stamp, msg, gains)
        out = self.out
        out.decisions.append(dec)
        out.by_reason[reason] = out.by_reason.get(reason, 0) + 1
        self.summary.decisions += 1
        if d.reason in PLANNED_REASONS:
            out.planned_steps += 1
            self.summary.planned_steps += 1
        self.current = dec
        return dec

    def _position_decision(self, ev: Event, t: float, state: VehicleState | None) -> None:
        if state is None:
            return
        self.last_position_s = t
        self.braked_since_position = False
        self._decide(ev.record + 1, ev.t_us, t, state, 0.0)

    def _watchdog(self, ev: Event, t: float) -> None:
        """The daemon's watchdog: a position gone stale brakes and holds (once)."""
        last = self.last_position_s
        if last is None or self.braked_since_position:
            return
        age = t - last
        if age <= self.setup.failsafe.position_stale_s:
            return
        self.braked_since_position = True
        state = self.global_state if self.use_global else self.tracker.to_vehicle_state(t)
        self._decide(ev.record, ev.t_us, t, state, age)

    def _global_position(self, ev: Event, msg: MavMessage, src: Source, t: float) -> None:
        tr = self.tracker
        origin = self.global_origin
        if origin is None or src != (tr.system_id, tr.component_id):
            return
        lat, lon = int(msg.lat) * 1e-7, int(msg.lon) * 1e-7
        if lat == 0.0 and lon == 0.0:
            return  # no fix
        olat, olon, oalt, ox, oy, oz = origin
        n, e, d = global_to_ned(lat, lon, int(msg.alt) * 1e-3, olat, olon, oalt)
        state = VehicleState(
            t_s=int(msg.time_boot_ms) / 1000.0,
            position_ned_m=_vec(n + ox, e + oy, d + oz),
            velocity_ned_mps=_vec(int(msg.vx) / 100.0, int(msg.vy) / 100.0, int(msg.vz) / 100.0),
            yaw_rad=tr.yaw_rad,
        )
        self.global_state = state
        self._position_decision(ev, t, state)

    # ------------------------------------------------------------------ the log's outputs
    def _recorded_output(self, ev: Event, mid: int, msg: MavMessage, t: float) -> None:
        out = self.out
        if mid == MSG_SET_POSITION_TARGET_LOCAL_NED:
            if self.pending is not None:
                self._flush_pending()
            self.pending = ev
            out.recorded_setpoints += 1
            self.summary.recorded_setpoints += 1
            out.replaced_indices.add(ev.record)
            return
        if mid != MSG_NAMED_VALUE_FLOAT:
            return
        out.replaced_indices.add(ev.record)
        name = msg.name
        stamp = int(msg.time_boot_ms)
        if name == DIAGNOSTIC_NAMES[0]:
            pending = self.pending
            self.pending = None
            if pending is not None and int(pending.msg.time_boot_ms) != stamp:
                self.pending = pending
                self._flush_pending()
                pending = None
            anchor = pending if pending is not None else ev
            self._catch_up(stamp)
            saved = self._save() if pending is not None and self.backlog else None
            dec = self._decide_recorded(anchor, t)
            if saved is not None and pending is not None:
                dec = self._late_intake(saved, pending, anchor, t, dec)
            if pending is not None:
                self._compare(pending.msg, dec)
            self._compare_gain(0, msg, dec)
        else:
            dec_now = self.current
            if dec_now is not None and dec_now.time_boot_ms == stamp and name in DIAGNOSTIC_NAMES:
                which = DIAGNOSTIC_NAMES.index(name)
                if which < len(_GAIN_NAMES):
                    self._compare_gain(which, msg, dec_now)

    def _decide_recorded(self, anchor: Event, t: float) -> ReplayDecision:
        t = max(t, self.handled_s)
        tr = self.tracker
        return self._decide(
            anchor.record,
            anchor.t_us,
            t,
            tr.to_vehicle_state(t),
            tr.age_s(Part.LOCAL_POSITION, t),
        )

    def _late_intake(
        self, saved: ControlSnapshot, pending: Event, anchor: Event, t: float, dec: ReplayDecision
    ) -> ReplayDecision:
        """The daemon may have taken in more than the position's datagram before deciding.

        Its receive task takes in everything queued before it yields, so on a busy machine
        a decision can see datagrams received after the position. The log shows what was
        received before each decision, not what had been taken in: when the decision does
        not reproduce the recorded setpoint, take in one more received datagram and decide
        again from the same planner state, until it does or nothing received is left
        (then the last try stands). Only where the log has the setpoint to check against.
        """
        first = dec
        while self.backlog and not same_setpoint(pending.msg, dec.setpoint):
            self._undo(dec)
            self._restore(saved)
            self._take_in(self._datagram_end(self.backlog[0].record))
            dec = self._decide_recorded(anchor, t)
        if dec is not first and same_setpoint(pending.msg, dec.setpoint):
            self.out.late_intake_decisions += 1
        return dec

    def _save(self) -> ControlSnapshot:
        """The planner's and the loop's memory between decisions, to decide again from."""
        return self.control.snapshot()

    def _restore(self, saved: ControlSnapshot) -> None:
        self.control.restore(saved)

    def _undo(self, dec: ReplayDecision) -> None:
        out = self.out
        assert out.decisions
        assert out.decisions[-1] is dec
        out.decisions.pop()
        out.by_reason[dec.reason] -= 1
        self.summary.decisions -= 1
        if Reason(dec.reason) in PLANNED_REASONS:
            out.planned_steps -= 1
            self.summary.planned_steps -= 1

    def _flush_pending(self) -> None:
        """A recorded setpoint without diagnostics: a decision without a position."""
        ev = self.pending
        self.pending = None
        if ev is None:
            return
        self._catch_up(None)
        dec = self._decide(ev.record, ev.t_us, max(self.now, self.handled_s), None, math.inf)
        self._compare(ev.msg, dec)

    def _foreign_setpoint(self, ev: Event, msg: MavMessage) -> None:
        """A setpoint from another controller (a GCS, a script): compared, not replayed."""
        self.out.recorded_setpoints += 1
        self.summary.recorded_setpoints += 1
        self.out.replaced_indices.add(ev.record)
        if self.current is not None and self.current.session == self.session.number:
            self._compare(msg, self.current)

    def _compare(self, recorded: MavMessage, dec: ReplayDecision) -> None:
        if int(recorded.type_mask) & _VELOCITY_IGNORE_BITS:
            return  # a position (or acceleration) target: no velocity to compare
        self.out.diff.add_setpoint(recorded, dec.setpoint)

    def _compare_gain(self, which: int, msg: MavMessage, dec: ReplayDecision) -> None:
        if dec.gains is None:
            return
        diff = self.out.diff
        if which == 0:
            diff.gains_compared += 1
            self._gain_ok = True
        diff.add_gain(which, float(msg.value), dec.gains[which])
        if _f32(dec.gains[which]) != float(msg.value):
            self._gain_ok = False
        if which == len(_GAIN_NAMES) - 1 and self._gain_ok:
            diff.gains_exact += 1

    # ------------------------------------------------------------------ obstacles
    def _obstacle_message(self, msg: MavMessage, t: float) -> None:
        """Into the store through the daemon's core; where the log has no local position
        or home, the GLOBAL_POSITION_INT state and origin place the obstacles."""
        self.out.obstacle_messages += 1
        position = None
        if self.global_state is not None:
            p = self.global_state.position_ned_m
            position = (float(p[0]), float(p[1]), float(p[2]))
        origin = self.global_origin[:3] if self.global_origin is not None else None
        update = self.core.take_obstacle(msg, t, fallback_position=position, fallback_origin=origin)
        if update is not None and update.obstacles.count:
            self.out.obstacles_parsed += update.obstacles.count
            self.out.obstacle_ids.update(update.obstacles.ids)


def _vec(x: float, y: float, z: float) -> FloatArray:
    return np.array((x, y, z), dtype=np.float64)


def _global_origin(session: Session) -> tuple[float, float, float, float, float, float] | None:
    """(lat, lon, alt AMSL, x, y, z): the first HOME_POSITION, else the first GPS fix."""
    vehicle = session.vehicle
    first_fix = None
    for ev in session.events:
        m = ev.msg
        if (m.get_srcSystem(), m.get_srcComponent()) != vehicle:
            continue
        mid = m.get_msgId()
        if mid == MSG_HOME_POSITION:
            return (
                int(m.latitude) * 1e-7,
                int(m.longitude) * 1e-7,
                int(m.altitude) * 1e-3,
                float(m.x),
                float(m.y),
                float(m.z),
            )
        if first_fix is None and mid == MSG_GLOBAL_POSITION_INT and (int(m.lat) or int(m.lon)):
            first_fix = (int(m.lat) * 1e-7, int(m.lon) * 1e-7, int(m.alt) * 1e-3, 0.0, 0.0, 0.0)
    return first_fix


def run_open_loop(timeline: Timeline, setup: ReplaySetup) -> ReplayResult:
    """Every session of ``timeline`` through the replayed companion (module notes)."""
    out = ReplayResult()
    for session in timeline.sessions:
        out.sessions.append(_SessionRun(setup, timeline, session, out).run())
    return out
