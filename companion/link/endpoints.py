"""MAVLink endpoint URLs (pure): the pymavlink/MAVProxy spelling, parsed and validated.

Accepted spellings (``scheme://rest`` as MAVSDK writes them is accepted too)::

    udpin:HOST:PORT        bind HOST:PORT and listen; replies go to whoever sent last.
                           PORT 0 binds an ephemeral port (read it back from the link).
    udpout:HOST:PORT       send to HOST:PORT; replies are received on the same socket.
    tcp:HOST:PORT          connect to a TCP server (parsed here; no transport yet).
    serial:DEVICE:BAUD     a UART, e.g. serial:/dev/ttyAMA0:921600
    serial:DEVICE,BAUD     the same
    DEVICE,BAUD            MAVProxy's ``--master=/dev/ttyUSB0,57600``; DEVICE must start with /

HOST is an IPv4 address, an IPv6 address in brackets (``udpin:[::1]:14550``) or a DNS name.
Decisions: a bare ``udp:`` is refused, because pymavlink and MAVProxy read it as ``udpin``
while MAVSDK v1 read ``udp://HOST:PORT`` as either depending on HOST, and guessing the
direction of a flight link is not worth it. The baud rate is always explicit (no default)
and must be one of the standard termios rates, since the serial transport sets it with
termios. DEVICE may contain colons (``/dev/serial/by-path/...-usb-0:2:1.0-port0``): the baud
rate is whatever follows the *last* colon or comma.

:class:`Endpoint` is a frozen pydantic model: a configuration field typed ``Endpoint`` takes
the URL string directly (``master = "udpin:0.0.0.0:14540"`` in TOML), and ``str(endpoint)``
gives the canonical spelling back. Bad input raises :class:`EndpointError` (a ``ValueError``,
so pydantic reports it against the field) naming what is wrong.
"""

from __future__ import annotations

import ipaddress
import re
from enum import StrEnum
from typing import Any, Final

from pydantic import Field, ValidationError, model_validator

from companion.config import StrictModel
from companion.link.codec import LinkError

__all__ = ["STANDARD_BAUD_RATES", "Endpoint", "EndpointError", "EndpointKind", "parse_endpoint"]

#: Baud rates termios can set by constant on Linux (``termios.B<rate>``).
STANDARD_BAUD_RATES: Final = frozenset(
    {
        50, 75, 110, 134, 150, 200, 300, 600, 1200, 1800, 2400, 4800, 9600, 19200, 38400,
        57600, 115200, 230400, 460800, 500000, 576000, 921600, 1000000, 1152000, 1500000,
        2000000, 2500000, 3000000, 3500000, 4000000,
    }
)  # fmt: skip

_HOSTNAME_RE: Final = re.compile(
    r"^(?=.{1,253}$)([A-Za-z0-9]([A-Za-z0-9-]{0,61}[A-Za-z0-9])?)"
    r"(\.[A-Za-z0-9]([A-Za-z0-9-]{0,61}[A-Za-z0-9])?)*\.?$"
)
_EXAMPLES: Final = "udpin:0.0.0.0:14540, udpout:127.0.0.1:14580, serial:/dev/ttyAMA0:921600"


class EndpointError(LinkError, ValueError):
    """An endpoint URL or field is invalid. ``text`` is the input, ``problem`` the rule."""

    def __init__(self, text: str, problem: str) -> None:
        self.text = text
        self.problem = problem
        super().__init__(f"endpoint {text!r}: {problem}")


class EndpointKind(StrEnum):
    UDPIN = "udpin"
    UDPOUT = "udpout"
    TCP = "tcp"
    SERIAL = "serial"

    @property
    def is_network(self) -> bool:
        return self is not EndpointKind.SERIAL


class Endpoint(StrictModel):
    """Where a MAVLink link goes: ``kind`` plus ``host``/``port`` or ``device``/``baud``."""

    kind: EndpointKind
    host: str | None = None
    port: int | None = Field(default=None, ge=0, le=65535)
    device: str | None = None
    baud: int | None = None

    @model_validator(mode="before")
    @classmethod
    def _from_text(cls, data: Any) -> Any:
        if isinstance(data, str):
            return _split(data)
        return data

    @model_validator(mode="after")
    def _consistent(self) -> Endpoint:
        text = self._spelling()
        if self.kind.is_network:
            if self.device is not None or self.baud is not None:
                raise EndpointError(text, f"{self.kind} takes host and port, not device/baud")
            if self.host is None or self.port is None:
                raise EndpointError(text, f"{self.kind} needs both host and port")
            _check_host(text, self.host)
            if self.port == 0 and self.kind is not EndpointKind.UDPIN:
                raise EndpointError(text, f"port 0 is only valid for udpin, not {self.kind}")
        else:
            if self.host is not None or self.port is not None:
                raise EndpointError(text, "serial takes device and baud, not host/port")
            if not self.device:
                raise EndpointError(text, "serial needs a device path")
            if self.baud is None:
                raise EndpointError(text, "serial needs a baud rate (serial:DEVICE:BAUD)")
            _check_baud(text, self.baud)
        return self

    @classmethod
    def parse(cls, text: str) -> Endpoint:
        """Parse a URL; raise :class:`EndpointError` naming what is wrong."""
        fields = _split(text)
        try:
            return cls.model_validate(fields)
        except ValidationError as exc:
            problems = []
            for err in exc.errors():
                cause = err.get("ctx", {}).get("error")
                problems.append(cause.problem if isinstance(cause, EndpointError) else err["msg"])
            raise EndpointError(text, "; ".join(problems)) from None

    @property
    def address(self) -> tuple[str, int]:
        """``(host, port)`` of a network endpoint."""
        if self.host is None or self.port is None:
            raise EndpointError(str(self), "a serial endpoint has no network address")
        return (self.host, self.port)

    def _spelling(self) -> str:
        if self.kind.is_network:
            host = self.host or ""
            if ":" in host:
                host = f"[{host}]"
            return f"{self.kind}:{host}:{self.port}"
        return f"{self.kind}:{self.device}:{self.baud}"

    def __str__(self) -> str:
        return self._spelling()


