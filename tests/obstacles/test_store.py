"""The obstacle store: merge by id, TTL, static entries, scans, bounds, the snapshot cache."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from companion.mission.models import ObstacleConfig
from companion.obstacles.store import Obstacle, ObstacleStore, ObstacleStoreError
from companion.planner.types import ObstacleSet
from tests.fresh import fresh


def ob(oid: str, x: float = 0.0, r: float = 1.0, v: float = 0.0) -> Obstacle:
    return Obstacle(oid, (x, 0.0, -2.0), r, (v, 0.0, 0.0))


def store(**over) -> ObstacleStore:
    return ObstacleStore(**{"default_ttl_s": 1.0, "max_obstacles": 100, **over})


def test_constructor_validates() -> None:
    for bad in (
        {"default_ttl_s": 0.0},
        {"default_ttl_s": math.nan},
        {"max_obstacles": 0},
        {"max_obstacles": True},
        {"max_obstacles": 1.5},
    ):
        with pytest.raises(ObstacleStoreError):
            store(**bad)
    with pytest.raises(TypeError):
        ObstacleStore(1.0, 10)  # type: ignore[call-arg]  # the misuse under test


def test_upsert_and_snapshot_from_set_and_iterable() -> None:
    s = store()
    oset = ObstacleSet.from_lists(
        ["a", "b"],
        [(1, 2, 3), (4, 5, 6)],
        [0.5, 0.7],
        velocities=[(1, 0, 0), (0, 0, 0)],
        half_heights=[0, 2],
    )
    assert s.upsert("mqtt", oset, 0.0) == 2
    assert s.upsert("adsb", [ob("c", 9.0)], 0.0) == 1
    snap = s.snapshot(0.0)
    assert snap.ids == ("a", "b", "c")
    np.testing.assert_array_equal(snap.center_ned_m[1], (4, 5, 6))
    np.testing.assert_array_equal(snap.half_height_m, (0, 2, 0))
    assert not snap.center_ned_m.flags.writeable
    assert s.source_stats("mqtt").obstacles == 2
    assert s.source_of("c") == "adsb"


def test_same_id_from_two_sources_is_one_obstacle_newest_wins() -> None:
    s = store()
    s.upsert("mqtt", [ob("x", 1.0)], 0.0)
    s.upsert("adsb", [ob("x", 2.0)], 0.1)
    snap = s.snapshot(0.1)
    assert snap.ids == ("x",)
    assert snap.center_ned_m[0, 0] == 2.0
    assert s.source_of("x") == "adsb"
    # a late, out-of-order report does not replace the newer one
    assert s.upsert("mqtt", [ob("x", 3.0)], 0.05) == 0
    assert s.source_stats("mqtt").rejected == 1
    assert s.snapshot(0.1).center_ned_m[0, 0] == 2.0


def test_ttl_expiry_default_call_and_per_obstacle() -> None:
    s = store(default_ttl_s=1.0)
    s.upsert("a", [ob("d")], 0.0)
    s.upsert("a", [ob("long")], 0.0, ttl_s=5.0)
    s.upsert("a", [ob("p1"), ob("p2")], 0.0, ttl_s=[0.5, None])
    assert set(s.snapshot(0.4).ids) == {"d", "long", "p1", "p2"}
    assert set(s.snapshot(0.5).ids) == {"d", "long", "p2"}  # expires at exactly now + ttl
    assert set(s.snapshot(1.0).ids) == {"long"}
    s.upsert("a", [ob("long")], 4.0)  # refreshed: default TTL from now
    assert set(s.snapshot(4.9).ids) == {"long"}
    assert s.snapshot(5.0).ids == ()
    assert s.source_stats("a").expired == 4
    with pytest.raises(ObstacleStoreError):
        s.upsert("a", [ob("q")], 0.0, ttl_s=[1.0, 2.0])
    with pytest.raises(ObstacleStoreError):
        s.upsert("a", [ob("q")], 0.0, ttl_s=-1.0)
    with pytest.raises(ObstacleStoreError):
        s.upsert("a", [ob("q")], math.nan)


def test_static_never_expire_and_are_not_overridden() -> None:
    s = store()
    cfg = [
        ObstacleConfig(id="pole", center_ned_m=(5, 0, -3), radius_m=0.5, half_height_m=3),
        ObstacleConfig(
            id="walker",
            center_ned_m=(0, 0, 0),
            radius_m=1,
            motion={"kind": "linear", "velocity_ned_mps": (1, 0, 0)},
        ),
    ]
    assert not fresh(s).moving_expected
    s.set_static(cfg)
    assert s.moving_expected  # the moving one is expected from a feed, not stored
    assert s.snapshot(0.0).ids == ("pole",)
    assert s.snapshot(1e9).ids == ("pole",)
    assert s.upsert("mqtt", [ob("pole", 99.0)], 1.0) == 0
    # a feed reporting the configured pole too is normal: shadowed, not an error
    assert s.source_stats("mqtt").rejected == 0
    assert s.source_stats("mqtt").static_shadowed == 1
    assert s.snapshot(1.0).center_ned_m[0, 0] == 5.0
    assert s.source_of("pole") == "config"
    with pytest.raises(ObstacleStoreError):
        s.set_static([Obstacle("a", (0, 0, 0), 1.0), Obstacle("a", (1, 0, 0), 1.0)])
    with pytest.raises(ObstacleStoreError):
        s.set_static([Obstacle("a", (math.nan, 0, 0), 1.0)])
    with pytest.raises(ObstacleStoreError):
        store(max_obstacles=1).set_static([ob("a"), ob("b")])


def test_bad_values_are_counted_and_skipped() -> None:
    s = store()
    bad = [
        Obstacle("nan", (math.nan, 0, 0), 1.0),
        Obstacle("inf-v", (0, 0, 0), 1.0, (math.inf, 0, 0)),
        Obstacle("r0", (0, 0, 0), 0.0),
        Obstacle("hh", (0, 0, 0), 1.0, half_height_m=-1.0),
        Obstacle("", (0, 0, 0), 1.0),
        Obstacle("ctl\x00", (0, 0, 0), 1.0),
        Obstacle("far", (2e6, 0, 0), 1.0),
        ob("ok"),
        ob("ok", 5.0),  # repeated in one call: the first is taken
    ]
    assert s.upsert("m", bad, 0.0) == 1
    assert s.source_stats("m").rejected == 8
    assert s.snapshot(0.0).ids == ("ok",)
    assert s.snapshot(0.0).center_ned_m[0, 0] == 0.0
    with pytest.raises(ObstacleStoreError):
        s.upsert("m", [("not", "an", "obstacle")], 0.0)  # type: ignore[list-item]
    with pytest.raises(ObstacleStoreError):
        s.upsert("", [], 0.0)


def test_eviction_bound_oldest_dynamic_first() -> None:
    s = store(max_obstacles=3, default_ttl_s=10.0)
    s.set_static([ob("static")])
    s.upsert("a", [ob("o1")], 0.0)
    s.upsert("b", [ob("o2")], 1.0)
    s.upsert("a", [ob("o1")], 2.0)  # refreshed: now o2 is the least recently updated
    s.upsert("c", [ob("o3")], 3.0)
    assert set(s.snapshot(3.0).ids) == {"static", "o1", "o3"}
    assert s.source_stats("b").evicted == 1
    s.set_static([ob("s1"), ob("s2"), ob("s3")])  # the static set fills the store
    assert s.upsert("a", [ob("new")], 3.5) == 0
    assert s.source_stats("a").rejected == 1
    assert len(s) == 3


def test_scan_replaces_the_previous_scan_of_that_source_only() -> None:
    s = store()
    s.upsert("mav", [ob("s0"), ob("s1")], 0.0, scan="sensor-1")
    s.upsert("mav", [ob("t0")], 0.0, scan="sensor-2")
    s.upsert("mav", [ob("single")], 0.0)
    s.upsert("mqtt", [ob("m")], 0.0, scan="sensor-1")  # another source: not affected
    s.upsert("mav", [ob("s1")], 0.1, scan="sensor-1")
    assert set(s.snapshot(0.1).ids) == {"s1", "t0", "single", "m"}
    assert s.source_stats("mav").removed == 1
    s.upsert("mav", [], 0.2, scan="sensor-1")  # an empty scan clears it
    assert set(s.snapshot(0.2).ids) == {"t0", "single", "m"}
    # an entry taken over by another source is that source's now
    s.upsert("adsb", [ob("t0")], 0.3)
    s.upsert("mav", [], 0.3, scan="sensor-2")
    assert "t0" in s.snapshot(0.3).ids
    assert s.remove_source("mqtt") == 1
    assert "m" not in s.snapshot(0.3).ids


def test_snapshot_cache_invalidation() -> None:
    s = store()
    s.upsert("a", [ob("x")], 0.0)
    first = s.snapshot(0.0)
    assert s.snapshot(0.5) is first
    rebuilds = s.stats.rebuilds
    s.upsert("a", [], 0.5)  # nothing new: still cached
    assert s.snapshot(0.5) is first
    s.upsert("a", [ob("x", 2.0)], 0.6)
    second = s.snapshot(0.6)
    assert second is not first
    assert second.center_ned_m[0, 0] == 2.0
    assert s.snapshot(1.0) is second  # not yet expired (0.6 + 1.0)
    assert s.snapshot(1.6).ids == ()
    assert s.stats.rebuilds == rebuilds + 2


def test_feed_lost_detection() -> None:
    s = store()
    assert not s.feed_lost("mqtt", 100.0, 1.0)  # no movers expected: nothing to lose
    s.upsert("mqtt", [ob("still")], 0.0)
    assert not fresh(s).moving_expected
    s.upsert("mqtt", [ob("mover", v=2.0)], 1.0)
    assert s.moving_expected
    assert s.last_update_s("mqtt") == 1.0
    assert not s.feed_lost("mqtt", 1.5, 1.0)
    assert s.feed_lost("mqtt", 2.5, 1.0)
    assert s.feed_lost("adsb", 1.0, 1.0)  # never heard from
    assert s.last_update_s("adsb") is None
    s.expect_moving(False)
    assert not s.feed_lost("mqtt", 2.5, 1.0)
    s.expect_moving()
    assert s.moving_expected


def test_snapshot_cost_when_unchanged() -> None:
    """Measured and printed (-s), not asserted: speed is a benchmark's job (DESIGN.md)."""
    s = store(max_obstacles=1000)
    s.set_static([ob(f"s{i}", float(i)) for i in range(20)])
    s.upsert("m", [ob(f"d{i}", float(i)) for i in range(200)], 0.0, ttl_s=1e3)
    s.snapshot(0.0)
    n = 20_000
    t0 = time.perf_counter()
    for i in range(n):
        s.snapshot(i * 1e-3)
    per_call_us = (time.perf_counter() - t0) / n * 1e6
    t0 = time.perf_counter()
    for i in range(200):
        s.upsert("m", [ob("d0", float(i))], 0.0 + i * 1e-3, ttl_s=1e3)
        s.snapshot(i * 1e-3)
    rebuild_us = (time.perf_counter() - t0) / 200 * 1e6
    print(f"snapshot unchanged: {per_call_us:.2f} us; upsert 1 + rebuild 220: {rebuild_us:.0f} us")
    assert s.stats.rebuilds == 201  # the unchanged calls were served from the cache


