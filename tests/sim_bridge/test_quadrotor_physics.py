"""6-DOF dynamics against hand-computed values: hover, free fall, drag, energy, eq 3, ground."""

from __future__ import annotations

import itertools
import math
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pydantic import ValidationError

from companion.errors import ConfigError
from sim_bridge.vehicle.airframe import AirframeConfig, default_airframe, load_airframe
from sim_bridge.vehicle.dynamics import QuadrotorDynamics
from sim_bridge.vehicle.performance import (
    climb_rate_limit_mps,
    max_holdable_wind_mps,
    trim_in_wind,
)
from tests.fresh import fresh

G = 9.80665
AF = default_airframe()


def airframe(**sections: dict[str, Any]) -> AirframeConfig:
    """The default airframe with some sections' fields replaced."""
    data = AF.model_dump()
    for name, fields in sections.items():
        data[name] = {**data[name], **fields}
    return AirframeConfig.model_validate(data)


NO_DRAG = airframe(drag={"linear_n_per_mps": (0, 0, 0), "quadratic_n_per_mps2": (0, 0, 0)})


def run(dyn: QuadrotorDynamics, seconds: float, cmd=(0.0, 0.0, 0.0, 0.0), wind=(0.0, 0.0, 0.0)):
    for _ in range(round(seconds / dyn.dt_s)):
        dyn.step(*cmd, *wind)


# --- the default airframe ------------------------------------------------------------------


def test_default_airframe_is_a_450_class_quad_with_margin():
    assert AF.body.mass_kg == pytest.approx(1.5)
    assert AF.thrust_to_weight >= 2.0
    # eq 3: k_t V_max is the total thrust with every rotor at the top speed
    assert AF.thrust_per_volt_n_per_v * AF.power.max_voltage_v == pytest.approx(AF.max_thrust_n)
    assert AF.thrust_per_volt_n_per_v == pytest.approx(2.0, rel=1e-3)  # the paper scenario's
    assert AF.physics.rate_hz >= 250.0
    # holds the paper's 10 m/s mean wind with a wide margin
    assert trim_in_wind(AF, 10.0).feasible
    assert max_holdable_wind_mps(AF) >= 15.0


def test_trim_matches_the_hand_computed_force_balance_in_wind():
    # nose into a 10 m/s wind, pitched by theta: body airspeed u = R^T (0 - w)
    tr = trim_in_wind(AF, 10.0)
    th = tr.tilt_rad
    ub = (-10.0 * math.cos(th), 0.0, -10.0 * math.sin(th))  # body x, z of -w (sign: nose up)
    s = math.hypot(ub[0], ub[2])
    cl, cq = AF.drag.linear_n_per_mps, AF.drag.quadratic_n_per_mps2
    fbx = -(cl[0] + cq[0] * s) * ub[0]
    fbz = -(cl[2] + cq[2] * s) * ub[2] - tr.thrust_n
    # back to NED: x = cos fbx + sin fbz, z = -sin fbx + cos fbz, plus weight
    fx = math.cos(th) * fbx + math.sin(th) * fbz
    fz = -math.sin(th) * fbx + math.cos(th) * fbz + AF.weight_n
    assert abs(fx) < 1e-6
    assert abs(fz) < 1e-6
    assert 0.2 < th < 0.45  # about 19 deg


def test_bad_airframe_files_fail_naming_the_field(tmp_path):
    data = AF.model_dump()
    data["body"]["inertia_kgm2"] = (0.01, 0.01, 0.05)  # breaks the triangle inequality
    with pytest.raises(ValidationError, match="triangle"):
        AirframeConfig.model_validate(data)
    bad = tmp_path / "bad.toml"
    bad.write_text('name = "x"\n[body]\nmass_kg = 1.0\ninertia = 3\n')
    with pytest.raises(ConfigError, match="inertia"):
        load_airframe(bad)


# --- hover, free fall, drag ------------------------------------------------------------------


def test_hover_needs_exactly_mg():
    dyn = QuadrotorDynamics(AF, position_ned_m=(0.0, 0.0, -50.0))
    w = dyn.hover_rotor_speeds()
    assert dyn.thrust_n() == pytest.approx(AF.body.mass_kg * G, rel=1e-12)
    assert all(abs(a) < 1e-12 for a in dyn.accel_now())
    run(dyn, 3.0, cmd=w)
    assert np.allclose(dyn.position, (0.0, 0.0, -50.0), atol=1e-9)
    assert np.allclose(dyn.velocity, 0.0, atol=1e-9)
    # 10 % less thrust: it sinks at 0.1 g at first
    k = math.sqrt(0.9)
    dyn.set_state(rotor_speeds_radps=(w[0] * k, w[1] * k, w[2] * k, w[3] * k))
    assert dyn.accel_now()[2] == pytest.approx(0.1 * G, rel=1e-9)


