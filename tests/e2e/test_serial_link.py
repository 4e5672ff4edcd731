"""The daemon over a serial UART, end to end: ``serial:/dev/pts/N:921600`` on a pty pair.

The companion (its own process, ``companion run``) opens the pty's slave side as its UART.
The test holds the master side and bridges it to sim-bridge's UDP link the way a
MAVProxy-style router would: the byte stream from the companion is cut back into whole
MAVLink frames (a UART delivers any split; sim-bridge's UDP reader takes whole frames per
datagram), and every datagram from sim-bridge is written to the master as it came.
sim-bridge runs in lockstep, so the flight's pace is set by the answers that come back
through the serial line. Checked: HEARTBEAT discovery, telemetry in, setpoints out, and
the vehicle flown in OFFBOARD, with line noise (random bytes, frames with a broken CRC)
between the vehicle's frames all along: counted by the companion, no real frame lost to it.

A pty does not pace bytes at the baud rate (termios keeps the value, the kernel ignores
it), so this checks the framing, the raw mode and the event-loop plumbing, not bandwidth.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import os
import random
import time
import tty
from pathlib import Path
from typing import Any

import pytest

from companion.link.codec import MavlinkCodec
from tests.e2e.harness import (
    HOST,
    PX4_OFFBOARD,
    finish_sim_bridge,
    is_brake,
    read_tlog,
    reaped,
    start_companion,
    start_sim_bridge,
    stop_process,
    wait_for,
    write_companion_toml,
)


class _Udp(asyncio.DatagramProtocol):
    def __init__(self, bridge: PtyUdpBridge) -> None:
        self.bridge = bridge

    def datagram_received(self, data: bytes, addr: Any) -> None:
        self.bridge.from_udp(data, addr)

    def error_received(self, exc: Exception) -> None:
        pass


class PtyUdpBridge:
    """pty master <-> one UDP socket that sim-bridge sends to (``udpout`` to :attr:`port`)."""

    def __init__(self) -> None:
        self.master, self.slave = os.openpty()
        tty.setraw(self.slave)  # no echo before the companion configures the line itself
        os.set_blocking(self.master, False)
        self.path = os.ttyname(self.slave)
        self.codec = MavlinkCodec(system_id=252, component_id=1)
        self.up: dict[str, int] = {}  # companion -> vehicle, by message name
        self.vehicle_modes: list[int] = []
        self._down_codec = MavlinkCodec(system_id=251, component_id=1)
        self._sim: Any = None
        self._udp: asyncio.DatagramTransport | None = None
        self._txbuf = bytearray()
        self._loop: asyncio.AbstractEventLoop | None = None
        self.port = 0
        self.noise = False
        self.noise_injected = 0
        self._datagrams = 0
        self._rng = random.Random(3)

    async def __aenter__(self) -> PtyUdpBridge:  # noqa: PYI034
        self._loop = asyncio.get_running_loop()
        self._udp, _ = await self._loop.create_datagram_endpoint(
            lambda: _Udp(self), local_addr=(HOST, 0)
        )
        self.port = int(self._udp.get_extra_info("sockname")[1])
        self._loop.add_reader(self.master, self._from_pty)
        return self

    async def __aexit__(self, *exc: object) -> None:
        self.unplug()
        if self._udp is not None:
            self._udp.close()

    def unplug(self) -> None:
        """Close both sides of the pty: to the companion, its UART is gone."""
        if self.master < 0:
            return
        assert self._loop is not None
        self._loop.remove_reader(self.master)
        self._loop.remove_writer(self.master)
        os.close(self.master)
        os.close(self.slave)
        self.master = self.slave = -1
        self._txbuf.clear()

    def plug(self) -> None:
        """A new pty pair (a new device node, as after a USB adapter re-enumerates)."""
        assert self._loop is not None
        self.master, self.slave = os.openpty()
        tty.setraw(self.slave)
        os.set_blocking(self.master, False)
        self.path = os.ttyname(self.slave)
        self.codec = MavlinkCodec(system_id=252, component_id=1)
        self.up = {}
        self._loop.add_reader(self.master, self._from_pty)

    def _from_pty(self) -> None:
        try:
            data = os.read(self.master, 65536)
        except (BlockingIOError, OSError):
            return
        msgs = self.codec.receive_data(data)
        for m in msgs:
            self.up[m.get_type()] = self.up.get(m.get_type(), 0) + 1
        if msgs and self._sim is not None and self._udp is not None:
            self._udp.sendto(b"".join(bytes(m.get_msgbuf()) for m in msgs), self._sim)

    def from_udp(self, data: bytes, addr: Any) -> None:
        self._sim = addr
        if self.master < 0:
            return  # unplugged: the bytes go nowhere
        msgs = self._down_codec.receive_datagram(data)
        for m in msgs:
            if m.get_type() == "HEARTBEAT" and m.get_srcComponent() == 1:
                self.vehicle_modes.append(int(m.custom_mode))
        self._datagrams += 1
        if self.noise and msgs and self._datagrams % 10 == 0:
            # line noise before this datagram's frames: random bytes with a stray start byte
            # (a false header claiming a length that runs into the real frames), and a frame
            # whose CRC broke on the way; the real frames after them must still get through
            # at once (in lockstep the vehicle waits on the position among them)
            junk = bytes(b for b in self._rng.randbytes(40) if b not in (0xFD, 0xFE))
            junk = junk[:20] + bytes((0xFD, 0xF0, 0x00)) + junk[20:]
            bad = bytearray(msgs[0].get_msgbuf())
            bad[-2] ^= 0xFF
            data = junk + bytes(bad) + data
            self.noise_injected += 1
        if self._txbuf:
            self._txbuf += data
            return
        try:
            n = os.write(self.master, data)
        except BlockingIOError:
            n = 0
        if n < len(data):
            self._txbuf += data[n:]
            assert self._loop is not None
            self._loop.add_writer(self.master, self._drain)

    def _drain(self) -> None:
        try:
            n = os.write(self.master, self._txbuf)
        except BlockingIOError:
            return
        del self._txbuf[:n]
        if not self._txbuf:
            assert self._loop is not None
            self._loop.remove_writer(self.master)


async def test_companion_flies_over_a_serial_pty(tmp_path):
    tlog = tmp_path / "flight.tlog"
    log = tmp_path / "companion.log"
    async with PtyUdpBridge() as bridge:
        cfg = write_companion_toml(
            tmp_path / "companion.toml", endpoint=f"serial:{bridge.path}:921600", tlog=tlog
        )
        comp = start_companion(cfg, log)
        with reaped(comp):
            # the daemon has the line once its HEARTBEAT comes out of the master side
            await wait_for(lambda: bridge.up.get("HEARTBEAT", 0) > 0, 20, "companion HEARTBEAT")
            bridge.noise = True
            t0 = time.monotonic()
            sim = start_sim_bridge(
                f"udpout:127.0.0.1:{bridge.port}",
                log=tmp_path / "sim_bridge.log",
                lockstep=True,
                duration_s=50.0,
            )
            with reaped(sim):
                stats = await asyncio.to_thread(finish_sim_bridge, sim, 60)
            wall = time.monotonic() - t0
            code = stop_process(comp)
    text = log.read_text()
    assert code == 0, text[-3000:]
    assert "px4 autopilot found" in text  # HEARTBEAT discovery over the UART
    assert "text='engaged'" in text
    # setpoints went out through the serial line and drove the lockstep
    assert bridge.up.get("SET_POSITION_TARGET_LOCAL_NED", 0) > 500
    assert bridge.up.get("SET_MESSAGE_INTERVAL", 0) + bridge.up.get("COMMAND_LONG", 0) > 0
    assert bridge.codec.stats.bad_crc == 0
    assert bridge.codec.stats.garbage_bytes == 0
    assert stats["lockstep_frames"] > 1000
    assert stats["lockstep_timeouts"] == 0  # no position lost to the noise
    assert PX4_OFFBOARD in bridge.vehicle_modes
    with contextlib.suppress(KeyError):
        print(f"serial: {stats['frames']} frames in {wall:.1f} s wall")
    # telemetry in and setpoints out, as the companion recorded them
    # the noise was seen, counted and skipped by the companion's stream parser
    assert bridge.noise_injected > 200
    rx_counters = json.loads(text.split("counters: ", 1)[1].splitlines()[0])["mavlink_rx"]
    # each burst: ~40 random bytes, the false header and the broken frame; the parser
    # resynced past them (as garbage: it found the next good frame inside the false claim)
    assert rx_counters["garbage_bytes"] + 12 * rx_counters["bad_crc"] >= 40 * bridge.noise_injected
    records, st, undecoded = read_tlog(tlog)
    assert st.bad_records == 0
    assert undecoded == 0
    rx = [r.msg for r in records if not r.sent]
    tx = [r.msg for r in records if r.sent]
    assert sum(m.get_type() == "LOCAL_POSITION_NED" for m in rx) > 1000
    assert any(m.get_type() == "HEARTBEAT" and m.get_srcComponent() == 1 for m in rx)
    moving = [m for m in tx if m.get_type() == "SET_POSITION_TARGET_LOCAL_NED" and not is_brake(m)]
    assert len(moving) > 500
    assert max(m.vx for m in moving) > 2.0  # along the crossing path, +x


def _point(link: Path, target: str) -> None:
    tmp = link.with_suffix(".new")
    tmp.unlink(missing_ok=True)
    tmp.symlink_to(target)
    tmp.replace(link)  # atomic, as udev updates /dev/serial/by-id


@pytest.mark.slow
async def test_the_uart_goes_away_mid_flight_and_comes_back(tmp_path):
    """The serial device disappears mid-flight and a new one appears under the same name
    (a symlink, as /dev/serial/by-id/... is): the daemon does not crash, reopens it with
    back-off, and takes telemetry again; it does not take the vehicle back by itself."""
    tlog = tmp_path / "flight.tlog"
    log = tmp_path / "companion.log"
    dev = tmp_path / "ttyFC"
    async with PtyUdpBridge() as bridge:
        _point(dev, bridge.path)
        cfg = write_companion_toml(
            tmp_path / "companion.toml", endpoint=f"serial:{dev}:921600", tlog=tlog
        )
        comp = start_companion(cfg, log)
        with reaped(comp):
            await wait_for(lambda: bridge.up.get("HEARTBEAT", 0) > 0, 20, "companion HEARTBEAT")
            sim = start_sim_bridge(
                f"udpout:127.0.0.1:{bridge.port}", log=tmp_path / "sim_bridge.log", speed=4.0
            )
            with reaped(sim):
                await wait_for(
                    lambda: bool(bridge.vehicle_modes) and bridge.vehicle_modes[-1] == PX4_OFFBOARD,
                    40,
                    "OFFBOARD",
                )
                await asyncio.sleep(1.0)
                bridge.unplug()
                t_unplug = time.time()
                dev.unlink()
                await asyncio.sleep(1.5)
                bridge.plug()
                _point(dev, bridge.path)
                t_plug = time.time()
                await wait_for(
                    lambda: bridge.up.get("HEARTBEAT", 0) > 0, 10, "HEARTBEAT on the new device"
                )
                t_back = time.time()
                await asyncio.sleep(2.0)
                alive = comp.poll() is None
                stop_process(sim)
            code = stop_process(comp)
    text = log.read_text()
    print(f"uart: unplugged {t_plug - t_unplug:.1f} s, reopened {t_back - t_plug:.2f} s after")
    assert alive, text[-3000:]
    assert code == 0, text[-3000:]
    assert "Traceback" not in text
    assert "lost" in text
    assert "reopened" in text
    assert t_back - t_plug < 6.0  # the back-off tops out at 5 s
    records, st, _ = read_tlog(tlog)
    assert st.bad_records == 0
    rx_after = [r for r in records if not r.sent and r.wall_s > t_back]
    assert sum(r.msg.get_type() == "LOCAL_POSITION_NED" for r in rx_after) > 50
    counters = json.loads(text.split("counters: ", 1)[1].splitlines()[0])
    assert counters["service"]["link_losses"] == 1
    # PX4 lost its setpoints meanwhile and failed over to RTL; the companion holds (it saw
    # the HEARTBEAT go silent, or the mode change when it came back) and leaves the vehicle
    # to the pilot: PX4 keep-alive brakes only, no mode request of its own
    assert "EngageState.HELD" in text
    held_at = min(
        r.wall_s
        for r in rx_after
        if r.msg.get_type() == "HEARTBEAT" and r.msg.custom_mode != PX4_OFFBOARD
    )
    late = [
        r.msg
        for r in records
        if r.sent
        and r.msg.get_type() == "SET_POSITION_TARGET_LOCAL_NED"
        and r.wall_s > held_at + 0.1
    ]
    assert late
    assert all(is_brake(m) for m in late)
