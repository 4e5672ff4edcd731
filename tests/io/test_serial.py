"""Serial transport over a pseudo-terminal pair: the link opens the slave side, the test
reads and writes raw MAVLink bytes on the master side."""

from __future__ import annotations

import asyncio
import contextlib
import fcntl
import os
import struct
import termios
from collections.abc import Iterator

import pytest

from companion.io import LinkClosedError, TransportError
from companion.io.serial import SerialLink
from companion.link.codec import LocalProtocolError, MavlinkCodec, build_message
from companion.link.endpoints import EndpointError

TIMEOUT_S = 5.0


def codec(system_id: int = 255) -> MavlinkCodec:
    return MavlinkCodec(system_id=system_id, component_id=1)


def heartbeat(custom_mode: int = 0):
    return build_message("HEARTBEAT", type=2, autopilot=3, base_mode=0,
                         custom_mode=custom_mode, system_status=4, mavlink_version=3)  # fmt: skip


def awkward():
    """A frame full of bytes a cooked tty would eat or rewrite.

    XON ^Q, ^C, LF, CR (time_boot_ms), XOFF ^S (ind), DEL, ^\\ (QUIT), ^U (KILL) (value).
    """
    value = struct.unpack("<f", bytes([0x7F, 0x1C, 0x15, 0x3F]))[0]
    return build_message("DEBUG", time_boot_ms=0x0D0A0311, ind=0x13, value=value)


class Pty:
    def __init__(self) -> None:
        self.master, self._slave = os.openpty()
        self.path = os.ttyname(self._slave)
        os.set_blocking(self.master, False)

    def write(self, data: bytes) -> None:
        os.write(self.master, data)

    def close_master(self) -> None:
        if self.master >= 0:
            os.close(self.master)
            self.master = -1

    def close(self) -> None:
        self.close_master()
        with contextlib.suppress(OSError):
            os.close(self._slave)

    async def read_frames(self, count: int) -> bytes:
        """Read from the master until ``count`` whole frames have arrived."""
        loop = asyncio.get_running_loop()
        buf = bytearray()
        decoder = codec(9)
        got: list[object] = []
        done = loop.create_future()

        def on_readable() -> None:
            chunk = os.read(self.master, 4096)
            buf.extend(chunk)
            got.extend(decoder.receive_data(chunk))
            if len(got) >= count and not done.done():
                done.set_result(None)

        loop.add_reader(self.master, on_readable)
        try:
            await asyncio.wait_for(done, TIMEOUT_S)
        finally:
            loop.remove_reader(self.master)
        return bytes(buf)


@pytest.fixture
def pty() -> Iterator[Pty]:
    p = Pty()
    yield p
    p.close()


def link_for(pty: Pty, **kw) -> SerialLink:
    return SerialLink(endpoint=f"serial:{pty.path}:921600", codec=codec(1), **kw)


class ObservedSerialLink(SerialLink):
    """Sets ``read_done`` after each read from the device, so a test can wait for it."""

    def __init__(self, **kw) -> None:
        super().__init__(**kw)
        self.read_done = asyncio.Event()

    def _on_readable(self) -> None:
        super()._on_readable()
        self.read_done.set()


async def test_receives_frames_written_to_the_line(pty):
    src = codec(42)
    async with link_for(pty) as link:
        pty.write(src.send(heartbeat(1)) + src.send(heartbeat(2)))
        first = await asyncio.wait_for(link.receive(), TIMEOUT_S)
        second = await asyncio.wait_for(link.receive(), TIMEOUT_S)
    assert (first.custom_mode, second.custom_mode) == (1, 2)
    assert first.get_srcSystem() == 42


async def test_byte_at_a_time_delivery(pty):
    src = codec(42)
    data = src.send(heartbeat(7)) + src.send(awkward())
    link = ObservedSerialLink(endpoint=f"serial:{pty.path}:921600", codec=codec(1))
    async with link:
        for byte in data:
            link.read_done.clear()
            pty.write(bytes([byte]))
            await asyncio.wait_for(link.read_done.wait(), TIMEOUT_S)
        assert link.stats.rx_chunks == len(data)  # really one byte per read
        msgs = [await asyncio.wait_for(link.receive(), TIMEOUT_S) for _ in range(2)]
    assert [m.get_type() for m in msgs] == ["HEARTBEAT", "DEBUG"]
    assert [bytes(m.get_msgbuf()) for m in msgs] == [data[:21], data[21:]]