def test_free_fall_accelerates_at_g():
    dyn = QuadrotorDynamics(NO_DRAG, position_ned_m=(0.0, 0.0, -1000.0))
    dyn.set_state(rotor_speeds_radps=(0.0, 0.0, 0.0, 0.0))
    run(dyn, 4.0)
    assert dyn.velocity[2] == pytest.approx(G * 4.0, rel=1e-12)
    assert dyn.position[2] == pytest.approx(-1000.0 + 0.5 * G * 16.0, rel=1e-12)
    assert dyn.velocity[0] == dyn.velocity[1] == 0.0


def test_drag_force_is_linear_plus_quadratic_on_the_airspeed():
    dyn = QuadrotorDynamics(AF, position_ned_m=(0.0, 0.0, -50.0), velocity_ned_mps=(5.0, 0, 0))
    dyn.set_state(rotor_speeds_radps=dyn.hover_rotor_speeds())
    ax, ay, az = dyn.accel_now()
    assert ax == pytest.approx(-(0.25 * 5.0 + 0.0245 * 25.0) / 1.5, rel=1e-12)
    assert ay == pytest.approx(0.0, abs=1e-12)
    assert az == pytest.approx(0.0, abs=1e-12)
    # moving with the wind: no airspeed, no drag
    ax, _, _ = dyn.accel_now(wind_ned_mps=(5.0, 0.0, 0.0))
    assert ax == pytest.approx(0.0, abs=1e-12)


def test_terminal_velocity_matches_the_drag_model():
    dyn = QuadrotorDynamics(AF, position_ned_m=(0.0, 0.0, -5000.0))
    dyn.set_state(rotor_speeds_radps=(0.0, 0.0, 0.0, 0.0))
    run(dyn, 25.0)
    cl, cq = AF.drag.linear_n_per_mps[2], AF.drag.quadratic_n_per_mps2[2]
    # m g = cl v + cq v^2
    v_t = (-cl + math.sqrt(cl * cl + 4 * cq * AF.weight_n)) / (2 * cq)
    assert 12.0 < v_t < 15.0
    assert dyn.velocity[2] == pytest.approx(v_t, rel=1e-6)


def test_a_pure_wind_pushes_an_uncommanded_vehicle_downwind():
    dyn = QuadrotorDynamics(AF, position_ned_m=(0.0, 0.0, -100.0))
    w = dyn.hover_rotor_speeds()
    wind = (10.0, 0.0, 0.0)
    a0 = dyn.accel_now(wind)
    assert a0[0] == pytest.approx((0.25 * 10.0 + 0.0245 * 100.0) / 1.5, rel=1e-12)
    xs = []
    for _ in range(60):
        run(dyn, 1.0, cmd=w, wind=wind)
        xs.append(dyn.position[0])
    assert all(b > a for a, b in itertools.pairwise(xs))  # ever further downwind
    assert dyn.velocity[0] == pytest.approx(10.0, rel=1e-3)  # drifts with the air
    assert dyn.position[2] == pytest.approx(-100.0, abs=1e-6)  # hover thrust, level
    assert dyn.quaternion == pytest.approx((1.0, 0.0, 0.0, 0.0), abs=1e-12)


def test_energy_is_conserved_with_drag_and_thrust_off():
    af = airframe(
        drag={"linear_n_per_mps": (0, 0, 0), "quadratic_n_per_mps2": (0, 0, 0)},
        body={"inertia_kgm2": (0.015, 0.02, 0.03)},  # three different moments: tumbling
    )
    dyn = QuadrotorDynamics(
        af, position_ned_m=(0.0, 0.0, -2000.0), velocity_ned_mps=(3.0, -2.0, -15.0),
        body_rates_rps=(2.0, -1.0, 3.0), rotor_speeds_radps=(0, 0, 0, 0),
    )  # fmt: skip
    inertia = np.array(af.body.inertia_kgm2)
    m = af.body.mass_kg

    def energy_and_momentum():
        v = np.array(dyn.velocity)
        w = np.array(dyn.body_rates)
        e = 0.5 * m * v @ v + 0.5 * w @ (inertia * w) - m * G * dyn.position[2]
        return e, np.linalg.norm(inertia * w)

    e0, l0 = energy_and_momentum()
    for _ in range(10):
        run(dyn, 1.0)
        e, lm = energy_and_momentum()
        assert e == pytest.approx(e0, rel=1e-9)
        assert lm == pytest.approx(l0, rel=1e-9)
    assert np.linalg.norm(dyn.quaternion) == pytest.approx(1.0, abs=1e-14)


