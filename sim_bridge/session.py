"""One SITL session (sans-IO): the scenario's world, the vehicle and an autopilot personality
behind one MAVLink codec per link.

Theory of operation
-------------------
``SitlSession`` owns everything that is simulated: the autopilot (:mod:`.autopilot`), the
quadrotor, the wind and the scenario's moving obstacles. It speaks bytes:
``receive(link, datagram)`` decodes with that link's codec (bad frames are counted per
link and dropped) and hands the messages to the autopilot; ``advance(t_s)`` moves
simulated time; ``outgoing()`` encodes what the autopilot queued into ``(link, frame)``
pairs (unsigned links by :class:`~companion.link.framing.FrameEncoder`, pymavlink's bytes at a
fraction of the cost, each message packed once however many links it goes to; signed
links by their codec, which owns the signing state). Frames for a link come from
``outgoing()`` only: it numbers them. The world's broadcasts go out from their sensors'
components (:meth:`~sim_bridge.broadcast.BroadcastConfig.components`), each with its own
sequence (and, on a signed link, its own signing codec), on the autopilot's system id.

The asyncio server (:mod:`sim_bridge.server`) only moves those bytes between
sockets and paces time, so a whole session runs in a unit test with no sockets at all.
The world's obstacles go out with the telemetry (OBSTACLE_DISTANCE, OBSTACLE_DISTANCE_3D,
ADSB_VEHICLE for moving transponders: :mod:`sim_bridge.broadcast`), and as MQTT payloads
that :meth:`take_payloads` hands to the server's publisher.

Lockstep bookkeeping lives here too, because it is about message content, not I/O: the
session remembers the ``time_boot_ms`` of the last LOCAL_POSITION_NED it sent on the
lockstep link, and :attr:`lockstep_answered` tells whether a message carrying a
``time_boot_ms`` at least that large (a SET_POSITION_TARGET_LOCAL_NED, a NAMED_VALUE_FLOAT,
...) has come back on it. Stamps from the simulated future are not answers.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Literal

from pydantic import Field

from companion.config import StrictModel
from companion.link.codec import MavlinkCodec, signing_timestamp_from_unix
from companion.link.framing import FrameEncoder
from companion.mission.models import BouncingMotion
from companion.mission.world import World
from sim_bridge.autopilot.ardupilot import ArduPilotPersonality
from sim_bridge.autopilot.core import Autopilot, Personality, SitlConfig
from sim_bridge.autopilot.px4 import Px4Personality
from sim_bridge.broadcast import BroadcastConfig, ObstacleBroadcaster
from sim_bridge.scenario import Scenario
from sim_bridge.vehicle.quadrotor import QuadrotorPlant
from sim_bridge.wind import build_wind

__all__ = ["LinkCounters", "PersonalityName", "SessionConfig", "SitlSession"]

PersonalityName = Literal["px4", "ardupilot"]

MSG_LOCAL_POSITION_NED = 32
#: the most positions a lockstep peer may have in flight (``lockstep_depth``)
MAX_LOCKSTEP_DEPTH = 4
#: 2015-01-01T00:00:00Z, the MAVLink signing epoch, as a Unix time
_SIGNING_EPOCH_UNIX = 1420070400.0


class SessionConfig(StrictModel):
    personality: PersonalityName = "px4"
    sitl: SitlConfig = SitlConfig()
    broadcast: BroadcastConfig = Field(
        default_factory=BroadcastConfig,
        description="the world's obstacles on MAVLink (each kind switchable) and for MQTT",
    )
    start_on_ground: bool = Field(
        True, description="boot landed below the path start (else airborne at the start)"
    )
    signing_key_hex: str | None = Field(
        None,
        min_length=64,
        max_length=64,
        pattern="^[0-9a-fA-F]{64}$",
        description="MAVLink 2 signing key, 32 bytes as hex",
    )
    signing_epoch_unix_s: float = Field(
        1.7e9,
        description="Unix time that simulated t = 0 maps to, for signing timestamps when no "
        "wall clock is injected (sans-IO use)",
    )


#: extra messages each frame (the world's broadcasts): (link or None for all, message)
ExtraTelemetry = Callable[[float, "SitlSession"], list[tuple[int | None, Any]]]


@dataclass(slots=True)
class LinkCounters:
    datagrams: int = 0
    messages_in: int = 0
    frames_out: int = 0


def _personality(name: PersonalityName) -> Callable[[Autopilot], Personality]:
    if name == "px4":
        return Px4Personality
    return ArduPilotPersonality


@dataclass(slots=True)
class _Lockstep:
    link: int | None = None
    depth: int = 1  # positions in flight: the one ``depth - 1`` before the last must be answered
    sent: deque[int] = field(default_factory=deque)  # time_boot_ms of the last ``depth`` sent
    answered_ms: int = -1  # largest time_boot_ms of a setpoint received on it
    engaged: bool = False  # a stamped setpoint has arrived at least once

    @property
    def sent_ms(self) -> int:
        """time_boot_ms of the last LOCAL_POSITION_NED sent on the link (-1: none yet)."""
        return self.sent[-1] if self.sent else -1

    @property
    def required_ms(self) -> int:
        """The stamp that must be answered before the next frame (-1: none yet)."""
        return self.sent[0] if len(self.sent) == self.depth else -1


@dataclass(slots=True)
class _Links:
    codecs: dict[int, MavlinkCodec] = field(default_factory=dict)
    counters: dict[int, LinkCounters] = field(default_factory=dict)
    # senders other than the autopilot's codec, by (link, component): frame encoders on
    # unsigned links, signing codecs (the world's sensors) on signed ones
    encoders: dict[tuple[int, int], FrameEncoder] = field(default_factory=dict)
    signers: dict[tuple[int, int], MavlinkCodec] = field(default_factory=dict)


class SitlSession:
    def __init__(
        self,
        scenario: Scenario,
        config: SessionConfig,
        *,
        n_links: int,
        lockstep_link: int | None = None,
        lockstep_depth: int = 1,
        extra_telemetry: ExtraTelemetry | None = None,
        signing_clock: Callable[[], float] | None = None,
    ) -> None:
        if n_links < 1:
            raise ValueError("a session needs at least one link")
        self.scenario = scenario
        self.config = config
        x0, y0, z0 = scenario.start_position()
        p0 = (x0, y0, 0.0) if config.start_on_ground else (x0, y0, z0)
        self.plant = QuadrotorPlant.from_config(None, initial_position_ned_m=p0, seed=scenario.seed)
        self._world = World(scenario.obstacles, scenario.workspace)
        # movers in closed form (lines, circles) are a function of time alone: the world is
        # evaluated when it is read, not every tick; bouncing ones are integrated in steps,
        # so their result depends on the steps taken: those are advanced every tick
        self._world_t = 0.0
        lazy = not any(isinstance(o.motion, BouncingMotion) for o in scenario.obstacles)
        self._lazy_world = lazy
        self._extra = extra_telemetry
        self.broadcaster = ObstacleBroadcaster.for_obstacles(
            scenario.obstacles, config=config.broadcast, home=config.sitl.home
        )
        self._payloads: list[bytes] = []
        # signing timestamps follow real time when the edge injects a clock (peers compare
        # them with their own), else the configured epoch plus simulated time
        self._signing_clock = signing_clock
        self.autopilot = Autopilot(
            config.sitl,
            self.plant,
            build_wind(scenario.wind, scenario.seed),
            _personality(config.personality),
            world_step=self._note_world_time if lazy else self._world.advance_to,
        )
        self._key = bytes.fromhex(config.signing_key_hex) if config.signing_key_hex else None
        self._links = _Links()
        #: message id -> the component it is sent from, when not the autopilot's
        self._components = config.broadcast.components()
        for i in range(n_links):
            codec = self._links.codecs[i] = self._sender_codec(i, config.sitl.component_id)
            self._links.counters[i] = LinkCounters()
            if self._key is not None:  # the autopilot signs with its link's own codec
                self._links.signers[i, config.sitl.component_id] = codec
            self.autopilot.link(i)  # every configured link streams telemetry from boot
        if not 1 <= lockstep_depth <= MAX_LOCKSTEP_DEPTH:
            raise ValueError(f"lockstep_depth must be in 1..{MAX_LOCKSTEP_DEPTH}")
        self._lock = _Lockstep(link=lockstep_link, depth=lockstep_depth)

    # ------------------------------------------------------------------ API
    @property
    def t_s(self) -> float:
        return self.autopilot.t_s

    @property
    def world(self) -> World:
        """The scenario's obstacles at the simulated time now."""
        world = self._world
        if self._lazy_world and world.t_s != self._world_t:
            world.advance_to(self._world_t)
        return world

    def _note_world_time(self, t_s: float) -> None:
        self._world_t = t_s

    def codec(self, link: int) -> MavlinkCodec:
        return self._links.codecs[link]

    def counters(self, link: int) -> LinkCounters:
        return self._links.counters[link]

    def receive(self, link: int, datagram: bytes) -> int:
        """Decode one datagram from ``link``; returns how many messages it carried."""
        c = self._links.counters[link]
        c.datagrams += 1
        msgs = self._links.codecs[link].receive_datagram(datagram)
        c.messages_in += len(msgs)
        for m in msgs:
            self.receive_message(link, m)
        return len(msgs)

    def receive_message(self, link: int, msg: Any) -> None:
        """A message already decoded by this link's codec (the transport's inbox)."""
        if link == self._lock.link:
            stamp = getattr(msg, "time_boot_ms", None)
            lock = self._lock
            if isinstance(stamp, int) and stamp <= self.autopilot.time_boot_ms:
                lock.answered_ms = max(lock.answered_ms, stamp)
                if lock.sent and stamp >= lock.sent[0]:
                    lock.engaged = True
        self.autopilot.receive(link, msg)

    def advance(self, t_s: float) -> None:
        self.autopilot.advance(t_s)

    def outgoing_messages(self) -> list[tuple[int, Any]]:
        """What the autopilot (and the world's broadcasts) queued, as (link, message)."""
        pairs = self.autopilot.drain()
        self._add_broadcasts(pairs)
        if self._extra is not None:
            self._add_extra(pairs, self._extra)
        return self._route(pairs)

    def _add_broadcasts(self, pairs: list[tuple[int, Any]]) -> None:
        """The world's broadcasts due now, to every link (their MQTT payload kept for
        :meth:`take_payloads`)."""
        ap = self.autopilot
        t_s = ap.t_s
        if self.broadcaster.idle_at(t_s):  # most frames: nothing due, world not read
            return
        st = ap.state
        cast = self.broadcaster.step(
            t_s, self.world.snapshot(), st.position_ned_m, st.quaternion_wxyz
        )
        if cast.messages:
            for lk in self._links.codecs:
                pairs.extend((lk, m) for m in cast.messages)
        if cast.payload is not None:
            self._payloads.append(cast.payload)

    def _add_extra(self, pairs: list[tuple[int, Any]], extra: ExtraTelemetry) -> None:
        """The injected extra telemetry (link None: to every link)."""
        for link, msg in extra(self.autopilot.t_s, self):
            if link is None:
                pairs.extend((lk, msg) for lk in self._links.codecs)
            else:
                pairs.append((link, msg))

    def _route(self, pairs: list[tuple[int, Any]]) -> list[tuple[int, Any]]:
        """The pairs whose link exists, counted; the positions sent on the lockstep link
        remembered (the last ``depth`` of them)."""
        lock = self._lock
        codecs = self._links.codecs
        counters = self._links.counters
        out: list[tuple[int, Any]] = []
        for link, msg in pairs:
            if link not in codecs:
                continue
            out.append((link, msg))
            counters[link].frames_out += 1
            if link == lock.link and msg.get_msgId() == MSG_LOCAL_POSITION_NED:
                lock.sent.append(int(msg.time_boot_ms))
                if len(lock.sent) > lock.depth:
                    lock.sent.popleft()
        return out

    def take_payloads(self) -> list[bytes]:
        """MQTT obstacle payloads built since the last call (the server publishes them)."""
        out, self._payloads = self._payloads, []
        return out

    def outgoing(self) -> list[tuple[int, bytes]]:
        """:meth:`outgoing_messages` encoded for each link: (link, frame)."""
        links = self._links
        encoders = links.encoders
        components = self._components
        own = self.config.sitl.component_id
        payloads: dict[int, bytes | None] = {}  # id(message) -> payload, packed once
        out: list[tuple[int, bytes]] = []
        for lk, m in self.outgoing_messages():
            sender = (lk, components.get(type(m).id, own))
            enc = encoders.get(sender)
            if enc is None:
                if self._key is not None:  # signed: the codec of that component
                    signer = links.signers.get(sender)
                    if signer is None:
                        signer = links.signers[sender] = self._sender_codec(*sender)
                    out.append((lk, signer.send(m)))
                    continue
                enc = encoders[sender] = FrameEncoder(
                    system_id=self.config.sitl.system_id, component_id=sender[1]
                )
            key = id(m)
            if key in payloads:
                payload = payloads[key]
            else:
                payload = payloads[key] = enc.payload(m)
            out.append((lk, enc.frame(m, payload)))
        return out

    @property
    def lockstep_engaged(self) -> bool:
        """A lockstep peer has answered a position with a stamped setpoint at least once."""
        return self._lock.engaged

    @property
    def lockstep_has_position(self) -> bool:
        """Has a LOCAL_POSITION_NED gone out on the lockstep link (something to answer)?"""
        return self._lock.sent_ms >= 0

    def engage_lockstep(self) -> None:
        """Wait for answers from the first frame on (the peer listens before we start)."""
        self._lock.engaged = True

    def disengage_lockstep(self) -> None:
        """The peer fell silent: pace by the clock until a stamped answer comes back."""
        self._lock.engaged = False

    @property
    def lockstep_depth(self) -> int:
        return self._lock.depth

    @property
    def lockstep_answered(self) -> bool:
        """The next frame may be computed: the position sent ``depth - 1`` positions before
        the last one on the lockstep link has been answered (or there is none yet)."""
        lock = self._lock
        required = lock.required_ms
        return required < 0 or lock.answered_ms >= required

    def _sender_codec(self, link: int, component_id: int) -> MavlinkCodec:
        key = self._key
        return MavlinkCodec(
            system_id=self.config.sitl.system_id,
            component_id=component_id,
            signing_key=key,
            signing_link_id=link,
            timestamp_source=(self._signing_time if key is not None else None),
        )

    def _signing_time(self) -> int:
        if self._signing_clock is not None:
            unix = self._signing_clock()
        else:
            unix = self.config.signing_epoch_unix_s + self.autopilot.t_s
        return signing_timestamp_from_unix(max(unix, _SIGNING_EPOCH_UNIX))

    def stats(self) -> dict[str, Any]:
        out: dict[str, Any] = {"t_s": round(self.t_s, 3)}
        for i, codec in self._links.codecs.items():
            c = self._links.counters[i]
            out[f"link{i}"] = {
                "datagrams": c.datagrams,
                "messages_in": c.messages_in,
                "frames_out": c.frames_out,
                "rx": codec.stats.as_dict(),
            }
        return out