async def test_raw_mode_passes_every_byte_both_ways(pty):
    src = codec(42)
    frame = src.send(awkward())
    assert all(b in frame for b in (0x0D, 0x0A, 0x03, 0x11, 0x13, 0x7F, 0x1C, 0x15))
    sent: list[bytes] = []
    async with link_for(pty, raw_hook=lambda d, f: sent.append(f)) as link:
        pty.write(frame)
        msg = await asyncio.wait_for(link.receive(), TIMEOUT_S)
        assert bytes(msg.get_msgbuf()) == frame
        assert link.send_nowait(awkward())
        out = await pty.read_frames(1)
        assert out == sent[-1]  # no CR inserted before LF, nothing eaten
        assert link.drain() == []  # no echo of what the link sent


async def test_sends_reach_the_line(pty):
    async with link_for(pty) as link:
        for i in range(5):
            assert await link.send(heartbeat(i))
        data = await pty.read_frames(5)
    decoded = codec(9).receive_data(data)
    assert [m.custom_mode for m in decoded] == list(range(5))
    assert {m.get_srcSystem() for m in decoded} == {1}


async def test_garbage_and_bad_frames_are_counted_while_good_traffic_flows(pty):
    src = codec(42)
    good = src.send(heartbeat(3))
    bad = bytearray(src.send(heartbeat(4)))
    bad[12] ^= 0x40
    async with link_for(pty) as link:
        pty.write(b"\x00\x11noise" + bytes(bad) + good)
        msg = await asyncio.wait_for(link.receive(), TIMEOUT_S)
        assert msg.custom_mode == 3
        assert link.codec.stats.garbage_bytes == 7
        assert link.codec.stats.bad_crc == 1


async def test_line_hangup_closes_the_link_and_wakes_receivers(pty):
    async with link_for(pty) as link:
        waiter = asyncio.create_task(link.receive())
        await asyncio.sleep(0)
        pty.close_master()
        with pytest.raises(LinkClosedError) as info:
            await asyncio.wait_for(waiter, TIMEOUT_S)
        assert isinstance(info.value.cause, OSError | EOFError)  # EIO or EOF, by kernel
        assert not link.is_open
        assert link.error is info.value.cause
        with pytest.raises(LinkClosedError):
            link.send_nowait(heartbeat())


async def test_bounded_transmit_buffer_drops_then_drains(pty):
    async with link_for(pty, tx_buffer_limit=1024) as link:
        for i in range(20_000):  # nobody reads the master: the pty fills up
            link.send_nowait(heartbeat(i))
            if link.stats.tx_dropped:
                break
        assert link.stats.tx_dropped == 1
        assert 0 < link.tx_buffered <= 1024
        sent = link.stats.tx_frames
        reader = asyncio.create_task(pty.read_frames(sent + 1))
        assert await asyncio.wait_for(link.send(heartbeat(99)), TIMEOUT_S)
        data = await reader
    got = codec(9).receive_data(data)
    assert len(got) == sent + 1
    assert got[-1].custom_mode == 99


async def test_terminal_settings_are_restored_on_close(pty):
    before = termios.tcgetattr(pty.master)
    link = link_for(pty)
    async with link:
        during = termios.tcgetattr(pty.master)
        assert during[3] & termios.ECHO == 0
        assert during[3] & termios.ICANON == 0
    assert termios.tcgetattr(pty.master) == before


async def test_open_errors_are_transport_errors(tmp_path):
    with pytest.raises(TransportError, match="cannot open"):
        async with SerialLink(endpoint=f"serial:{tmp_path}/nope:57600", codec=codec()):
            pass
    with pytest.raises(TransportError, match="not a terminal"):
        async with SerialLink(endpoint="serial:/dev/null:57600", codec=codec()):
            pass


async def test_the_port_is_opened_for_exclusive_use(pty):
    """TIOCEXCL is set on the open device (the kernel enforces it for non-root users)."""
    tiocgexcl = 0x80045440  # Linux _IOR('T', 0x40, int)
    async with link_for(pty) as link:
        fd = link._fd
        assert fd is not None  # open
        flag = fcntl.ioctl(fd, tiocgexcl, b"\0\0\0\0")
        assert int.from_bytes(flag, "little") == 1


def test_constructor_validates_before_io():
    with pytest.raises(EndpointError, match="serial endpoint"):
        SerialLink(endpoint="udpin:127.0.0.1:0", codec=codec())
    with pytest.raises(EndpointError, match="missing baud"):
        SerialLink(endpoint="serial:/dev/ttyS0", codec=codec())
    with pytest.raises(LocalProtocolError, match="tx_buffer_limit"):
        SerialLink(endpoint="serial:/dev/ttyS0:57600", codec=codec(), tx_buffer_limit=10)
    link = SerialLink(endpoint="/dev/ttyUSB7,57600", codec=codec())
    assert (link.device, link.baud) == ("/dev/ttyUSB7", 57600)
    assert not link.is_open