ids = st.sampled_from([f"o{i}" for i in range(12)])
finite = st.floats(-1e3, 1e3, allow_nan=False)
anyfloat = st.floats(allow_nan=True, allow_infinity=True)
obstacles = st.builds(
    Obstacle,
    ids,
    st.tuples(st.one_of(finite, anyfloat), finite, finite),
    st.one_of(st.floats(0.01, 10.0), anyfloat),
    st.tuples(finite, finite, finite),
    st.floats(0.0, 5.0),
)
ops = st.lists(
    st.one_of(
        st.tuples(
            st.just("upsert"),
            st.sampled_from(["a", "b", "c"]),
            st.lists(obstacles, max_size=6),
            st.floats(0.0, 2.0),
            st.one_of(st.none(), st.floats(0.1, 3.0)),
            st.one_of(st.none(), st.sampled_from(["s1", "s2"])),
        ),
        st.tuples(st.just("advance"), st.floats(0.0, 2.0)),
        st.tuples(st.just("snapshot")),
    ),
    max_size=40,
)


@settings(max_examples=150)
@given(ops=ops, bound=st.integers(1, 8), statics=st.integers(0, 3))
def test_random_sequences_keep_the_invariants(ops, bound, statics) -> None:
    s = ObstacleStore(default_ttl_s=1.0, max_obstacles=max(bound, statics))
    s.set_static([Obstacle(f"static{i}", (float(i), 0.0, 0.0), 1.0) for i in range(statics)])
    now = 0.0
    last_written: dict[str, float] = {}
    for op in ops:
        if op[0] == "upsert":
            _, src, obs, dt, ttl, scan = op
            now += dt
            s.upsert(src, obs, now, ttl_s=ttl, scan=scan)
            for o in obs:
                last_written[o.id] = now
        elif op[0] == "advance":
            now += op[1]
        snap = s.snapshot(now)
        assert len(set(snap.ids)) == snap.count
        assert snap.count <= max(bound, statics)
        assert all(f"static{i}" in snap.ids for i in range(statics))
        for a in (snap.center_ned_m, snap.velocity_ned_mps, snap.radius_m, snap.half_height_m):
            assert np.isfinite(a).all()
        assert (snap.radius_m > 0).all()
        for oid in snap.ids:  # nothing outlives the longest TTL since it was last written
            if not oid.startswith("static"):
                assert now - last_written[oid] < 3.0 + 1e-9
        assert snap is s.snapshot(now)  # unchanged: the cached object


