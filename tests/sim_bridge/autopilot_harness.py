"""A sans-IO harness for the SITL autopilot: messages in, messages out, simulated time.

For tests and experiments: a GCS link (0) and an offboard link (1), each with its own
pymavlink packer so messages carry realistic source ids, and a log of everything sent.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mav

from sim_bridge.autopilot.core import Autopilot, Personality, SitlConfig
from sim_bridge.vehicle.quadrotor import QuadrotorPlant
from sim_bridge.wind import WindConfig, build_wind

__all__ = ["GCS_LINK", "OFFBOARD_LINK", "Harness"]

GCS_LINK = 0
OFFBOARD_LINK = 1


class Harness:
    def __init__(
        self,
        personality: Callable[[Autopilot], Personality],
        *,
        gcs: bool = True,
        wind: WindConfig | None = None,
    ) -> None:
        plant = QuadrotorPlant.from_config(None, initial_position_ned_m=(0.0, 0.0, 0.0))
        self.ap = Autopilot(SitlConfig(), plant, build_wind(wind or WindConfig(), 0), personality)
        self._packer = {
            GCS_LINK: mav.MAVLink(None, 255, 190),
            OFFBOARD_LINK: mav.MAVLink(None, 1, 191),
        }
        self.log: list[tuple[float, int, Any]] = []
        if gcs:
            self.send(GCS_LINK, mav.MAVLink_heartbeat_message(mav.MAV_TYPE_GCS, 8, 0, 0, 0, 3))
        self.send(
            OFFBOARD_LINK,
            mav.MAVLink_heartbeat_message(mav.MAV_TYPE_ONBOARD_CONTROLLER, 8, 0, 0, 0, 3),
        )

    def send(self, link: int, msg: Any) -> None:
        msg.pack(self._packer[link])  # sets the source system/component
        self.ap.receive(link, msg)
        self._collect()

    def command(self, c: int, *params: float, link: int = GCS_LINK) -> list[int]:
        p = list(params) + [0.0] * (7 - len(params))
        before = len(self.log)
        self.send(link, mav.MAVLink_command_long_message(1, 1, c, 0, *p))
        return [
            int(m.result)
            for _, lk, m in self.log[before:]
            if m.get_type() == "COMMAND_ACK" and lk == link
        ]

    def advance(self, dt: float) -> None:
        self.ap.advance(self.ap.t_s + dt)
        self._collect()

    def _collect(self) -> None:
        self.log.extend((self.ap.t_s, lk, m) for lk, m in self.ap.drain())

    def of(self, name: str, link: int | None = None, since: float = -math.inf) -> list[Any]:
        return [
            m
            for t, lk, m in self.log
            if m.get_type() == name and (link is None or lk == link) and t >= since
        ]

    def texts(self, link: int = GCS_LINK) -> list[str]:
        """STATUSTEXT texts on ``link``, chunked ones (same non-zero id) reassembled."""
        out: list[str] = []
        last_id = 0
        for m in self.of("STATUSTEXT", link):
            if m.id != 0 and m.id == last_id and m.chunk_seq > 0:
                out[-1] += str(m.text)
            else:
                out.append(str(m.text))
            last_id = m.id
        return out

    def velocity_setpoint(self, vx: float, vy: float, vz: float, frame: int = 1) -> None:
        self.send(
            OFFBOARD_LINK,
            mav.MAVLink_set_position_target_local_ned_message(
                self.ap.time_boot_ms,
                1,
                1,
                frame,
                0b0000_1101_1100_0111,
                0,
                0,
                0,
                vx,
                vy,
                vz,
                0,
                0,
                0,
                0,
                0,
            ),
        )

    def stream(
        self,
        seconds: float,
        v: tuple[float, float, float] = (0.0, 0.0, 0.0),
        rate_hz: float = 20.0,
    ) -> None:
        for _ in range(round(seconds * rate_hz)):
            self.velocity_setpoint(*v)
            self.advance(1.0 / rate_hz)
