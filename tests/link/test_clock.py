"""The engagement's clock: the companion's, never slower than the vehicle's."""

from __future__ import annotations

import pytest
from hypothesis import given
from hypothesis import strategies as st

from companion.link.clock import VehicleClock


def test_before_any_position_it_is_the_companions_clock() -> None:
    c = VehicleClock()
    assert c.now(12.5) == 12.5
    assert c.now(13.0) == 13.0


def test_real_time_autopilot_gives_wall_time() -> None:
    c = VehicleClock()
    for k in range(100):  # 50 Hz positions, on time
        c.observe(5_000 + 20 * k, 100.0 + 0.02 * k)
    assert c.now(100.0 + 0.02 * 99) == pytest.approx(100.0 + 0.02 * 99)
    assert c.now(103.0) == pytest.approx(103.0)  # silent: wall time runs on


def test_a_sitl_30x_faster_gives_the_vehicles_time() -> None:
    c = VehicleClock()
    for k in range(1000):  # 20 ms of vehicle time per 0.67 ms of wall
        c.observe(20 * k, 50.0 + k * 0.02 / 30)
    elapsed = c.now(50.0 + 999 * 0.02 / 30) - 50.0
    assert elapsed == pytest.approx(999 * 0.02)  # 20 s of the vehicle's, not 0.67 s
    # the SITL stops (an outage, lockstep waiting): the clock goes on with the wall
    t = c.now(50.0 + 999 * 0.02 / 30)
    assert c.now(50.0 + 999 * 0.02 / 30 + 2.0) == pytest.approx(t + 2.0)


def test_a_reboot_never_sends_it_back() -> None:
    c = VehicleClock()
    c.observe(600_000, 10.0)
    c.observe(600_020, 10.02)
    t = c.now(10.02)
    c.observe(100, 10.04)  # time_boot_ms fell: the vehicle rebooted
    assert c.now(10.04) == pytest.approx(t + 0.02)
    c.observe(120, 10.06)  # and from there on as usual
    assert c.now(10.06) == pytest.approx(t + 0.04)


@given(
    st.lists(
        st.tuples(st.integers(0, 2**32 - 1), st.floats(0.0, 0.5), st.floats(0.0, 0.1)),
        max_size=60,
    )
)
def test_never_goes_back_and_never_lags_the_wall(steps) -> None:
    c = VehicleClock()
    mono = 1000.0
    last = c.now(mono)
    for tb, dt_obs, dt_query in steps:
        mono += dt_obs
        before = c.now(mono)
        c.observe(tb, mono)
        assert c.now(mono) >= before >= last
        mono += dt_query
        now = c.now(mono)
        assert now >= c.now(mono - dt_query)
        assert now - 1000.0 >= mono - 1000.0 - 1e-9  # at least the wall time passed
        last = now


def test_after_an_outage_only_the_wall_time_counts() -> None:
    """At 4x, a 2 s outage is 8 s of vehicle time: the state heard before it must not
    age by 8 s at once when the vehicle speaks again (its link would seem lost)."""
    c = VehicleClock()
    for k in range(50):
        c.observe(20 * k, 10.0 + 0.005 * k)  # 4x: 20 ms of vehicle per 5 ms of wall
    before = c.now(10.0 + 0.005 * 49)
    c.observe(20 * 49 + 8000, 10.0 + 0.005 * 49 + 2.0)  # 2 s later, 8 s on for the vehicle
    assert c.now(10.0 + 0.005 * 49 + 2.0) == pytest.approx(before + 2.0)