wild = st.one_of(finite, anyfloat, st.sampled_from([1e6, -1e6, 1e6 + 1, 1e3, 1e3 + 1e-9, 0.0]))
wild_obstacles = st.builds(
    Obstacle,
    st.one_of(ids, st.sampled_from(["", "ctl\x00", "x" * 65, "static0"])),
    st.tuples(wild, wild, wild),
    st.one_of(st.floats(0.01, 10.0), wild),
    st.tuples(wild, wild, wild),
    st.one_of(st.floats(0.0, 5.0), wild, st.just(1e4), st.just(1e4 + 1)),
)


def as_set(obs: list[Obstacle]) -> ObstacleSet:
    n = len(obs)
    return ObstacleSet(
        tuple(o.id for o in obs),
        np.array([o.center_ned_m for o in obs], dtype=np.float64).reshape(n, 3),
        np.array([o.velocity_ned_mps for o in obs], dtype=np.float64).reshape(n, 3),
        np.array([o.radius_m for o in obs], dtype=np.float64).reshape(n),
        np.array([o.half_height_m for o in obs], dtype=np.float64).reshape(n),
    )


@settings(max_examples=100)
@given(
    batches=st.lists(
        st.tuples(
            st.lists(wild_obstacles, min_size=8, max_size=20),  # the array path
            st.floats(0.0, 1.0),
            st.one_of(st.none(), st.sampled_from(["s1", "s2"])),
        ),
        max_size=12,
    )
)
def test_a_set_is_taken_exactly_as_the_same_obstacles_one_by_one(batches) -> None:
    """The array checks of an ObstacleSet (the feeds' fast path, from 8 obstacles on) refuse
    and keep exactly what the one-by-one checks of the same Obstacle values do: same counts,
    same store."""
    one, arrays = store(max_obstacles=12), store(max_obstacles=12)
    for s in (one, arrays):
        s.set_static([Obstacle("static0", (0.0, 0.0, 0.0), 1.0)])
    now = 0.0
    for obs, dt, scan in batches:
        now += dt
        ttls = [0.5 + 0.1 * i for i in range(len(obs))]
        taken = one.upsert("m", obs, now, ttl_s=ttls, scan=scan)
        assert arrays.upsert("m", as_set(obs), now, ttl_s=ttls, scan=scan) == taken
        assert arrays.source_stats("m") == one.source_stats("m")
        a, b = one.snapshot(now), arrays.snapshot(now)
        assert a.ids == b.ids
        for x, y in (
            (a.center_ned_m, b.center_ned_m),
            (a.velocity_ned_mps, b.velocity_ned_mps),
            (a.radius_m, b.radius_m),
            (a.half_height_m, b.half_height_m),
        ):
            np.testing.assert_array_equal(x, y)
        one.expire(now + 0.3)
        arrays.expire(now + 0.3)
