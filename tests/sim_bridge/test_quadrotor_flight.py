"""The quadrotor plant in closed loop: step responses, wind, setpoint modes, safety properties."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from sim_bridge.plant import Plant, TargetLocalNed
from sim_bridge.vehicle.airframe import default_airframe
from sim_bridge.vehicle.quadrotor import QuadrotorPlant
from sim_bridge.wind import DrydenConfig, WindConfig, build_wind

AF = default_airframe()
G = 9.80665
NAN = math.nan
DT = 0.02
CALM = WindConfig()
PAPER_WIND = WindConfig(
    mean_ned_mps=(8.0, 6.0, 0.0), variation_std_ned_mps=(1.5, 1.5, 0.5), correlation_time_s=8.0
)


def vel(x, y, z, acc=(NAN, NAN, NAN)):
    return TargetLocalNed(velocity_mps=np.array([x, y, z]), accel_mps2=np.array(acc))


def fly(plant, target, seconds, wind):
    return [plant.step(target, DT, wind) for _ in range(round(seconds / DT))]


def step_response(axis_dir, wind_cfg=CALM, amp=2.0):
    """Overshoot (fraction) and 5 % settling time (s) of a velocity step from hover."""
    plant = QuadrotorPlant.from_config(initial_position_ned_m=(0.0, 0.0, -30.0))
    wind = build_wind(wind_cfg, 3)
    fly(plant, vel(0.0, 0.0, 0.0), 10.0, wind)  # trimmed in the wind
    d = np.asarray(axis_dir, dtype=float) / np.linalg.norm(axis_dir)
    states = fly(plant, vel(*(amp * d)), 5.0, wind)
    y = np.array([s.velocity_ned_mps @ d for s in states]) / amp
    t = np.arange(1, len(y) + 1) * DT
    outside = np.nonzero(np.abs(y - 1.0) > 0.05)[0]
    settle = t[outside[-1]] if len(outside) else 0.0
    return y.max() - 1.0, settle


def test_the_plant_protocol_is_implemented():
    plant: Plant = QuadrotorPlant.from_config(initial_position_ned_m=np.array([1.0, 2.0, -3.0]))
    st0 = plant.state
    assert st0.t_s == 0.0
    assert st0.position_ned_m.tolist() == [1.0, 2.0, -3.0]
    assert not st0.landed
    s = plant.step(TargetLocalNed(hold=True), DT, build_wind(CALM, 0))
    assert s is plant.state
    assert s.t_s == pytest.approx(DT)
    assert s.quaternion_wxyz.shape == (4,)


def test_starts_in_hover_and_holding_needs_mg():
    plant = QuadrotorPlant.from_config(initial_position_ned_m=(0.0, 0.0, -10.0))
    fly(plant, TargetLocalNed(hold=True), 5.0, build_wind(CALM, 0))
    assert np.allclose(plant.state.position_ned_m, (0.0, 0.0, -10.0), atol=1e-6)
    assert plant.dynamics.thrust_n() == pytest.approx(AF.body.mass_kg * G, rel=1e-6)
    assert plant.physics_steps == round(5.0 * AF.physics.rate_hz)


def test_starts_trimmed_for_the_wind_it_meets():
    from sim_bridge.vehicle.performance import trim_in_wind

    plant = QuadrotorPlant.from_config(initial_position_ned_m=(0.0, 0.0, -20.0))
    states = fly(
        plant, TargetLocalNed(hold=True), 5.0, build_wind(WindConfig(mean_ned_mps=(8, 6, 0)), 0)
    )
    err = [np.linalg.norm(s.position_ned_m - (0.0, 0.0, -20.0)) for s in states]
    assert max(err) < 0.02  # no start-up transient: it was already leaning into the wind
    assert states[0].tilt_rad == pytest.approx(trim_in_wind(AF, 10.0).tilt_rad, abs=1e-3)
    # the integrators hold the drag (per unit mass), by hand: the 10 m/s airspeed splits into
    # body x (cos th) and body z (sin th), each with its own drag, projected back horizontally
    th = trim_in_wind(AF, 10.0).tilt_rad
    fx_b = (0.25 + 0.0245 * 10.0) * 10.0 * math.cos(th)
    fz_b = (0.30 + 0.061 * 10.0) * 10.0 * math.sin(th)
    drag_h = fx_b * math.cos(th) + fz_b * math.sin(th)
    ix, iy, _ = plant.controller.position.integrals
    assert math.hypot(ix, iy) * AF.body.mass_kg == pytest.approx(drag_h, rel=1e-3)
    assert iy / ix == pytest.approx(6.0 / 8.0, rel=1e-3)


@pytest.mark.parametrize(
    "axis_dir",
    [(1, 0, 0), (0, -1, 0), (1, 1, 0), (0, 0, -1), (0, 0, 1)],
    ids=["north", "west", "diagonal", "climb", "descend"],
)
def test_a_2_mps_velocity_step_has_under_10pct_overshoot_and_settles_in_2_s(axis_dir):
    overshoot, settle = step_response(axis_dir)
    assert overshoot < 0.10
    assert settle < 2.0


@pytest.mark.parametrize("wind_n", [-10.0, 10.0], ids=["headwind", "tailwind"])
def test_the_step_figures_hold_in_a_10_mps_wind(wind_n):
    overshoot, settle = step_response((1, 0, 0), WindConfig(mean_ned_mps=(wind_n, 0.0, 0.0)))
    assert overshoot < 0.10
    assert settle < 2.0


def test_the_thrust_limit_of_eq_3_caps_the_commanded_climb():
    from sim_bridge.vehicle.performance import climb_rate_limit_mps

    pos = AF.controller.position.model_copy(update={"max_climb_mps": 50.0})
    af = AF.model_copy(update={"controller": AF.controller.model_copy(update={"position": pos})})
    plant = QuadrotorPlant.from_config(af, initial_position_ned_m=(0.0, 0.0, -10.0))
    states = fly(plant, vel(0.0, 0.0, -30.0), 15.0, build_wind(CALM, 0))
    climb = np.array([-s.velocity_ned_mps[2] for s in states])
    cap = climb_rate_limit_mps(af)  # every rotor at k_v V_max: F_t = k_t V_max
    assert climb.max() <= cap
    # the controller asks for its maximum collective thrust and gets that climb rate
    ctl_cap = climb_rate_limit_mps(af, af.controller.thrust.max_thrust_fraction * af.max_thrust_n)
    assert climb[-1] == pytest.approx(ctl_cap, rel=0.01)
    assert ctl_cap > 0.9 * cap


def test_position_step_settles_without_overshoot():
    plant = QuadrotorPlant.from_config(initial_position_ned_m=(0.0, 0.0, -20.0))
    target = TargetLocalNed(position_m=np.array([5.0, 0.0, -20.0]))
    states = fly(plant, target, 10.0, build_wind(CALM, 0))
    x = np.array([s.position_ned_m[0] for s in states])
    assert x.max() < 5.0 * 1.05
    assert abs(x[-1] - 5.0) < 0.02


def test_holds_position_against_the_paper_wind_with_turbulence():
    cfg = PAPER_WIND.model_copy(update={"dryden": DrydenConfig()})
    plant = QuadrotorPlant.from_config(initial_position_ned_m=(0.0, 0.0, -20.0))
    states = fly(plant, TargetLocalNed(hold=True), 60.0, build_wind(cfg, 11))
    err = np.array([np.linalg.norm(s.position_ned_m - (0.0, 0.0, -20.0)) for s in states])
    winds = np.array([np.linalg.norm(s.wind_ned_mps[:2]) for s in states])
    assert winds.mean() == pytest.approx(10.0, abs=3.5)  # it really is a 10 m/s wind
    assert err[round(5.0 / DT) :].max() < 1.0  # after the start-up transient
    assert np.sqrt(np.mean(err[round(5.0 / DT) :] ** 2)) < 0.4  # gusts to 20 m/s in this run
    # a steady 10 m/s wind: no steady-state error (integrator), leaning into the wind
    plant = QuadrotorPlant.from_config(initial_position_ned_m=(0.0, 0.0, -20.0))
    steady = build_wind(WindConfig(mean_ned_mps=(8, 6, 0)), 0)
    s = fly(plant, TargetLocalNed(hold=True), 30.0, steady)
    assert np.linalg.norm(s[-1].position_ned_m - (0.0, 0.0, -20.0)) < 0.01
    assert s[-1].tilt_rad == pytest.approx(0.325, abs=0.01)  # the trim: about 18.6 deg


def test_tracks_velocity_with_acceleration_feed_forward():
    def rms_error(feed_forward):
        plant = QuadrotorPlant.from_config(initial_position_ned_m=(0.0, 0.0, -20.0))
        wind = build_wind(PAPER_WIND, 5)
        w = 2 * math.pi / 8.0  # a 3 m/s circle in 8 s: 2.4 m/s^2 of centripetal acceleration
        fly(plant, vel(0.0, 3.0, 0.0), 10.0, wind)
        errs = []
        for k in range(round(16.0 / DT)):
            t = k * DT
            v = (3.0 * math.sin(w * t), 3.0 * math.cos(w * t), 0.0)
            a = (3.0 * w * math.cos(w * t), -3.0 * w * math.sin(w * t), 0.0)
            s = plant.step(vel(*v, acc=a if feed_forward else (NAN,) * 3), DT, wind)
            errs.append(np.linalg.norm(s.velocity_ned_mps - v))
        return float(np.sqrt(np.mean(np.square(errs))))

    with_ff = rms_error(feed_forward=True)
    # what is left is the attitude loop's lag (about 0.1 s) times the acceleration
    assert with_ff < 0.35
    assert with_ff < 0.6 * rms_error(feed_forward=False)


def test_hold_brakes_and_stays():
    plant = QuadrotorPlant.from_config(initial_position_ned_m=(0.0, 0.0, -20.0))
    wind = build_wind(CALM, 0)
    fly(plant, vel(5.0, 0.0, 0.0), 4.0, wind)
    p_brake = plant.state.position_ned_m.copy()
    states = fly(plant, TargetLocalNed(hold=True), 8.0, wind)
    stop = p_brake[0] + 25.0 / (2 * AF.controller.position.brake_accel_mps2)
    assert np.linalg.norm(states[-1].velocity_ned_mps) < 0.02
    assert states[-1].position_ned_m[0] == pytest.approx(stop, abs=0.05)
    assert states[-1].position_ned_m[2] == pytest.approx(-20.0, abs=0.05)


def test_yaw_and_yaw_rate_setpoints():
    plant = QuadrotorPlant.from_config(initial_position_ned_m=(0.0, 0.0, -20.0))
    wind = build_wind(CALM, 0)
    target = TargetLocalNed(velocity_mps=np.zeros(3), yaw_rad=1.5)
    yaws = [plant.yaw_rad for _ in fly(plant, target, 4.0, wind)]
    assert max(yaws) < 1.5 * 1.1
    assert yaws[-1] == pytest.approx(1.5, abs=0.01)
    fly(plant, TargetLocalNed(velocity_mps=np.zeros(3), yaw_rate_rps=0.5), 2.0, wind)
    q = plant.state.quaternion_wxyz
    r_body = plant.dynamics.body_rates[2]
    assert r_body == pytest.approx(0.5, abs=0.02)
    assert abs(q[1]) < 0.01
    assert abs(q[2]) < 0.01


def test_takes_off_from_the_ground_and_lands_again():
    plant = QuadrotorPlant.from_config(initial_position_ned_m=(0.0, 0.0, 0.0))
    wind = build_wind(CALM, 0)
    assert plant.state.landed
    s = fly(plant, TargetLocalNed(hold=True), 2.0, wind)[-1]
    assert s.landed  # holding on the ground: it stays there
    s = fly(plant, TargetLocalNed(position_m=np.array([0.0, 0.0, -5.0])), 8.0, wind)[-1]
    assert not s.landed
    assert s.position_ned_m[2] == pytest.approx(-5.0, abs=0.05)
    states = fly(plant, vel(0.0, 0.0, 1.0), 10.0, wind)
    assert states[-1].landed
    assert all(st.position_ned_m[2] <= 0.0 for st in states)
    assert plant.controller.position.integrals == (0.0, 0.0, 0.0)  # reset on the ground


def test_a_run_is_a_deterministic_function_of_its_seeds():
    rotors = AF.rotors.model_copy(update={"thrust_scatter_fraction": 0.03})
    af = AF.model_copy(update={"rotors": rotors})
    cfg = PAPER_WIND.model_copy(update={"dryden": DrydenConfig()})

    def run(seed):
        plant = QuadrotorPlant.from_config(af, initial_position_ned_m=(0.0, 0.0, -20.0), seed=seed)
        return fly(plant, vel(2.0, 1.0, 0.0), 5.0, build_wind(cfg, 4))[-1].position_ned_m

    assert run(1).tolist() == run(1).tolist()
    assert run(1).tolist() != run(2).tolist()


extreme = st.floats(-1e9, 1e9) | st.just(NAN)


@settings(max_examples=30, deadline=None)
@given(
    st.lists(
        st.tuples(
            st.tuples(extreme, extreme, extreme),
            st.tuples(extreme, extreme, extreme),
            st.tuples(extreme, extreme, extreme),
            extreme,
            extreme,
            st.booleans(),
        ),
        min_size=1,
        max_size=8,
    ),
    st.floats(-30.0, 0.0),
)
def test_any_finite_target_keeps_the_vehicle_sane(targets, z0):
    plant = QuadrotorPlant.from_config(initial_position_ned_m=(0.0, 0.0, z0))
    wind = build_wind(PAPER_WIND, 0)
    for p, v, a, yaw, rate, hold in targets:
        target = TargetLocalNed(np.array(p), np.array(v), np.array(a), yaw, rate, hold)
        for _ in range(10):
            s = plant.step(target, DT, wind)
            for arr in (s.position_ned_m, s.velocity_ned_mps, s.accel_ned_mps2, s.quaternion_wxyz):
                assert np.all(np.isfinite(arr))
            assert s.position_ned_m[2] <= 0.0
            assert np.linalg.norm(s.quaternion_wxyz) == pytest.approx(1.0, abs=1e-12)
            w_max = plant.dynamics.max_rotor_speed_radps
            assert all(0.0 <= c <= w_max * (1 + 1e-12) for c in plant.last_rotor_commands)
            assert all(0.0 <= w <= w_max for w in plant.dynamics.rotor_speeds)


def test_disarmed_rotors_stop_and_the_vehicle_falls_or_rests():
    """The SITL's disarm: motors off. On the ground it rests; in the air it falls."""
    import numpy as np

    from sim_bridge.plant import TargetLocalNed
    from sim_bridge.vehicle.quadrotor import QuadrotorPlant
    from sim_bridge.wind import WindConfig, build_wind

    calm = build_wind(WindConfig(), 0)
    ground = QuadrotorPlant.from_config(None, initial_position_ned_m=(0.0, 0.0, 0.0))
    ground.set_motors_enabled(False)
    up = TargetLocalNed(velocity_mps=np.array([0.0, 0.0, -2.0]))
    for _ in range(100):
        st = ground.step(up, 0.02, calm)
    assert st.landed
    assert st.position_ned_m[2] == 0.0
    assert ground.last_rotor_commands == (0.0, 0.0, 0.0, 0.0)
    air = QuadrotorPlant.from_config(None, initial_position_ned_m=(0.0, 0.0, -50.0))
    air.set_motors_enabled(False)
    calm2 = build_wind(WindConfig(), 0)
    for _ in range(50):  # 1 s
        st = air.step(TargetLocalNed(hold=True), 0.02, calm2)
    assert st.velocity_ned_mps[2] > 7.0  # falling (rotors spinning down, drag small)