def parse_endpoint(text: str) -> Endpoint:
    """Parse ``udpin:HOST:PORT``, ``udpout:HOST:PORT``, ``tcp:HOST:PORT``, ``serial:DEV:BAUD``."""
    return Endpoint.parse(text)


def _split(text: str) -> dict[str, Any]:
    if not isinstance(text, str):
        raise EndpointError(repr(text), "must be a string")
    raw = text.strip()
    if not raw:
        raise EndpointError(text, f"empty; expected e.g. {_EXAMPLES}")
    if raw.startswith("/"):  # MAVProxy style DEVICE,BAUD
        if "," not in raw:
            raise EndpointError(text, "missing baud rate: write DEVICE,BAUD or serial:DEVICE:BAUD")
        device, baud = raw.rsplit(",", 1)
        return {"kind": "serial", "device": device, "baud": _parse_baud(text, baud)}
    scheme, sep, rest = raw.partition(":")
    if not sep:
        raise EndpointError(text, f"missing scheme; expected e.g. {_EXAMPLES}")
    scheme = scheme.lower()
    rest = rest.removeprefix("//")
    if scheme == "udp":
        raise EndpointError(
            text, "ambiguous scheme 'udp': write udpin: (bind and listen) or udpout: (send to)"
        )
    if scheme == "serial":
        return _split_serial(text, rest)
    if scheme in {"udpin", "udpout", "tcp"}:
        host, port = _split_host_port(text, rest)
        return {"kind": scheme, "host": host, "port": port}
    raise EndpointError(
        text, f"unknown scheme {scheme!r}; expected one of udpin, udpout, tcp, serial"
    )


def _split_serial(text: str, rest: str) -> dict[str, Any]:
    cut = max(rest.rfind(":"), rest.rfind(","))
    if cut < 0:
        raise EndpointError(text, "missing baud rate: write serial:DEVICE:BAUD")
    device, baud = rest[:cut], rest[cut + 1 :]
    if not device:
        raise EndpointError(text, "missing device: write serial:DEVICE:BAUD")
    return {"kind": "serial", "device": device, "baud": _parse_baud(text, baud)}


def _parse_baud(text: str, baud: str) -> int:
    baud = baud.strip()
    if not baud:
        raise EndpointError(text, "missing baud rate after the device")
    if not (baud.isascii() and baud.isdigit()):
        raise EndpointError(text, f"baud rate {baud!r} is not a whole number")
    value = int(baud)
    _check_baud(text, value)
    return value


def _check_baud(text: str, baud: int) -> None:
    if baud not in STANDARD_BAUD_RATES:
        raise EndpointError(
            text,
            f"baud rate {baud} is not a standard rate "
            "(e.g. 57600, 115200, 230400, 460800, 921600, 1500000)",
        )


def _split_host_port(text: str, rest: str) -> tuple[str, int]:
    if rest.startswith("["):
        close = rest.find("]")
        if close < 0 or rest[close + 1 : close + 2] != ":":
            raise EndpointError(text, "IPv6 host must be written [ADDRESS]:PORT")
        host, port_text = rest[1:close], rest[close + 2 :]
    else:
        host, sep, port_text = rest.rpartition(":")
        if not sep:
            raise EndpointError(text, "missing port: write HOST:PORT")
        if ":" in host:
            raise EndpointError(text, "IPv6 host must be in brackets: [ADDRESS]:PORT")
    if not host:
        raise EndpointError(text, "missing host (use 0.0.0.0 to listen on every interface)")
    _check_host(text, host)
    port_text = port_text.strip()
    if not (port_text.isascii() and port_text.isdigit()):
        raise EndpointError(text, f"port {port_text!r} is not a whole number")
    value = int(port_text)
    if value > 65535:
        raise EndpointError(text, f"port {value} is out of range 0..65535")
    return host, value


def _check_host(text: str, host: str) -> None:
    try:
        ipaddress.ip_address(host)
    except ValueError:
        if not _HOSTNAME_RE.match(host) or host.replace(".", "").isdigit():
            raise EndpointError(text, f"host {host!r} is not an IP address or DNS name") from None
