"""Serial (UART) MAVLink transport: a non-blocking tty driven by the event loop's reader.

Theory of operation
-------------------
pyserial is not a dependency, and the job is small, so the device is driven with the
standard library: ``os.open`` with ``O_NONBLOCK | O_NOCTTY``, termios in raw mode (8N1, no
echo, no line editing, no CR/LF translation, no software flow control, ``CLOCAL`` so modem
lines are ignored, optional RTS/CTS), the baud rate by its ``termios.B<rate>`` constant,
and ``TIOCEXCL`` so a second program cannot open the port while we fly on it. Input still
waiting in the kernel from before we opened is discarded.

* Reading: ``loop.add_reader`` calls back when bytes arrive; they are fed to
  :meth:`~companion.link.codec.MavlinkCodec.receive_data`, a stream parser that takes any
  split of the byte stream (a UART often delivers a frame a few bytes at a time). A read
  error or end of file (USB adapter unplugged, pty closed) closes the link: receivers get
  :class:`~companion.io.LinkClosedError` with the cause, and ``link.error`` keeps it, so the
  service can decide to reopen (the link is reusable).
* Writing: ``os.write`` straight away; what the device does not take is kept in a buffer
  drained by ``loop.add_writer``. The buffer is bounded (``tx_buffer_limit``): a frame that
  does not fit is dropped and counted, so a stalled radio cannot grow memory. ``await
  link.send()`` waits until the buffer is below half the limit.
* Closing restores the terminal settings found at open and releases the device.

The same code drives a pseudo-terminal, which is how it is tested.
"""

from __future__ import annotations

import asyncio
import contextlib
import fcntl
import os
import termios
from typing import Any

from companion.io import MessageLink, RawHook, TransportError
from companion.link.codec import LocalProtocolError, MavlinkCodec
from companion.link.endpoints import Endpoint, EndpointError, EndpointKind

__all__ = ["SerialLink"]

_READ_SIZE = 4096


def _raw_attributes(attrs: list[Any], baud: int, *, rtscts: bool) -> list[Any]:
    """termios attributes for a raw 8N1 line at ``baud`` (what ``cfmakeraw`` does, plus)."""
    speed = getattr(termios, f"B{baud}", None)
    if speed is None:
        raise TransportError(f"baud rate {baud} has no termios constant on this system")
    iflag, oflag, cflag, lflag, _ispeed, _ospeed, cc = attrs
    iflag &= ~(
        termios.IGNBRK | termios.BRKINT | termios.PARMRK | termios.ISTRIP | termios.INLCR
        | termios.IGNCR | termios.ICRNL | termios.IXON | termios.IXOFF | termios.IXANY
        | termios.INPCK
    )  # fmt: skip
    oflag &= ~termios.OPOST
    lflag &= ~(termios.ECHO | termios.ECHONL | termios.ICANON | termios.ISIG | termios.IEXTEN)
    cflag &= ~(termios.CSIZE | termios.PARENB | termios.CSTOPB | termios.CRTSCTS)
    cflag |= termios.CS8 | termios.CREAD | termios.CLOCAL
    if rtscts:
        cflag |= termios.CRTSCTS
    cc = list(cc)
    cc[termios.VMIN] = 0
    cc[termios.VTIME] = 0
    return [iflag, oflag, cflag, lflag, speed, speed, cc]


