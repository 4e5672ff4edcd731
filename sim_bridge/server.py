"""The asyncio edge of sim-bridge: UDP links, pacing, lockstep, shutdown.

Theory of operation
-------------------
One :class:`~sim_bridge.session.SitlSession` (all simulation and MAVLink logic, sans-IO)
sits behind one :class:`~companion.io.udp.UdpLink` per endpoint. One ``TaskGroup`` runs the
pacing loop, which, like an autopilot's main loop, takes in everything the links queued,
advances simulated time by one frame of ``frame_s`` and sends what the session queued
(several frames per datagram), plus the MQTT publisher when one is configured. That edge
is a :class:`SitlServer`, one method per concern (intake, output, the pacing loop and its
two ways of holding a frame, shutdown, counters); :func:`serve` builds one and runs it.

Pacing:

* **real time** (default) and **``speed`` N**: frame k is computed when the wall clock
  reaches ``k * frame_s / N`` after start, so simulated time runs N times faster than the
  wall clock (a late frame is not skipped: the simulation catches up, frames never drop,
  and the links are read between the frames it catches up with);
* **lockstep**: simulated time advances only as fast as the companion answers. The
  handshake: every LOCAL_POSITION_NED carries ``time_boot_ms``; the companion answers each
  one with a message stamped with that ``time_boot_ms`` (normally the
  SET_POSITION_TARGET_LOCAL_NED it planned from that position; any message with a
  ``time_boot_ms`` field counts, e.g. a NAMED_VALUE_FLOAT, so a companion that is not
  commanding can still keep time). After each frame that sent a position on the lockstep
  link (the first endpoint) the loop waits until the answer is back, taking the
  companion's messages into the simulation in order up to the answer (later ones wait for
  the next frame), then advances at once, with no wall-clock sleep: a deterministic
  companion gives a bit-identical flight. With ``lockstep_depth`` 2 the wait is for the
  answer to the position before the last one: the next frame is computed while the
  companion plans (each setpoint then acts one frame later). A peer
  on a loopback ``udpout`` address may start later: before the first frame sim-bridge waits
  (up to ``lockstep_start_timeout_s``) until the peer's port is bound (read from the
  kernel's tables); a remote peer should listen before sim-bridge starts. The peer has
  ``lockstep_start_timeout_s`` to answer the first position. Whenever it falls silent for
  ``lockstep_timeout_s`` of wall time, the loop paces at ``speed`` instead, so a peer that
  does not take part (MAVSDK, a ground station) never stalls it, and a lockstep peer that
  answers again re-engages. While it waits, the loop reads the lockstep link's socket
  itself (polling it for up to ``lockstep_spin_us``, then ``select`` in slices of at most
  20 ms, through the link's own receive path), not through the event loop: a round trip
  through the selector, the reader callback and the inbox future costs more than a frame
  of simulation. Every frame still gives the event loop one turn, so the MQTT publisher,
  the other links and a stop request are served as before; a frame whose MQTT payload is
  due while the previous one is still unpublished waits for the publisher (at most
  ``_PUBLISH_WAIT_S``, while connected), so no payload is replaced unsent.

The session encodes the frames (:meth:`~sim_bridge.session.SitlSession.outgoing`); the
links only batch them into datagrams (:meth:`_SimUdpLink.send_frames_nowait`).

Stopping: ``stop`` (an Event the CLI sets on SIGINT/SIGTERM), or ``duration_s`` of
simulated time; both end every task cleanly and close the sockets.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import ipaddress
import logging
import select
import socket
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from pydantic import Field

from companion.config import StrictModel
from companion.io import Direction, LinkClosedError
from companion.io.busypoll import recv_polling
from companion.io.udp import UdpLink, udp_port_bound
from companion.link.endpoints import Endpoint, EndpointKind
from sim_bridge.io.mqtt import MqttPublisher, MqttPublisherConfig
from sim_bridge.scenario import Scenario
from sim_bridge.session import MAX_LOCKSTEP_DEPTH, SessionConfig, SitlSession

__all__ = ["ServerConfig", "ServerStats", "SitlServer", "serve"]

logger = logging.getLogger(__name__)

#: longest a lockstep wait blocks the thread before the event loop gets a turn (signals,
#: the MQTT publisher, the other links), wall s
_BLOCK_SLICE_S = 0.02
#: longest a lockstep frame waits for the MQTT publisher to take the previous payload, s
_PUBLISH_WAIT_S = 0.05
#: how often lockstep checks, before its first frame, whether a loopback peer listens, s
_PEER_POLL_S = 0.005


def _loopback_peer_missing(ep: Endpoint) -> bool:
    """True when ``ep`` sends to a loopback address where no UDP socket is bound yet
    (:func:`~companion.io.udp.udp_port_bound`, read from the kernel's tables, so the peer's
    own bind is never disturbed). False for any other endpoint: a peer elsewhere cannot be
    seen, and is expected to listen already."""
    if ep.kind is not EndpointKind.UDPOUT:
        return False
    host, port = ep.address
    try:
        loopback = ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False
    return loopback and udp_port_bound(host, port) is False


class _SimUdpLink(UdpLink):
    """A :class:`UdpLink` that sends frames already encoded (:meth:`SitlSession.outgoing`)
    and whose socket the lockstep loop can also read synchronously.

    Lockstep is a ping-pong with one peer: nothing else is due while the loop waits for its
    answer, and a round trip through the event loop (selector, reader callback, inbox
    future, task wake-up) costs more than the simulation step. :meth:`pump` blocks in
    ``select`` on the socket (at most ``timeout_s``) and hands every waiting datagram to the
    link's own receive path, exactly as the event loop's reader would (same counters, same
    peer learning, same inbox), so :meth:`drain` then returns them in arrival order.
    """

    _pump_sock: socket.socket | None = None

    async def _open(self) -> None:
        await super()._open()
        transport = self._transport
        assert transport is not None
        # a second handle on the same socket (non-blocking, as the loop's): asyncio's
        # transport exposes only a restricted wrapper, whose dup() is a real socket
        self._pump_sock = transport.get_extra_info("socket").dup()

    def _shutdown(self) -> None:
        sock, self._pump_sock = self._pump_sock, None
        if sock is not None:
            sock.close()
        super()._shutdown()

    def pump(self, timeout_s: float, spin_s: float = 0.0) -> int:
        """Take in one datagram, waiting up to ``timeout_s`` (blocking) for it; 0 if none.

        One per call, as the event loop's reader does. For the first ``spin_s`` of the wait
        the socket is polled without blocking (a busy wait, bounded), and only then does
        the thread sleep in ``select``: a peer that answers within the spin is heard
        without the wake-up of a sleeping process, which on a virtual machine costs about
        as much as a frame of simulation (measured: a loopback ping-pong takes 70 us with
        blocking reads, 6 us with spinning ones).
        """
        sock = self._pump_sock
        if sock is None:
            raise LinkClosedError(self.name)
        try:
            try:
                data, addr = sock.recvfrom(65535)
            except BlockingIOError:
                if timeout_s <= 0.0:
                    return 0
                got = recv_polling(sock, min(spin_s, timeout_s)) if spin_s > 0.0 else None
                if got is None:
                    if not select.select((sock,), (), (), timeout_s)[0]:
                        return 0
                    got = sock.recvfrom(65535)
                data, addr = got
        except (BlockingIOError, InterruptedError):
            return 0
        except OSError as exc:
            self._on_os_error(exc)
            return 0
        self._on_datagram(data, addr)
        return 1

    def send_frames_nowait(self, frames: list[bytes], max_write: int = 1400) -> int:
        """:meth:`send_batch_nowait` for frames the session has encoded (and numbered)."""
        if not self.is_open:
            raise LinkClosedError(self.name, self.error)
        if not frames:
            return 0
        stats = self.stats
        if not self._can_send():
            stats.tx_dropped += len(frames)
            return 0
        hook = self.raw_hook
        sent = 0
        start = 0
        size = 0
        n = len(frames)
        for j in range(n + 1):
            flen = len(frames[j]) if j < n else 0
            if j > start and (j == n or size + flen > max_write):
                chunk = frames[start:j]
                if self._write(b"".join(chunk)):
                    sent += len(chunk)
                    stats.tx_frames += len(chunk)
                    stats.tx_bytes += size
                    if hook is not None:
                        for f in chunk:
                            hook(Direction.OUT, f)
                else:
                    stats.tx_dropped += len(chunk)
                start, size = j, 0
            size += flen
        return sent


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
    lockstep_depth: int = Field(
        1,
        ge=1,
        le=MAX_LOCKSTEP_DEPTH,
        description="positions the peer may have in flight: 1 waits for the answer to each "
        "position before the next frame; 2 computes the next frame while the peer plans, "
        "with the answer it gave one position earlier (one frame more of link delay)",
    )
    lockstep_spin_us: float = Field(
        1000.0,
        ge=0,
        le=20_000,
        description="how long a lockstep wait polls the socket before it sleeps, wall us "
        "(0: sleep at once; spinning saves the wake-up of a sleeping process per frame)",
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
    lockstep_wait_s: float = 0.0  # wall time spent waiting for the peer's answers
    sim_s: float = 0.0
    session: dict[str, Any] = field(default_factory=dict)  # per-link counters at the end
    mqtt: dict[str, Any] = field(default_factory=dict)  # publisher counters at the end


def _session_config(config: ServerConfig) -> SessionConfig:
    """The session's config, with the MQTT payloads switched off when there is no broker
    (the JSON payloads nobody will publish are not built)."""
    session_cfg = config.session
    if config.mqtt is None and session_cfg.broadcast.mqtt.enabled:
        cast = session_cfg.broadcast
        session_cfg = session_cfg.model_copy(
            update={
                "broadcast": cast.model_copy(
                    update={"mqtt": cast.mqtt.model_copy(update={"enabled": False})}
                )
            }
        )
    return session_cfg


class SitlServer:
    """sim-bridge's asyncio edge: one session behind one UDP link per endpoint (see the
    module notes). Built with everything it needs (no I/O in the constructor); :meth:`run`
    opens the links, serves until ``stop`` is set or ``duration_s`` of simulated time has
    passed, closes everything and returns the :class:`ServerStats`. A server runs once: its
    links are closed and its simulated time has moved on when :meth:`run` returns.

    ``on_ready`` receives the local (host, port) of every link once they are open.
    ``session`` replaces the session the server would build from ``scenario`` and
    ``config`` (it must have one link per endpoint, the lockstep link first).
    """

    def __init__(
        self,
        scenario: Scenario,
        config: ServerConfig,
        *,
        stop: asyncio.Event | None = None,
        on_ready: Callable[[list[tuple[str, int]]], None] | None = None,
        session: SitlSession | None = None,
    ) -> None:
        self._config = config
        self._endpoints = config.parsed_endpoints()
        self._session = session or SitlSession(
            scenario,
            _session_config(config),
            n_links=len(self._endpoints),
            lockstep_link=0,
            lockstep_depth=config.lockstep_depth,
            signing_clock=time.time,  # signing timestamps are compared with the peers' clocks
        )
        self._stop = stop or asyncio.Event()
        self._on_ready = on_ready
        self.stats = ServerStats()
        sess = self._session
        self._links = [
            _SimUdpLink(endpoint=ep, codec=sess.codec(i), name=f"link{i}", queue_size=5000)
            for i, ep in enumerate(self._endpoints)
        ]
        self._publisher = MqttPublisher(config=config.mqtt) if config.mqtt is not None else None
        self._publisher_task: asyncio.Task[None] | None = None
        self._spin_s = config.lockstep_spin_us * 1e-6
        self._held: deque[Any] = deque()  # the lockstep link's messages after the answer
        self._first_wait = True  # the first lockstep wait has the start timeout
        # the pacing clock: simulated time sim0 was reached at wall time wall0 (loop time)
        self._wall0 = 0.0
        self._sim0 = 0.0
        self._ran = False

    async def run(self) -> ServerStats:
        """Open the links, serve until stopped, close everything; the counters at the end."""
        if self._ran:
            raise RuntimeError("a SitlServer runs once")
        self._ran = True
        async with contextlib.AsyncExitStack() as stack:
            for link in self._links:
                await stack.enter_async_context(link)
            if self._on_ready is not None:
                self._on_ready([lk.local_address for lk in self._links])
            async with asyncio.TaskGroup() as tg:
                tg.create_task(self._pace(), name="sim-bridge pace")
                if self._publisher is not None:
                    self._publisher_task = tg.create_task(
                        self._publisher.run(), name="sim-bridge mqtt"
                    )
                tg.create_task(self._watch_stop(), name="sim-bridge stop")
        if self._publisher is not None:
            pub = dataclasses.asdict(self._publisher.stats)
            self.stats.mqtt = {k: v for k, v in pub.items() if isinstance(v, int | bool)}
        return self.stats

    # -- intake: the links' messages into the session ---------------------------------------

    def _take_lockstep(self, msgs: list[Any]) -> None:
        """The lockstep link's messages, in order, up to the one that answers what the
        next frame waits for; later ones wait for the frame after (see the notes)."""
        held = self._held
        sess = self._session
        held.extend(msgs)
        if sess.lockstep_engaged and sess.lockstep_has_position:
            while held and not sess.lockstep_answered:
                sess.receive_message(0, held.popleft())
        else:  # pacing by the clock (no position out yet, or the peer fell silent)
            while held:
                sess.receive_message(0, held.popleft())

    def _take_in(self) -> None:
        """What the links have queued goes into the simulation, in arrival order (the
        lockstep link's up to the awaited answer)."""
        sess = self._session
        for i, link in enumerate(self._links):
            if i == 0:
                self._take_lockstep(link.drain())
                continue
            for msg in link.drain():
                sess.receive_message(i, msg)

    # -- output: the session's frames to the links, its payloads to the publisher -----------

    def _flush(self) -> None:
        per_link: dict[int, list[bytes]] = {}
        for i, frame in self._session.outgoing():
            per_link.setdefault(i, []).append(frame)
        for i, frames in per_link.items():
            self._links[i].send_frames_nowait(frames)

    async def _offer_payloads(self) -> None:
        """The MQTT payloads of the frame to the publisher (a latest-value slot). In
        lockstep, a payload still unpublished when the next one is due holds the frame
        (up to ``_PUBLISH_WAIT_S``, while the broker is connected): simulated time does
        not outrun the publisher, so no payload is replaced unsent however fast the
        frames go."""
        payloads = self._session.take_payloads()
        publisher = self._publisher
        if publisher is None:
            return
        for payload in payloads:
            if self._config.lockstep and publisher.pending and publisher.stats.connected:
                with contextlib.suppress(TimeoutError):
                    await asyncio.wait_for(
                        publisher.wait_until(lambda _s: not publisher.pending),
                        _PUBLISH_WAIT_S,
                    )
            publisher.offer(payload)

    # -- pacing -------------------------------------------------------------------------------

    async def _wait_for_peer(self) -> bool:
        """Lockstep: a peer on this machine that is not listening yet would lose the first
        position (and the lockstep wait for its answer): start when it listens, or after
        ``lockstep_start_timeout_s``. False when stopped meanwhile."""
        loop = asyncio.get_running_loop()
        stop = self._stop
        deadline = loop.time() + self._config.lockstep_start_timeout_s
        while _loopback_peer_missing(self._endpoints[0]) and loop.time() < deadline:
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(stop.wait(), _PEER_POLL_S)
            if stop.is_set():
                return False
        return True

    def _restart_clock(self) -> None:
        """Pace by the clock from here: the next frame is due one frame after now."""
        self._wall0 = asyncio.get_running_loop().time()
        self._sim0 = self._session.t_s

    def _finished(self) -> bool:
        """``duration_s`` of simulated time has passed."""
        duration_s = self._config.duration_s
        return duration_s is not None and self._session.t_s >= duration_s - 1e-9

    def _lockstep_due(self) -> bool:
        """The next frame waits for the peer's answer: lockstep needs a position to answer,
        so an autopilot that streams nothing until asked (ArduPilot) is paced by the clock
        until it does, and so is a peer that fell silent until it answers again."""
        sess = self._session
        return self._config.lockstep and sess.lockstep_engaged and sess.lockstep_has_position

    async def _wait_answer(self, timeout_s: float) -> bool:
        """Wait (wall time) until the last position sent on the lockstep link is answered.

        The socket is read synchronously (:meth:`_SimUdpLink.pump`) in slices of at
        most ``_BLOCK_SLICE_S``; between slices the event loop runs, so a stop request,
        the MQTT publisher and the other links are served while a peer is slow.
        """
        sess = self._session
        stop = self._stop
        lock_link = self._links[0]
        spin_s = self._spin_s
        deadline = time.monotonic() + timeout_s
        self._take_in()
        while not sess.lockstep_answered:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                return False
            if lock_link.pump(min(remaining, _BLOCK_SLICE_S), spin_s):
                self._take_lockstep(lock_link.drain())  # only it has been read since take_in
            else:
                await asyncio.sleep(0)
                if stop.is_set():
                    return False
                self._take_in()
        return True

    async def _step_lockstep(self) -> bool:
        """Hold the frame until the peer answers (False: stopped meanwhile). A peer silent
        for the timeout (the start timeout for the first answer) is left behind: the loop
        paces by the clock until it answers again."""
        cfg = self._config
        stats = self.stats
        limit = cfg.lockstep_start_timeout_s if self._first_wait else cfg.lockstep_timeout_s
        self._first_wait = False
        w0 = time.perf_counter()
        answered = await self._wait_answer(limit)
        stats.lockstep_wait_s += time.perf_counter() - w0
        if not answered:
            if self._stop.is_set():
                return False
            stats.lockstep_timeouts += 1
            self._session.disengage_lockstep()
            self._restart_clock()
        else:
            stats.lockstep_frames += 1
            self._restart_clock()
            # the event loop's turn (signals, MQTT, the other links): the answer was read
            # without it
            await asyncio.sleep(0)
        return True

    async def _step_clock(self) -> bool:
        """Hold the frame until the wall clock reaches it (False: stopped meanwhile)."""
        cfg = self._config
        stop = self._stop
        loop = asyncio.get_running_loop()
        due = self._wall0 + (self._session.t_s + cfg.frame_s - self._sim0) / cfg.speed
        delay = due - loop.time()
        if delay > 0:
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(stop.wait(), delay)
            return not stop.is_set()
        # catching up (the process was starved): still the event loop's turn every frame,
        # so what arrived meanwhile is read as the frames go, as PX4's MAVLink thread would
        # go on reading; else a stall of 1 s of simulated time would look like a silent
        # peer (PX4's offboard loss) though its setpoints kept coming
        await asyncio.sleep(0)
        return True

    def _frame(self) -> None:
        """One frame: take in what arrived, advance ``frame_s``, send the frames it queued
        (its MQTT payloads go to the publisher after: :meth:`_offer_payloads`)."""
        sess = self._session
        self._take_in()
        sess.advance(sess.t_s + self._config.frame_s)
        self.stats.frames += 1
        self._flush()

    async def _pace(self) -> None:
        """The pacing loop (see the module notes); it sets ``stop`` when it ends."""
        cfg = self._config
        stop = self._stop
        if cfg.lockstep and not await self._wait_for_peer():
            return
        self._restart_clock()
        t0 = time.perf_counter()
        if cfg.lockstep:
            self._session.engage_lockstep()
        self._flush()
        try:
            while not stop.is_set() and not self._finished():
                if self._lockstep_due():
                    go = await self._step_lockstep()
                else:
                    go = await self._step_clock()
                if not go:
                    break
                self._frame()
                await self._offer_payloads()
        except LinkClosedError:
            pass  # stopping: the links were closed under a wait
        finally:
            self._record_end(t0)
            stop.set()

    # -- shutdown and counters ----------------------------------------------------------------

    def _record_end(self, t0: float) -> None:
        """The counters at the end of the pacing loop (which started at ``t0``, perf s)."""
        stats = self.stats
        sess = self._session
        stats.wall_s = time.perf_counter() - t0
        stats.sim_s = sess.t_s
        stats.session = sess.stats()

    async def _watch_stop(self) -> None:
        """On ``stop``: close the links (which ends a wait on them) and the publisher."""
        await self._stop.wait()
        for link in self._links:
            await link.aclose()
        if self._publisher_task is not None:
            self._publisher_task.cancel()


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
    (A :class:`SitlServer` built and run once.)
    """
    server = SitlServer(scenario, config, stop=stop, on_ready=on_ready, session=session)
    return await server.run()
