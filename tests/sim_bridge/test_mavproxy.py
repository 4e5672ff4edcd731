"""MAVProxy (installed headless: `pip install --no-deps mavproxy pyserial`, done by
tools/test.sh) connects to sim-bridge and shows the mode and the position."""

from __future__ import annotations

import select
import shutil
import subprocess
import sys
import time
from pathlib import Path

from tests.helpers import free_udp_port

ROOT = Path(__file__).resolve().parents[2]
MAVPROXY = Path(sys.executable).with_name("mavproxy.py")


def test_mavproxy_shows_mode_and_position(tmp_path):
    assert MAVPROXY.exists() or shutil.which("mavproxy.py"), "tools/test.sh installs MAVProxy"
    port = free_udp_port()
    mp = subprocess.Popen(
        [sys.executable, str(MAVPROXY), f"--master=udpin:127.0.0.1:{port}"],
        cwd=tmp_path,
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    sim = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "sim_bridge.cli",
            "--endpoint",
            f"udpout:127.0.0.1:{port}",
            "--speed",
            "2",
        ],
        cwd=ROOT,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    lines: list[str] = []

    def read_until(needle: str, limit_s: float) -> None:
        assert mp.stdout is not None
        end = time.monotonic() + limit_s
        while time.monotonic() < end:
            ready, _, _ = select.select([mp.stdout], [], [], 0.1)
            if ready:
                line = mp.stdout.readline()
                lines.append(line)
                if needle in line:
                    return
        raise AssertionError(f"MAVProxy never printed {needle!r}: {''.join(lines)}")

    try:
        read_until("Mode POSCTL", 30.0)  # connected, the mode shown
        assert mp.stdin is not None
        for attempt in range(10):  # until MAVProxy has the message to show (bounded)
            mp.stdin.write("status LOCAL_POSITION_NED\n")
            mp.stdin.flush()
            try:
                read_until("LOCAL_POSITION_NED {", 1.0)
                break
            except AssertionError:
                if attempt == 9:
                    raise
        mp.stdin.write("exit\n")
        mp.stdin.flush()
        rest, _ = mp.communicate(timeout=20)
        out = "".join(lines) + rest
    finally:
        sim.terminate()
        sim.wait(10)
        if mp.poll() is None:
            mp.kill()
    assert "online system 1" in out
    assert "Mode POSCTL" in out
    assert "LOCAL_POSITION_NED {time_boot_ms" in out
    assert "x : 30.0" in out  # the vehicle boots below the paper path's start (30, 0)
    assert "fence breach" not in out