class SerialLink(MessageLink):
    """MAVLink over a serial device (``serial:/dev/ttyAMA0:921600``); see the module notes."""

    def __init__(
        self,
        *,
        endpoint: Endpoint | str,
        codec: MavlinkCodec,
        queue_size: int = 1000,
        raw_hook: RawHook | None = None,
        name: str | None = None,
        log_interval_s: float = 10.0,
        rtscts: bool = False,
        exclusive: bool = True,
        tx_buffer_limit: int = 64 * 1024,
    ) -> None:
        ep = endpoint if isinstance(endpoint, Endpoint) else Endpoint.parse(endpoint)
        if ep.kind is not EndpointKind.SERIAL or ep.device is None or ep.baud is None:
            raise EndpointError(str(ep), "SerialLink needs a serial endpoint")
        if not hasattr(termios, f"B{ep.baud}"):
            raise EndpointError(str(ep), f"baud rate {ep.baud} has no termios constant here")
        if (
            isinstance(tx_buffer_limit, bool)
            or not isinstance(tx_buffer_limit, int)
            or tx_buffer_limit < 512
        ):
            raise LocalProtocolError(f"tx_buffer_limit = {tx_buffer_limit!r}: must be >= 512")
        super().__init__(
            codec=codec,
            queue_size=queue_size,
            raw_hook=raw_hook,
            name=name or str(ep),
            log_interval_s=log_interval_s,
        )
        self.endpoint = ep
        self.device: str = ep.device
        self.baud: int = ep.baud
        self._rtscts = rtscts
        self._exclusive = exclusive
        self._tx_limit = tx_buffer_limit
        self._fd: int | None = None
        self._saved_attrs: list[Any] | None = None
        self._txbuf = bytearray()
        self._drained = asyncio.Event()
        self._loop: asyncio.AbstractEventLoop | None = None

    @property
    def tx_buffered(self) -> int:
        """Bytes accepted by ``send`` but not yet taken by the device."""
        return len(self._txbuf)

    async def _open(self) -> None:
        loop = asyncio.get_running_loop()
        self._drained = asyncio.Event()
        self._drained.set()
        self._txbuf.clear()
        try:
            fd = os.open(self.device, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK | os.O_CLOEXEC)
        except OSError as exc:
            raise TransportError(f"{self.endpoint}: cannot open {self.device}: {exc}") from exc
        try:
            saved = self._configure(fd)
            loop.add_reader(fd, self._on_readable)
        except BaseException:
            os.close(fd)
            raise
        self._fd = fd
        self._saved_attrs = saved
        self._loop = loop

    def _configure(self, fd: int) -> list[Any]:
        """Raw mode, baud rate, exclusive access; return the settings to restore on close."""
        if not os.isatty(fd):
            raise TransportError(f"{self.endpoint}: {self.device} is not a terminal device")
        try:
            saved = termios.tcgetattr(fd)
            raw = _raw_attributes(saved, self.baud, rtscts=self._rtscts)
            termios.tcsetattr(fd, termios.TCSANOW, raw)
            if self._exclusive:
                fcntl.ioctl(fd, termios.TIOCEXCL)
            termios.tcflush(fd, termios.TCIFLUSH)
        except (termios.error, OSError) as exc:
            raise TransportError(f"{self.endpoint}: cannot configure: {exc}") from exc
        return saved

    def _shutdown(self) -> None:
        fd, loop = self._fd, self._loop
        if fd is None or loop is None:
            return
        self._fd = None
        loop.remove_reader(fd)
        loop.remove_writer(fd)
        self._txbuf.clear()
        self._drained.set()
        with contextlib.suppress(OSError, termios.error):
            if self._exclusive:
                fcntl.ioctl(fd, termios.TIOCNXCL)
            if self._saved_attrs is not None:
                termios.tcsetattr(fd, termios.TCSANOW, self._saved_attrs)
        os.close(fd)

    def _on_readable(self) -> None:
        fd = self._fd
        if fd is None:
            return
        try:
            data = os.read(fd, _READ_SIZE)
        except BlockingIOError:
            return
        except OSError as exc:  # EIO: the other end of a pty closed, or the adapter is gone
            self.stats.os_errors += 1
            self._fail(exc)
            return
        if not data:
            self._fail(EOFError(f"{self.device}: end of file"))
            return
        self.stats.rx_chunks += 1
        self.stats.rx_bytes += len(data)
        self._deliver(self.codec.receive_data(data))

    def _can_send(self) -> bool:
        return self._fd is not None

    def _write(self, data: bytes) -> bool:
        fd = self._fd
        if fd is None:
            return False
        if self._txbuf:
            if len(self._txbuf) + len(data) > self._tx_limit:
                return False
            self._txbuf += data
            if len(self._txbuf) > self._tx_limit // 2:
                self._drained.clear()
            return True
        try:
            n = os.write(fd, data)
        except BlockingIOError:
            n = 0
        except OSError as exc:
            self.stats.os_errors += 1
            self._fail(exc)
            return False
        if n < len(data):
            self._txbuf += data[n:]
            if len(self._txbuf) > self._tx_limit // 2:
                self._drained.clear()
            assert self._loop is not None
            self._loop.add_writer(fd, self._on_writable)
        return True

    def _on_writable(self) -> None:
        fd = self._fd
        if fd is None:
            return
        try:
            n = os.write(fd, self._txbuf)
        except BlockingIOError:
            return
        except OSError as exc:
            self.stats.os_errors += 1
            self._fail(exc)
            return
        del self._txbuf[:n]
        if len(self._txbuf) <= self._tx_limit // 2:
            self._drained.set()
        if not self._txbuf:
            assert self._loop is not None
            self._loop.remove_writer(fd)

    async def _writable(self) -> None:
        await self._drained.wait()
