"""The session's shortcuts change nothing: the world read lazily is the world advanced every
tick, and an idle schedule or broadcaster returns what the full scan would."""

from __future__ import annotations

import math

import numpy as np
import pytest

from companion.mission.models import BouncingMotion, ObstacleConfig
from companion.mission.world import World
from sim_bridge.autopilot.telemetry import Schedule
from sim_bridge.scenario import load_scenario
from sim_bridge.session import SessionConfig, SitlSession

PAPER = load_scenario("paper")


def _with_bouncer(scenario):
    bouncer = ObstacleConfig(
        id="bouncer",
        center_ned_m=(20.0, 5.0, -10.0),
        radius_m=1.0,
        motion=BouncingMotion(velocity_ned_mps=(9.0, -7.0, 3.0)),
    )
    return scenario.model_copy(update={"obstacles": [*scenario.obstacles, bouncer]})


@pytest.mark.parametrize("scenario", [PAPER, _with_bouncer(PAPER)], ids=["closed", "bouncing"])
def test_the_world_read_through_the_session_is_the_world_advanced_every_tick(scenario):
    sess = SitlSession(scenario, SessionConfig(), n_links=1)
    ref = World(scenario.obstacles, scenario.workspace)
    tick_us = round(sess.config.sitl.tick_s * 1e6)
    t_us = 0
    for frame in range(1, 400):
        sess.advance(frame * 0.02)
        while t_us < round(sess.t_s * 1e6):  # the autopilot's ticks, in its own arithmetic
            t_us += tick_us
            ref.advance_to(t_us * 1e-6)
        if frame % 37 == 0:
            got, want = sess.world.snapshot(), ref.snapshot()
            assert sess.world.t_s == sess.t_s
            assert np.array_equal(got.center_ned_m, want.center_ned_m)
            assert np.array_equal(got.velocity_ned_mps, want.velocity_ned_mps)
        sess.outgoing()  # the broadcasts read the world too


def _full_scan_due(streams: dict[int, list[float]], now: float) -> list[int]:
    """The schedule's rule without its shortcut (reference)."""
    out = []
    for mid, s in streams.items():
        interval, nxt = s
        if now + 1e-9 >= nxt:
            out.append(mid)
            periods = max(1, math.floor((now - nxt) / interval + 1e-9) + 1)
            s[1] = nxt + periods * interval
    return out


def test_the_schedule_shortcut_matches_the_full_scan_through_interval_changes():
    rng = np.random.default_rng(4)
    defaults = {0: 1.0, 30: 0.1, 32: 0.02, 74: 0.25}
    sched = Schedule(dict(defaults))
    ref = {k: [v, 0.0] for k, v in defaults.items()}
    t = 0.0
    for step in range(5000):
        t += float(rng.choice([0.001, 0.01, 0.02, 0.3]))
        if step % 97 == 0:
            mid = int(rng.choice([30, 32, 74, 141]))
            interval_us = float(rng.choice([-1.0, 0.0, 5000.0, 33333.0, 200000.0]))
            assert sched.set_interval_us(mid, interval_us, t)
            if interval_us == -1:
                ref.pop(mid, None)
            elif interval_us == 0:
                if mid in defaults:
                    ref[mid] = [defaults[mid], t]
                else:
                    ref.pop(mid, None)
            else:
                ref[mid] = [interval_us * 1e-6, t]
        assert sched.due(t) == _full_scan_due(ref, t)


def test_an_idle_broadcaster_would_have_sent_nothing():
    from sim_bridge.broadcast import BroadcastConfig, ObstacleBroadcaster

    world = World(PAPER.obstacles, PAPER.workspace)
    cast = ObstacleBroadcaster.for_obstacles(PAPER.obstacles, config=BroadcastConfig())
    pose = (np.array([30.0, 0.0, -5.0]), np.array([1.0, 0.0, 0.0, 0.0]))
    rng = np.random.default_rng(9)
    t = 0.0
    idle = busy = 0
    for _ in range(3000):
        t += float(rng.choice([0.0, 0.001, 0.01, 0.02, 0.07]))
        world.advance_to(t)
        was_idle = cast.idle_at(t)
        out = cast.step(t, world.snapshot(), *pose)
        if was_idle:
            idle += 1
            assert out.messages == []
            assert out.payload is None
        else:
            busy += 1
    assert idle > 1000
    assert busy > 100
