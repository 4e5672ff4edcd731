"""The daemon answers a datagram's position before it takes in what follows the position
(the MAVLink obstacle messages sim-bridge sends after it): on a real lockstep flight with
the movers on MAVLink, its tlog shows every answered position's setpoint right after the
received frames up to that position, and the obstacle messages of the datagram after it."""

from __future__ import annotations

from pathlib import Path

from tests.e2e.harness import read_tlog

OBSTACLES = {"OBSTACLE_DISTANCE", "OBSTACLE_DISTANCE_3D", "ADSB_VEHICLE"}


def test_the_setpoint_goes_out_before_the_obstacles_that_follow_its_position(
    crossing_flight: Path,
) -> None:
    records, st, _ = read_tlog(crossing_flight / "flight.tlog")
    assert st.bad_records == 0
    answered = deferred = 0
    pending: list[str] = []  # received since the last setpoint, in order
    for r in records:
        name = r.msg.get_type()
        if not r.sent:
            pending.append(name)
            continue
        if name != "SET_POSITION_TARGET_LOCAL_NED" or r.msg.get_srcComponent() != 191:
            continue
        if "LOCAL_POSITION_NED" in pending:
            answered += 1
            # nothing after the position it answers: the rest of the datagram comes later
            assert pending[-1] == "LOCAL_POSITION_NED", pending
        pending = []
    # and the obstacle messages do arrive: after an answer, before the next position
    after_answer = False
    for r in records:
        name = r.msg.get_type()
        if r.sent and name == "SET_POSITION_TARGET_LOCAL_NED":
            after_answer = True
        elif not r.sent and name == "LOCAL_POSITION_NED":
            after_answer = False
        elif not r.sent and name in OBSTACLES and after_answer:
            deferred += 1
    assert answered > 1000
    assert deferred > 100
