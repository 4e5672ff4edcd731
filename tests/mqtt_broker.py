"""A real Mosquitto broker for tests: started on a free loopback port, stoppable, restartable.

Use the ``mqtt_broker`` fixture (function scope: each test gets its own broker and port)::

    async def test_something(mqtt_broker: MosquittoBroker):
        url = mqtt_broker.url          # "mqtt://127.0.0.1:PORT"
        mqtt_broker.stop()             # the broker goes away...
        mqtt_broker.start()            # ...and comes back on the same port
        mqtt_broker.pause()            # SIGSTOP: a broker that accepts TCP but never answers
        mqtt_broker.resume()

``mqtt_tls_broker`` is the same with a TLS listener (``mqtts://``) and a throw-away CA made
with the ``openssl`` command (``broker.tls.ca_file``).

Register it suite-wide with ``pytest_plugins = ["tests.mqtt_broker"]`` in
``tests/conftest.py`` (the suite runs with ``--import-mode=importlib``, and the checkout is
on ``sys.path``, so ``tests`` imports as a namespace package); a test module may also name
it in its own ``pytest_plugins`` (pytest loads a plugin once). A test fails (it is never
skipped) when no ``mosquitto`` binary is found (``$MOSQUITTO``, ``PATH``, ``/usr/sbin``).

The broker listens on 127.0.0.1 only, anonymous, no persistence; its log goes to
``mosquitto.log`` in the test's temporary directory and is shown when it fails to start.
``start`` waits (bounded) until the port accepts connections; ``stop`` terminates it and
waits (bounded) until the process is gone and the port is closed. A port taken between
choosing it and binding it (another process won the race) is retried with a new port on
the first start only: a restart keeps its port or fails.
"""

from __future__ import annotations

import contextlib
import shutil
import subprocess
import tempfile
from collections.abc import Iterator
from pathlib import Path

import pytest

from fpid_harness.mosquitto import MosquittoBroker, TlsFiles, find_mosquitto

__all__ = [
    "MosquittoBroker",
    "TlsFiles",
    "find_mosquitto",
    "mqtt_broker",
    "mqtt_tls_broker",
    "running_broker",
    "throwaway_pki",
]


def _openssl(*args: str) -> None:
    subprocess.run(["openssl", *args], check=True, capture_output=True, timeout=30)


@contextlib.contextmanager
def throwaway_pki() -> Iterator[TlsFiles]:
    """A throw-away CA and a broker certificate (openssl CLI; the test fails without it).

    Run as root, mosquitto drops to its own user before reading the files, so they are made
    in a world-readable temporary directory outside pytest's (private) one, and removed.
    """
    if shutil.which("openssl") is None:
        pytest.fail(
            "openssl is not installed (it ships with the machine image; apt-get install openssl)"
        )
    d = Path(tempfile.mkdtemp(prefix="fpid-mqtt-pki-"))
    try:
        d.chmod(0o755)
        ca_key, ca, key, csr, cert = (
            d / n for n in ("ca.key", "ca.pem", "b.key", "b.csr", "b.pem")
        )
        ext = d / "ext.cnf"
        ext.write_text(
            "subjectAltName=IP:127.0.0.1,DNS:localhost\nbasicConstraints=CA:FALSE\n"
            "keyUsage=digitalSignature\nextendedKeyUsage=serverAuth\n"
        )
        ec = ("-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes")
        _openssl("req", "-x509", *ec, "-days", "1", "-subj", "/CN=fpid-apfm test CA",
                 "-keyout", str(ca_key), "-out", str(ca))  # fmt: skip
        _openssl("req", *ec, "-subj", "/CN=127.0.0.1", "-keyout", str(key), "-out", str(csr))
        sign = ("-CA", str(ca), "-CAkey", str(ca_key), "-CAcreateserial", "-days", "1")
        _openssl("x509", "-req", "-in", str(csr), *sign, "-extfile", str(ext), "-out", str(cert))
        for f in d.iterdir():
            f.chmod(0o644)
        yield TlsFiles(ca, cert, key)
    finally:
        shutil.rmtree(d, ignore_errors=True)


@contextlib.contextmanager
def running_broker(workdir: Path, tls: TlsFiles | None = None) -> Iterator[MosquittoBroker]:
    """A started broker in ``workdir``, stopped on exit; fails the test if none is installed."""
    binary = find_mosquitto()
    if binary is None:
        pytest.fail(
            "mosquitto is not installed: tools/test.sh installs it (apt-get install mosquitto)"
        )
    broker = MosquittoBroker(binary=binary, workdir=workdir, tls=tls)
    broker.start()
    try:
        yield broker
    finally:
        broker.stop()


@pytest.fixture
def mqtt_broker(tmp_path: Path) -> Iterator[MosquittoBroker]:
    """A Mosquitto broker of this test's own, on a free 127.0.0.1 port."""
    with running_broker(tmp_path) as broker:
        yield broker


@pytest.fixture
def mqtt_tls_broker(tmp_path: Path) -> Iterator[MosquittoBroker]:
    """The same with a TLS listener (``mqtts://``); ``broker.tls.ca_file`` verifies it."""
    with throwaway_pki() as tls, running_broker(tmp_path, tls) as broker:
        yield broker
