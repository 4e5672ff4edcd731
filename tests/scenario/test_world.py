"""Obstacle motion in simulated time."""

from __future__ import annotations

import math

import pytest
from hypothesis import given
from hypothesis import strategies as st

from companion.mission.models import ObstacleConfig
from companion.mission.world import World
from companion.planner.limits import GeofenceConfig

WS = GeofenceConfig(radius_m=20.0, min_altitude_m=2.0, max_altitude_m=20.0, margin_m=1.0)


def test_static_linear_and_circular_motion():
    obs = [
        ObstacleConfig(id="tree", center_ned_m=(1, 2, -3), radius_m=1.0),
        ObstacleConfig(
            id="line",
            center_ned_m=(0, 0, -5),
            radius_m=0.5,
            motion={"kind": "linear", "velocity_ned_mps": (1.0, -2.0, 0.5)},
        ),
        ObstacleConfig(
            id="circ",
            center_ned_m=(0, 0, -7),
            radius_m=0.5,
            motion={
                "kind": "circular",
                "center_ne_m": (3, 4),
                "radius_m": 5.0,
                "speed_mps": 2.5,
                "clockwise": True,
                "start_angle_deg": 90.0,
            },
        ),
    ]
    w = World(obs, WS)
    w.advance_to(2.0)
    s = w.snapshot()
    assert s.center_ned_m[0].tolist() == [1, 2, -3]
    assert s.center_ned_m[1].tolist() == pytest.approx([2.0, -4.0, -4.0])
    assert s.velocity_ned_mps[1].tolist() == [1.0, -2.0, 0.5]
    th = math.pi / 2 + 0.5 * 2.0  # omega = 2.5 / 5
    assert s.center_ned_m[2].tolist() == pytest.approx(
        [3 + 5 * math.cos(th), 4 + 5 * math.sin(th), -7.0]
    )
    assert math.hypot(*s.velocity_ned_mps[2, :2]) == pytest.approx(2.5)
    with pytest.raises(ValueError, match="back in time"):
        w.advance_to(1.0)


@given(
    st.tuples(st.floats(-8, 8), st.floats(-8, 8), st.floats(-15, -6)),
    st.tuples(st.floats(-6, 6), st.floats(-6, 6), st.floats(-3, 3)),
    st.floats(0.2, 2.0),
)
def test_bouncing_obstacles_stay_inside_the_workspace(p0, v0, radius):
    o = ObstacleConfig(
        id="b",
        center_ned_m=p0,
        radius_m=radius,
        motion={"kind": "bouncing", "velocity_ned_mps": v0},
    )
    w = World([o], WS)
    speed0 = math.dist(v0, (0, 0, 0))
    for k in range(1, 400):
        w.advance_to(k * 0.1)
        c = w.snapshot().center_ned_m[0]
        assert math.hypot(c[0], c[1]) <= WS.radius_m - radius + 1e-6
        assert WS.min_altitude_m + radius - 1e-6 <= -c[2] <= WS.max_altitude_m - radius + 1e-6
        # reflections keep the speed
        assert math.dist(w.snapshot().velocity_ned_mps[0], (0, 0, 0)) == pytest.approx(speed0)


def test_bouncing_is_independent_of_how_often_the_world_is_advanced():
    def run(step: float):
        o = ObstacleConfig(
            id="b",
            center_ned_m=(0, 0, -10),
            radius_m=0.5,
            motion={"kind": "bouncing", "velocity_ned_mps": (5.0, 3.0, 1.0)},
        )
        w = World([o], WS)
        t = 0.0
        while t < 20.0 - 1e-9:
            t = min(20.0, t + step)
            w.advance_to(t)
        return w.snapshot().center_ned_m[0].tolist()

    assert run(0.02) == pytest.approx(run(0.5), abs=1e-9)
