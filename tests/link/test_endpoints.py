"""Endpoint URLs: the pymavlink/MAVProxy spellings, validation messages, pydantic use."""

from __future__ import annotations

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pydantic import ValidationError

from companion.config import StrictModel, validate_model
from companion.errors import ConfigError
from companion.link.endpoints import (
    STANDARD_BAUD_RATES,
    Endpoint,
    EndpointError,
    EndpointKind,
    parse_endpoint,
)


@pytest.mark.parametrize(
    ("text", "kind", "host", "port"),
    [
        ("udpin:0.0.0.0:14540", "udpin", "0.0.0.0", 14540),
        ("udpin:127.0.0.1:0", "udpin", "127.0.0.1", 0),
        ("udpout:127.0.0.1:14580", "udpout", "127.0.0.1", 14580),
        ("udpout:localhost:14550", "udpout", "localhost", 14550),
        ("udpout:sitl.example.org:14550", "udpout", "sitl.example.org", 14550),
        ("udpin://0.0.0.0:14540", "udpin", "0.0.0.0", 14540),  # MAVSDK spelling
        ("UDPOUT:10.0.0.2:14550", "udpout", "10.0.0.2", 14550),
        ("udpin:[::1]:14550", "udpin", "::1", 14550),
        ("tcp:127.0.0.1:5760", "tcp", "127.0.0.1", 5760),
        ("  udpin:0.0.0.0:14550  ", "udpin", "0.0.0.0", 14550),
    ],
)
def test_network_endpoints(text, kind, host, port):
    ep = parse_endpoint(text)
    assert (ep.kind, ep.host, ep.port) == (kind, host, port)
    assert ep.device is None
    assert ep.baud is None
    assert ep.address == (host, port)
    assert ep.kind.is_network
    assert parse_endpoint(str(ep)) == ep


@pytest.mark.parametrize(
    ("text", "device", "baud"),
    [
        ("serial:/dev/ttyAMA0:921600", "/dev/ttyAMA0", 921600),
        ("serial:/dev/ttyUSB0,57600", "/dev/ttyUSB0", 57600),
        ("/dev/ttyUSB0,57600", "/dev/ttyUSB0", 57600),
        ("serial:///dev/ttyACM0:115200", "/dev/ttyACM0", 115200),
        (
            "serial:/dev/serial/by-path/pci-0000:00:14.0-usb-0:2:1.0-port0:1500000",
            "/dev/serial/by-path/pci-0000:00:14.0-usb-0:2:1.0-port0",
            1500000,
        ),
    ],
)
def test_serial_endpoints(text, device, baud):
    ep = parse_endpoint(text)
    assert (ep.kind, ep.device, ep.baud) == (EndpointKind.SERIAL, device, baud)
    assert ep.host is None
    assert parse_endpoint(str(ep)) == ep
    with pytest.raises(EndpointError, match="no network address"):
        _ = ep.address


@pytest.mark.parametrize(
    ("text", "needle"),
    [
        ("", "empty"),
        ("14550", "missing scheme"),
        ("udp:127.0.0.1:14550", "ambiguous scheme 'udp'"),
        ("http://127.0.0.1:80", "unknown scheme 'http'"),
        ("udpin:127.0.0.1", "missing port"),
        ("udpin:0.0.0.0:", "port ''"),
        ("udpin:0.0.0.0:abc", "port 'abc'"),
        ("udpin:0.0.0.0:65536", "out of range"),
        ("udpin:0.0.0.0:-1", "port '-1'"),
        ("udpin::14550", "missing host"),
        ("udpout:127.0.0.1:0", "port 0 is only valid for udpin"),
        ("udpout:bad_host!:14550", "host 'bad_host!'"),
        ("udpout:999.1.1.1:14550", "host '999.1.1.1'"),
        ("udpin:::1:14550", "brackets"),
        ("udpin:[::1]14550", "IPv6"),
        ("serial:/dev/ttyAMA0", "missing baud"),
        ("serial:/dev/ttyAMA0:", "missing baud"),
        ("serial:/dev/ttyAMA0:fast", "baud rate 'fast'"),
        ("serial:/dev/ttyAMA0:123456", "not a standard rate"),
        ("serial::57600", "missing device"),
        ("/dev/ttyUSB0", "missing baud"),
        ("udpin:0.0.0.0:１４５５０", "port"),  # non-ASCII digits
    ],
)
def test_bad_endpoints_name_the_problem(text, needle):
    with pytest.raises(EndpointError, match=needle) as info:
        parse_endpoint(text)
    assert info.value.text == text
    assert isinstance(info.value, ValueError)


def test_fields_must_be_consistent():
    with pytest.raises(ValidationError, match="takes host and port, not device"):
        Endpoint(kind=EndpointKind.UDPIN, host="0.0.0.0", port=1, baud=57600)
    with pytest.raises(ValidationError, match="needs both host and port"):
        Endpoint(kind=EndpointKind.UDPOUT, host="127.0.0.1")
    with pytest.raises(ValidationError, match="serial needs a baud rate"):
        Endpoint(kind=EndpointKind.SERIAL, device="/dev/ttyS0")
    with pytest.raises(ValidationError, match="not host/port"):
        Endpoint(kind=EndpointKind.SERIAL, device="/dev/ttyS0", baud=57600, port=3)
    with pytest.raises(ValidationError, match="less than or equal"):
        Endpoint(kind=EndpointKind.UDPIN, host="0.0.0.0", port=70000)
    ep = Endpoint(kind=EndpointKind.SERIAL, device="/dev/ttyS0", baud=57600)
    assert str(ep) == "serial:/dev/ttyS0:57600"


class LinkConfig(StrictModel):
    master: Endpoint


def test_config_field_takes_the_url_string():
    cfg = validate_model(LinkConfig, {"master": "udpin:0.0.0.0:14540"}, "test.toml")
    assert cfg.master.kind is EndpointKind.UDPIN
    assert cfg.master.port == 14540


def test_config_error_names_the_field_and_the_rule():
    with pytest.raises(ConfigError) as info:
        validate_model(LinkConfig, {"master": "serial:/dev/ttyAMA0"}, "test.toml")
    (line,) = info.value.problems
    assert line.startswith("master")
    assert "missing baud" in line


def test_endpoint_is_frozen():
    ep = parse_endpoint("udpin:0.0.0.0:14540")
    with pytest.raises(ValidationError):
        ep.port = 1  # type: ignore[misc]


@settings(max_examples=200, derandomize=True)
@given(st.text(max_size=60))
def test_parse_raises_only_endpoint_errors(text):
    try:
        ep = parse_endpoint(text)
    except EndpointError:
        return
    assert parse_endpoint(str(ep)) == ep


@given(st.sampled_from(sorted(STANDARD_BAUD_RATES)))
def test_every_standard_rate_parses(baud):
    assert parse_endpoint(f"serial:/dev/ttyS1:{baud}").baud == baud
