"""A machine-speed gauge: microseconds per frame of one sim-bridge session, with no I/O.

The benchmark figures move with the machine (on the project's 2-core VM by up to 1.7x from
hour to hour); run this next to ``companion bench`` and quote both, so that figures from
different runs can be compared. Fixed work: the paper scenario, PX4 personality, position
telemetry at 50 Hz, one zero-velocity setpoint answered per frame.

Run: ``.venv/bin/python tools/gauge.py [FRAMES]`` (default 5,000); prints the time per
frame taking the setpoint in, advancing 20 ms and encoding the telemetry.
"""

from __future__ import annotations

import sys
import time

from companion.link.codec import MavlinkCodec, build_message
from sim_bridge.lockstep_client import position_interval_command
from sim_bridge.scenario import load_scenario
from sim_bridge.session import SessionConfig, SitlSession


def gauge(frames: int = 5000) -> dict[str, float]:
    s = SitlSession(load_scenario("paper"), SessionConfig(), n_links=1, lockstep_link=0)
    peer = MavlinkCodec(system_id=255, component_id=190)
    ask = position_interval_command(1, 1, 50.0)  # LOCAL_POSITION_NED at 50 Hz
    s.receive(0, peer.send(ask))
    s.advance(0.02)
    s.outgoing()
    rx = adv = out = 0.0
    clock = time.perf_counter
    for _ in range(frames):
        setpoint = build_message(
            "SET_POSITION_TARGET_LOCAL_NED",
            time_boot_ms=s.autopilot.time_boot_ms,
            target_system=1,
            target_component=1,
            coordinate_frame=1,
            type_mask=0b0000_1101_1100_0111,
            x=0.0,
            y=0.0,
            z=0.0,
            vx=0.0,
            vy=0.0,
            vz=0.0,
            afx=0.0,
            afy=0.0,
            afz=0.0,
            yaw=0.0,
            yaw_rate=0.0,
        )
        datagram = peer.send(setpoint)
        a = clock()
        s.receive(0, datagram)
        b = clock()
        s.advance(s.t_s + 0.02)
        c = clock()
        s.outgoing()
        d = clock()
        rx, adv, out = rx + b - a, adv + c - b, out + d - c
    n = frames / 1e6
    return {
        "rx_us": rx / n,
        "advance_us": adv / n,
        "out_us": out / n,
        "total_us": (rx + adv + out) / n,
    }


def main() -> None:
    frames = int(sys.argv[1]) if len(sys.argv) > 1 else 5000
    g = gauge(frames)
    print(
        f"gauge: {g['total_us']:.1f} us/frame (in {g['rx_us']:.1f}, advance "
        f"{g['advance_us']:.1f}, out {g['out_us']:.1f}; {frames} frames)"
    )


if __name__ == "__main__":
    main()