def test_the_integrator_is_fourth_order():
    def final_state(rate_hz):
        af = airframe(physics={"rate_hz": rate_hz}, body={"inertia_kgm2": (0.015, 0.02, 0.03)})
        dyn = QuadrotorDynamics(
            af, position_ned_m=(0.0, 0.0, -500.0), velocity_ned_mps=(4.0, 1.0, 0.0),
            body_rates_rps=(3.0, -2.0, 1.0),
        )  # fmt: skip
        w = dyn.hover_rotor_speeds()
        run(dyn, 1.0, cmd=(w[0] * 1.1, w[1] * 0.9, w[2], w[3]), wind=(5.0, 0.0, 0.0))
        return np.array(dyn.x)

    ref = final_state(8000.0)
    e1 = np.abs(final_state(250.0) - ref).max()
    e2 = np.abs(final_state(500.0) - ref).max()
    assert e1 / e2 > 12.0  # 2^4 = 16 for RK4; Euler would give 2


# --- motors and eq 3 -------------------------------------------------------------------------


def test_motor_lag_is_first_order_and_rotor_speed_is_capped_by_the_voltage():
    dyn = QuadrotorDynamics(AF, position_ned_m=(0.0, 0.0, -100.0))
    w0 = dyn.rotor_speeds[0]
    w_top = AF.rotors.speed_per_volt_radps_per_v * 16.8
    tau = AF.rotors.time_constant_s
    n = round(tau / dyn.dt_s)
    run(dyn, n * dyn.dt_s, cmd=(1e9, 1e9, 1e9, 1e9))  # ask for far more than the supply gives
    expected = w_top + (w0 - w_top) * math.exp(-n * dyn.dt_s / tau)
    assert dyn.rotor_speeds[0] == pytest.approx(expected, rel=1e-12)
    run(dyn, 1.0, cmd=(1e9, 1e9, 1e9, 1e9))
    assert max(dyn.rotor_speeds) <= w_top
    # eq 3: F_t <= k_t V_max
    assert dyn.thrust_n() <= AF.thrust_per_volt_n_per_v * AF.power.max_voltage_v * (1 + 1e-12)


def test_the_thrust_limit_of_eq_3_caps_the_climb_rate():
    dyn = QuadrotorDynamics(AF, position_ned_m=(0.0, 0.0, -10.0))
    vz = []
    for _ in range(40):
        run(dyn, 0.5, cmd=(1e9, 1e9, 1e9, 1e9))
        vz.append(-dyn.velocity[2])
    cap = climb_rate_limit_mps(AF)  # k_t V_max = m g + cl v + cq v^2
    cl, cq = AF.drag.linear_n_per_mps[2], AF.drag.quadratic_n_per_mps2[2]
    excess = AF.thrust_per_volt_n_per_v * 16.8 - AF.weight_n
    assert cap == pytest.approx((-cl + math.sqrt(cl * cl + 4 * cq * excess)) / (2 * cq))
    assert max(vz) <= cap * (1 + 1e-9)
    assert vz[-1] == pytest.approx(cap, rel=1e-4)
    # half the voltage: a quarter of the thrust, less than the weight: it cannot climb
    low = airframe(power={"supply_voltage_v": 8.4})
    assert low.max_thrust_n == pytest.approx(AF.max_thrust_n / 4)
    dyn = QuadrotorDynamics(low, position_ned_m=(0.0, 0.0, -10.0))
    run(dyn, 2.0, cmd=(1e9, 1e9, 1e9, 1e9))
    assert dyn.velocity[2] > 0.0


def test_rotor_thrust_scatter_is_drawn_from_the_seed():
    af = airframe(rotors={"thrust_scatter_fraction": 0.03})
    a = QuadrotorDynamics(af, position_ned_m=(0, 0, -10), seed=1).rotor_thrust_coefficients
    b = QuadrotorDynamics(af, position_ned_m=(0, 0, -10), seed=1).rotor_thrust_coefficients
    c = QuadrotorDynamics(af, position_ned_m=(0, 0, -10), seed=2).rotor_thrust_coefficients
    assert a == b
    assert a != c
    kf = af.rotors.thrust_coefficient_n_per_radps2
    assert all(abs(k / kf - 1) <= 0.09 for k in a)
    assert (
        QuadrotorDynamics(AF, position_ned_m=(0, 0, -10), seed=5).rotor_thrust_coefficients
        == (kf,) * 4
    )


