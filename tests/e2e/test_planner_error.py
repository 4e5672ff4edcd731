"""The planner raises for 1 s mid-flight: the daemon brakes and holds, logs the failure with
its traceback, keeps running, and then flies on along the path from where it was.

The companion is a task of the test's event loop (so the fault can be injected: its
planner's ``step`` is replaced by one that raises, then restored), sim-bridge its own
process in lockstep. While planning fails the companion still answers every position (with
a brake), so the lockstep goes on and 1 s of wall time is several seconds of the vehicle's:
enough to see it stop and hold.
"""

from __future__ import annotations

import asyncio
import math
import time

import pytest

from companion.planner.types import ObstacleSet, Setpoint, VehicleState
from tests.e2e.harness import (
    is_brake,
    read_tlog,
    reaped,
    running_service,
    start_sim_bridge,
    stop_process,
    wait_for,
    write_companion_toml,
)
from tests.helpers import free_udp_port

FAULT_S = 1.0


@pytest.mark.slow  # the same rules, in memory, in the default tier: tests/test_core.py
async def test_planner_exception_brakes_logs_and_resumes_along_the_path(tmp_path, caplog):
    caplog.set_level("INFO", logger="companion")
    port = free_udp_port()
    tlog = tmp_path / "flight.tlog"
    cfg = write_companion_toml(
        tmp_path / "companion.toml", endpoint=f"udpin:127.0.0.1:{port}", tlog=tlog
    )
    async with running_service(cfg, port) as run:
        svc = run.service

        def speed() -> float:
            loc = svc.engage.vehicle.local
            return 0.0 if loc is None else math.hypot(*loc.velocity_ned_mps[:2])

        def x() -> float:
            loc = svc.engage.vehicle.local
            return math.nan if loc is None else loc.position_ned_m[0]

        sim = start_sim_bridge(
            f"udpout:127.0.0.1:{port}", log=tmp_path / "sim_bridge.log", lockstep=True
        )
        with reaped(sim):
            # mid-path (it runs from x = -40 to +40), at speed
            await wait_for(
                lambda: svc.engage.engaged and x() > -10.0 and speed() > 2.0, 40, "mid-path"
            )
            x_fault = x()

            def broken(_state: VehicleState, _obstacles: ObstacleSet) -> Setpoint:
                raise RuntimeError("injected planner fault")

            vars(svc.planner)["step"] = broken  # shadows the class's method on this instance
            t_fault = time.time()
            await asyncio.sleep(FAULT_S)
            x_hold, v_hold = x(), speed()
            del svc.planner.step  # the class's method again
            t_fixed = time.time()
            await wait_for(lambda: x() > x_hold + 10.0, 5, "progress along the path (+x)")
            assert not run.task.done()
            t_end = time.time()
            stop_process(sim)
    assert run.task.exception() is None
    errors = svc.control.stats.planner_errors
    assert errors > 10
    assert svc.control.stats.last_error == "RuntimeError: injected planner fault"

    # logged once, with the traceback; and once when it cleared
    failed = [r for r in caplog.records if r.getMessage().startswith("planning failed")]
    assert len(failed) == 1
    assert failed[0].levelname == "ERROR"
    assert failed[0].exc_info is not None
    assert "injected planner fault" in caplog.text
    assert sum("planner_error cleared" in r.getMessage() for r in caplog.records) == 1

    # brakes while it failed, the vehicle held, then the planner's setpoints again
    print(f"planner fault at x = {x_fault:.1f} m, held at {x_hold:.1f} m; {errors} errors")
    assert v_hold < 0.3
    assert abs(x_hold - x_fault) < 10.0
    records, st, _ = read_tlog(tlog)
    assert st.bad_records == 0
    sps = [
        (r.wall_s, r.msg)
        for r in records
        if r.sent and r.msg.get_type() == "SET_POSITION_TARGET_LOCAL_NED"
    ]
    during = [m for t, m in sps if t_fault + 0.05 <= t < t_fixed]
    after = [m for t, m in sps if t_fixed + 0.1 <= t < t_end]
    assert len(during) > 20
    assert all(is_brake(m) for m in during)
    assert after
    assert not any(is_brake(m) for m in after)
    # it went on from where it was (the path runs +x): it did not start the path over
    assert min(m.vx for m in after) > -1.0
    xs = [r.msg.x for r in records if not r.sent and r.msg.get_type() == "LOCAL_POSITION_NED"
          and t_fixed <= r.wall_s]  # fmt: skip
    assert min(xs) > x_hold - 2.0
