"""A private Mosquitto broker process on a free loopback port (for the bench and the tests).

:class:`MosquittoBroker` starts ``mosquitto`` with a generated configuration that listens
on 127.0.0.1 only, anonymous, without persistence; it can be stopped, restarted on the
same port, paused (SIGSTOP: TCP still connects, nothing answers) and resumed. ``start``
waits (bounded) until the port accepts connections; ``stop`` waits (bounded) until the
process is gone and the port is closed. A port taken between choosing it and binding it is
retried with a new port on the first start only: a restart keeps its port or fails.
:func:`find_mosquitto` looks in ``$MOSQUITTO``, ``PATH`` and ``/usr/sbin``.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import signal
import socket
import subprocess
import time
from dataclasses import dataclass
from pathlib import Path

from fpid_harness.ports import HOST, free_tcp_port

__all__ = ["HOST", "MosquittoBroker", "TlsFiles", "find_mosquitto"]

START_TIMEOUT_S = 10.0
STOP_TIMEOUT_S = 5.0


def find_mosquitto() -> str | None:
    env = os.environ.get("MOSQUITTO")
    if env:
        return env
    return shutil.which("mosquitto") or shutil.which("mosquitto", path="/usr/sbin:/usr/local/sbin")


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
        self.port = free_tcp_port() if port is None else port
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
            # small messages go out at once (Nagle's algorithm would hold each one until
            # the previous is acknowledged): the obstacle feed is latency-bound
            "set_tcp_nodelay true\n"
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
                self.port = free_tcp_port()
        raise RuntimeError(
            f"mosquitto did not start on {HOST}:{self.port} within {timeout_s} s; log:\n"
            + self.log()
        )

    def _try_start(self, timeout_s: float) -> bool:
        self._write_config()
        with self.log_path.open("ab") as log:
            self._proc = subprocess.Popen(  # noqa: S603 - the broker binary we found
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