def test_battery_sags_with_load_and_discharge():
    af = airframe(
        power={"battery": {"cells": 4, "capacity_ah": 1.0, "internal_resistance_ohm": 0.05}}
    )
    assert af.power.max_voltage_v == pytest.approx(16.8)
    dyn = QuadrotorDynamics(af, position_ned_m=(0.0, 0.0, -100.0))
    bat = dyn.battery
    assert bat is not None
    w = dyn.hover_rotor_speeds()
    v_oc = bat.open_circuit_voltage_v
    assert v_oc == pytest.approx(16.8)
    v_hover = dyn.update_supply(0.02)
    assert v_hover < v_oc  # sag under load: V = V_oc - I R, I = P / (eta V)
    assert v_oc - v_hover == pytest.approx(bat.current_a * 0.05, rel=1e-12)
    p_elec = dyn.shaft_power_w() / 0.75
    assert bat.current_a == pytest.approx(p_elec / v_hover, rel=1e-12)
    dyn.set_state(rotor_speeds_radps=(1100.0,) * 4)
    assert dyn.update_supply(0.02) < v_hover  # more load, more sag
    dyn.set_state(rotor_speeds_radps=w)
    v_start = dyn.update_supply(0.02)
    for _ in range(600 * 50):  # ten minutes of hover on a 1 A h pack
        dyn.update_supply(0.02)
    assert bat.charge_fraction < 0.2
    assert dyn.voltage_v < v_start - 1.0
    assert dyn.max_rotor_speed_radps == pytest.approx(72.0 * dyn.voltage_v)


# --- ground contact --------------------------------------------------------------------------


def test_rests_on_the_ground_and_takes_off_only_with_enough_thrust():
    dyn = QuadrotorDynamics(AF, position_ned_m=(1.0, 2.0, 0.0))
    assert fresh(dyn).landed
    assert dyn.rotor_speeds == (0.0, 0.0, 0.0, 0.0)
    run(dyn, 2.0)
    assert dyn.position == (1.0, 2.0, 0.0)
    w = dyn.hover_rotor_speeds()
    run(dyn, 2.0, cmd=tuple(x * 0.99 for x in w))  # 2 % short of the weight
    assert fresh(dyn).landed
    assert dyn.position[2] == 0.0
    run(dyn, 1.0, cmd=tuple(x * 1.05 for x in w))  # 10 % over it
    assert not dyn.landed
    assert dyn.position[2] < 0.0
    assert dyn.velocity[2] < 0.0


def test_a_falling_vehicle_lands_and_never_goes_through_the_floor():
    dyn = QuadrotorDynamics(AF, position_ned_m=(0.0, 0.0, -30.0), body_rates_rps=(1.0, 0.5, 0.2))
    dyn.set_state(rotor_speeds_radps=(0, 0, 0, 0))
    for _ in range(2000):
        dyn.step(0.0, 0.0, 0.0, 0.0, 3.0, 0.0, 0.0)
        assert dyn.position[2] <= 0.0
    assert dyn.landed
    assert dyn.velocity == (0.0, 0.0, 0.0)
    qw, qx, qy, qz = dyn.quaternion
    assert qx == qy == 0.0  # levelled on its gear
    assert qw * qw + qz * qz == pytest.approx(1.0)


finite = st.floats(-1e12, 1e12) | st.just(math.nan)


@settings(max_examples=40, deadline=None)
@given(
    st.lists(st.tuples(finite, finite, finite, finite), min_size=1, max_size=60),
    st.tuples(st.floats(-30, 30), st.floats(-30, 30), st.floats(-10, 10)),
    st.floats(-40.0, 0.0),
)
def test_any_rotor_commands_keep_the_state_physical(cmds, wind, z0):
    dyn = QuadrotorDynamics(AF, position_ned_m=(0.0, 0.0, z0), body_rates_rps=(0.3, -0.2, 0.1))
    for cmd in cmds:
        for _ in range(5):
            dyn.step(*cmd, *wind)
            x = dyn.x
            assert all(math.isfinite(c) for c in x)
            assert x[2] <= 0.0
            assert math.sqrt(sum(c * c for c in x[6:10])) == pytest.approx(1.0, abs=1e-12)
            assert all(0.0 <= w <= dyn.max_rotor_speed_radps for w in dyn.rotor_speeds)
