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
import os
import shutil
import signal
import socket
import subprocess
import tempfile
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest

__all__ = [
    "MosquittoBroker",
    "TlsFiles",
    "find_mosquitto",
    "free_port",
    "mqtt_broker",
    "mqtt_tls_broker",
    "running_broker",
    "throwaway_pki",
]

HOST = "127.0.0.1"
START_TIMEOUT_S = 10.0
STOP_TIMEOUT_S = 5.0


def find_mosquitto() -> str | None:
    env = os.environ.get("MOSQUITTO")
    if env:
        return env
    return shutil.which("mosquitto") or shutil.which("mosquitto", path="/usr/sbin:/usr/local/sbin")


def free_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((HOST, 0))
        return int(s.getsockname()[1])


def _accepts(port: int) -> bool:
    try:
        with socket.create_connection((HOST, port), timeout=0.2):
            return True
    except OSError:
        return False


class MosquittoBroker:
    """One mosquitto process on ``127.0.0.1:port`` (see the module notes)."""

    def __init__(
        self, *, binary: str, workdir: Path, port: int | None = None, tls: TlsFiles | None = None
    ) -> None:
        self.binary = binary
        self.workdir = workdir
        self.tls = tls
        self.port = free_port() if port is None else port
        self.config_path = workdir / "mosquitto.conf"
        self.log_path = workdir / "mosquitto.log"
        self._proc: subprocess.Popen[bytes] | None = None
        self._started_once = False

    @property
    def url(self) -> str:
        scheme = "mqtts" if self.tls is not None else "mqtt"
        return f"{scheme}://{HOST}:{self.port}"

    @property
    def host(self) -> str:
        return HOST

    @property
    def running(self) -> bool:
        return self._proc is not None and self._proc.poll() is None

    @property
    def pid(self) -> int | None:
        return self._proc.pid if self._proc is not None else None

    def _write_config(self) -> None:
        self.config_path.write_text(
            f"listener {self.port} {HOST}\n"
            "allow_anonymous true\n"
            "persistence false\n"
            "log_dest stdout\n"
            "log_type error\nlog_type warning\nlog_type notice\nlog_type information\n"
            "connection_messages true\n"
            + (
                f"cafile {self.tls.ca_file}\ncertfile {self.tls.cert_file}\n"
                f"keyfile {self.tls.key_file}\n"
                if self.tls is not None
                else ""
            )
        )

    def log(self) -> str:
        """What the broker logged (complete once it stopped: it buffers its stdout)."""
        try:
            return self.log_path.read_text(errors="replace")
        except FileNotFoundError:
            return ""

    def start(self, timeout_s: float = START_TIMEOUT_S) -> None:
        """Start the broker and wait until its port accepts connections."""
        if self.running:
            raise RuntimeError(f"mosquitto is already running on port {self.port}")
        attempts = 1 if self._started_once else 3
        for attempt in range(attempts):
            if self._try_start(timeout_s):
                self._started_once = True
                return
            if attempt + 1 < attempts:
                self.port = free_port()
        raise RuntimeError(
            f"mosquitto did not start on {HOST}:{self.port} within {timeout_s} s; log:\n"
            + self.log()
        )

    def _try_start(self, timeout_s: float) -> bool:
        self._write_config()
        with self.log_path.open("ab") as log:
            self._proc = subprocess.Popen(
                [self.binary, "-c", str(self.config_path)],
                stdout=log,
                stderr=subprocess.STDOUT,
                stdin=subprocess.DEVNULL,
            )
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self._proc.poll() is not None:  # exited: e.g. the port was taken
                self._proc = None
                return False
            if _accepts(self.port):
                return True
            time.sleep(0.01)
        self._kill()
        return False

    def stop(self, timeout_s: float = STOP_TIMEOUT_S) -> None:
        """Terminate the broker (SIGTERM, then SIGKILL) and wait until the port is closed."""
        proc = self._proc
        if proc is None:
            return
        if proc.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                proc.send_signal(signal.SIGCONT)  # a paused broker cannot act on SIGTERM
            proc.terminate()
            try:
                proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self._kill()
        self._proc = None
        deadline = time.monotonic() + timeout_s
        while _accepts(self.port):
            if time.monotonic() > deadline:
                raise RuntimeError(f"port {self.port} still accepts after mosquitto stopped")
            time.sleep(0.01)

    def restart(self) -> None:
        self.stop()
        self.start()

    def pause(self) -> None:
        """SIGSTOP: the kernel still completes TCP handshakes, the broker answers nothing."""
        if self._proc is None:
            raise RuntimeError("mosquitto is not running")
        self._proc.send_signal(signal.SIGSTOP)

    def resume(self) -> None:
        if self._proc is None:
            raise RuntimeError("mosquitto is not running")
        self._proc.send_signal(signal.SIGCONT)

    def _kill(self) -> None:
        proc = self._proc
        if proc is not None and proc.poll() is None:
            proc.kill()
            proc.wait(STOP_TIMEOUT_S)
        self._proc = None


@dataclass(frozen=True, slots=True)
class TlsFiles:
    ca_file: Path  # the test CA's certificate (what clients verify against)
    cert_file: Path  # the broker's certificate, for IP 127.0.0.1 and DNS localhost
    key_file: Path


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
