"""Benchmark of the quadrotor plant: physics steps per second (for ``companion bench``).

One step is what the plant does ``physics.rate_hz`` times per simulated second: the
controller's inner loop (attitude, rate, mixer) and one RK4 step of the dynamics, with the
outer loop (position, velocity, supply) and the wind sample amortised over the steps they
cover, exactly as in a scenario run. The vehicle flies a steady velocity setpoint in the
paper's 10 m/s mean wind with its random variation. The run is timed in chunks of 125
steps (a few ms) and the fastest chunk is reported, as ``timeit`` advises: it is the least
disturbed sample on a shared machine (``best=False`` gives the plain average). This module
reads the wall clock; the plant it measures does not.
"""

from __future__ import annotations

import time

import numpy as np

from sim_bridge.plant import TargetLocalNed
from sim_bridge.vehicle.airframe import AirframeConfig
from sim_bridge.vehicle.quadrotor import QuadrotorPlant
from sim_bridge.wind import WindConfig, build_wind

__all__ = ["measure_physics_steps_per_s"]


def measure_physics_steps_per_s(
    seconds: float = 2.0, airframe: AirframeConfig | None = None, *, best: bool = True
) -> float:
    """Vehicle steps per wall-clock second over about ``seconds``: the fastest chunk
    (``best``), or the average over the whole run."""
    plant = QuadrotorPlant.from_config(airframe, initial_position_ned_m=(0.0, 0.0, -20.0))
    wind = build_wind(
        WindConfig(mean_ned_mps=(8.0, 6.0, 0.0), variation_std_ned_mps=(1.5, 1.5, 0.5)), 7
    )
    target = TargetLocalNed(
        velocity_mps=np.array([2.0, -1.0, 0.0]), accel_mps2=np.array([0.0, 0.0, 0.0])
    )
    dt = 0.02
    for _ in range(50):  # warm up (first-call costs, controller transient)
        plant.step(target, dt, wind)
    n_start = plant.physics_steps
    t_start = time.perf_counter()
    rate_best = 0.0
    elapsed = 0.0
    while elapsed < seconds:
        n0 = plant.physics_steps
        t0 = time.perf_counter()
        for _ in range(25):  # 0.5 s simulated, 125 steps at 250 Hz: about 2-3 ms
            plant.step(target, dt, wind)
        t1 = time.perf_counter()
        rate_best = max(rate_best, (plant.physics_steps - n0) / (t1 - t0))
        elapsed = t1 - t_start
    return rate_best if best else (plant.physics_steps - n_start) / elapsed
