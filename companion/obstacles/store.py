"""One obstacle store, merged by id, with a time-to-live per obstacle (pure).

Theory of operation
-------------------
Every obstacle source (the MQTT feed, MAVLink obstacle messages, the configuration) writes
into one :class:`ObstacleStore`; the planner reads :meth:`ObstacleStore.snapshot` at every
control tick. Time is always an argument (the daemon's monotonic seconds): the store never
reads a clock, and it assumes the times it is given do not go back.

Entries
    An entry is one vertical capsule (:class:`Obstacle`) under a string id, with the
    source that wrote it last, the time of that write and, for dynamic entries, an expiry
    time. **Static** entries (:meth:`ObstacleStore.set_static`, from the configuration)
    never expire and are never evicted.

Merging (one namespace of ids)
    Ids are *not* namespaced by source: an id is one obstacle whoever reports it. The
    latest upsert of an id wins whole (position, velocity, shape, source, TTL): the same
    intruder reported by MQTT and by ADS-B under the same id is one obstacle that follows
    whichever report came last. Sources that do not want to merge choose distinct ids (the
    MAVLink parser prefixes its own). Two exceptions: an id that is static (the operator's
    configuration is not overridden by a feed; counted as ``static_shadowed`` on the writing
    source, not as an error: a perception feed that also reports the configured mast is
    normal), and an upsert whose ``now_s`` is earlier than the entry's last write (a late,
    out-of-order report never replaces a newer one; counted as ``rejected``).

Scans (whole snapshots)
    ``upsert(..., scan=KEY)`` says that the obstacles given are the *whole* current view of
    one sensor or publisher: entries that the same source last wrote under the same scan
    key and that are missing from this call are removed (counted as ``removed``). An MQTT
    message and an OBSTACLE_DISTANCE scan are such snapshots; single OBSTACLE_DISTANCE_3D
    or ADSB_VEHICLE reports are not (no scan key: their entries only expire).

Time to live
    A dynamic entry expires ``ttl`` seconds after its last write: the per-obstacle TTL
    given to :meth:`~ObstacleStore.upsert` (a scalar for the call, or one per obstacle,
    ``None`` meaning the default), else the store's ``default_ttl_s``. :meth:`expire`
    removes expired entries (counted per source as ``expired``); :meth:`snapshot` calls it,
    and skips the scan entirely until the earliest known expiry time is reached.

Bounded memory
    At most ``max_obstacles`` entries (static included). A new dynamic id that finds the
    store full evicts the dynamic entry written longest ago (least recently updated,
    counted as ``evicted`` on its source); if every entry is static the new id is
    rejected. The static set alone may not exceed the bound (:class:`ObstacleStoreError`).

Snapshot
    :meth:`snapshot` returns an :class:`~companion.planner.types.ObstacleSet` (static
    entries first, in configuration order, then dynamic ones, least recently updated
    first) built only when something changed since the last one; otherwise it returns the
    same object. Its arrays are read-only so that no reader can corrupt the cached copy.
    Unchanged, a call costs well under a microsecond (a comparison with the next expiry
    time and a flag test; see the tests' measurement). Positions are as last reported:
    the store does not extrapolate movers (the planner gets their velocities).

Feed loss
    :attr:`moving_expected` is True once the configuration said moving obstacles exist
    (:meth:`expect_moving`, or a moving obstacle in :meth:`set_static`'s input) or once any
    source reported an obstacle with a non-zero velocity; it stays True (a mover that went
    silent is exactly the danger). :meth:`feed_lost` is then True when a source has not
    written for ``timeout_s``: the daemon's cue to cap speed.

Validation: values from outside are checked per obstacle (finite numbers, positive radius,
non-negative half height, ids of 1 to 64 characters without control characters, one
obstacle per id per call); a bad one is counted as ``rejected`` and skipped, never raised.
Misuse by the caller (non-finite time, a bad TTL, a bad bound) raises
:class:`ObstacleStoreError`.
"""

from __future__ import annotations

import math
import re
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, replace
from typing import Final

import numpy as np

from companion.mission.models import ObstacleConfig
from companion.obstacles.schema import ObstacleFeedError
from companion.planner.types import FloatArray, ObstacleSet

__all__ = [
    "MAX_ABS_COORD_M",
    "Obstacle",
    "ObstacleStore",
    "ObstacleStoreError",
    "SourceStats",
    "StoreStats",
]

#: Coordinates, speeds and sizes beyond these are refused (no sane source reaches them).
MAX_ABS_COORD_M: Final = 1.0e6
_MAX_ABS_SPEED_MPS: Final = 1.0e3
_MAX_RADIUS_M: Final = 1.0e3
_MAX_HALF_HEIGHT_M: Final = 1.0e4
_MAX_TTL_S: Final = 1.0e6
#: from this many obstacles on, an ObstacleSet's values are checked as arrays (below it
#: numpy's per-call overhead makes one by one faster: 5 us for one obstacle, 16 us as arrays)
_ARRAY_CHECKS_FROM: Final = 8
_ID_RE: Final = re.compile(r"^[^\x00-\x1f\x7f-\x9f]{1,64}$")

Vec3 = tuple[float, float, float]


class ObstacleStoreError(ObstacleFeedError):
    """The store was misused (a bug in the caller, never bad outside input)."""


@dataclass(frozen=True, slots=True)
class Obstacle:
    """One vertical capsule (see :class:`~companion.planner.types.ObstacleSet`)."""

    id: str
    center_ned_m: Vec3
    radius_m: float
    velocity_ned_mps: Vec3 = (0.0, 0.0, 0.0)
    half_height_m: float = 0.0


@dataclass(slots=True)
class SourceStats:
    """Counters of one source (``source`` is the name given to :meth:`ObstacleStore.upsert`)."""

    updates: int = 0  # upsert calls
    obstacles: int = 0  # obstacles accepted (new or refreshed)
    rejected: int = 0  # obstacles refused: bad values, out of order, store full
    static_shadowed: int = 0  # reports of a configured (static) id: the configuration wins
    expired: int = 0  # entries of this source that outlived their TTL
    removed: int = 0  # entries dropped because a newer scan of theirs no longer had them
    evicted: int = 0  # entries dropped to make room (the store was full)
    last_update_s: float | None = None


@dataclass(slots=True)
class StoreStats:
    """Store-wide counters."""

    rebuilds: int = 0  # snapshots built (the others were served from the cache)


@dataclass(slots=True)
class _Entry:
    source: str
    scan: str | None
    center: Vec3
    velocity: Vec3
    radius: float
    half_height: float
    updated_s: float
    expires_s: float  # inf for static entries


def _finite_vec(v: object, bound: float) -> Vec3 | None:
    try:
        x, y, z = (float(c) for c in v)  # type: ignore[attr-defined]
    except (TypeError, ValueError):
        return None
    if all(math.isfinite(c) and abs(c) <= bound for c in (x, y, z)):
        return (x, y, z)
    return None


def _check_time(name: str, t: float) -> float:
    try:
        ok = math.isfinite(t)
    except TypeError:
        ok = False
    if not ok or isinstance(t, bool):
        raise ObstacleStoreError(f"{name} = {t!r}: must be a finite number of seconds")
    return float(t)


def _check_ttl(name: str, ttl: float) -> float:
    if isinstance(ttl, bool) or not isinstance(ttl, int | float) or not 0.0 < ttl <= _MAX_TTL_S:
        raise ObstacleStoreError(f"{name} = {ttl!r}: must be a number in (0, {_MAX_TTL_S:g}] s")
    return float(ttl)


def _entries_of_set(
    source: str, scan: str | None, obs: ObstacleSet, now: float, ttls: list[float]
) -> list[_Entry | None]:
    """:meth:`ObstacleStore._entry` for every obstacle of a set (None: refused), the value
    checks done on the arrays at once: a feed's 100 obstacles in about a fifth of the time
    of one by one (the MQTT payload is applied on the control loop's thread)."""
    c, v = obs.center_ned_m, obs.velocity_ned_mps
    r, h = obs.radius_m, obs.half_height_m
    with np.errstate(invalid="ignore"):  # NaN compares false: refused, as one by one
        ok = (
            (np.abs(c) <= MAX_ABS_COORD_M).all(axis=1)
            & (np.abs(v) <= _MAX_ABS_SPEED_MPS).all(axis=1)
            & (r > 0.0)
            & (r <= _MAX_RADIUS_M)
            & (h >= 0.0)
            & (h <= _MAX_HALF_HEIGHT_M)
        ).tolist()
    out: list[_Entry | None] = []
    append, match = out.append, _ID_RE.match
    for oid, good, cc, vv, rr, hh, ttl in zip(
        obs.ids, ok, c.tolist(), v.tolist(), r.tolist(), h.tolist(), ttls, strict=True
    ):
        if good and isinstance(oid, str) and match(oid) is not None:
            append(_Entry(source, scan, tuple(cc), tuple(vv), rr, hh, now, now + ttl))
        else:
            append(None)
    return out


def _as_obstacles(obstacles: ObstacleSet | Iterable[Obstacle]) -> list[Obstacle]:
    if isinstance(obstacles, ObstacleSet):
        return [
            Obstacle(oid, tuple(c), r, tuple(v), h)
            for oid, c, v, r, h in zip(
                obstacles.ids,
                obstacles.center_ned_m.tolist(),
                obstacles.velocity_ned_mps.tolist(),
                obstacles.radius_m.tolist(),
                obstacles.half_height_m.tolist(),
                strict=True,
            )
        ]
    out = list(obstacles)
    for o in out:
        if not isinstance(o, Obstacle):
            raise ObstacleStoreError(
                f"obstacles: an ObstacleSet or Obstacle values, got a {type(o).__name__}"
            )
    return out


def _static_obstacle(o: object) -> Obstacle | None:
    """One of :meth:`ObstacleStore.set_static`'s inputs as an :class:`Obstacle`; None for a
    configured obstacle with a ``motion`` (not stored)."""
    if isinstance(o, ObstacleConfig):
        if o.moving:
            return None
        return Obstacle(o.id, o.center_ned_m, o.radius_m, (0.0, 0.0, 0.0), o.half_height_m)
    if isinstance(o, Obstacle):
        return o
    raise ObstacleStoreError(
        f"static obstacles: ObstacleConfig or Obstacle, got {type(o).__name__}"
    )


class ObstacleStore:
    """Obstacles from every source, merged by id, with TTL (see the module notes)."""

    def __init__(self, *, default_ttl_s: float, max_obstacles: int) -> None:
        self.default_ttl_s = _check_ttl("default_ttl_s", default_ttl_s)
        if (
            isinstance(max_obstacles, bool)
            or not isinstance(max_obstacles, int)
            or not 1 <= max_obstacles <= 1_000_000
        ):
            raise ObstacleStoreError(
                f"max_obstacles = {max_obstacles!r}: must be an int in [1, 1000000]"
            )
        self.max_obstacles = max_obstacles
        self.stats = StoreStats()
        self._static: dict[str, _Entry] = {}
        self._dynamic: dict[str, _Entry] = {}  # insertion order = least recently updated first
        self._sources: dict[str, SourceStats] = {}
        self._next_expiry_s = math.inf
        self._dirty = True
        self._snapshot = ObstacleSet.empty()
        self._moving_expected = False

    # -- configuration ------------------------------------------------------------------------

    def set_static(self, obstacles: Iterable[ObstacleConfig | Obstacle]) -> None:
        """Replace the static obstacles (never expire): motionless configured ones.

        A configured obstacle with a ``motion`` is not stored (its position must come from
        a feed) but makes :attr:`moving_expected` True. Raises :class:`ObstacleStoreError`
        for a bad value, a repeated id or more than ``max_obstacles`` of them; a dynamic
        entry with a now static id is dropped.
        """
        entries: dict[str, _Entry] = {}
        movers = False
        for o in obstacles:
            ob = _static_obstacle(o)
            if ob is None:  # a configured mover: its position comes from a feed
                movers = True
                continue
            entry = self._entry("config", None, ob, 0.0, math.inf)
            if entry is None:
                raise ObstacleStoreError(f"static obstacle {ob!r}: a value breaks a rule")
            if ob.id in entries:
                raise ObstacleStoreError(f"static obstacle id {ob.id!r} is repeated")
            entries[ob.id] = entry
        if len(entries) > self.max_obstacles:
            raise ObstacleStoreError(
                f"{len(entries)} static obstacles, over max_obstacles = {self.max_obstacles}"
            )
        self._static = entries
        for oid in entries:
            self._dynamic.pop(oid, None)
        while len(self._static) + len(self._dynamic) > self.max_obstacles:
            self._evict_oldest()
        if movers:
            self._moving_expected = True
        self._changed()

    def expect_moving(self, expected: bool = True) -> None:
        """Declare (or, with False, forget) that moving obstacles are expected."""
        self._moving_expected = bool(expected)

    # -- writing ------------------------------------------------------------------------------

    def upsert(
        self,
        source: str,
        obstacles: ObstacleSet | Iterable[Obstacle],
        now_s: float,
        ttl_s: float | Sequence[float | None] | None = None,
        *,
        scan: str | None = None,
    ) -> int:
        """Insert or refresh ``obstacles`` from ``source`` at ``now_s``; how many were taken.

        ``ttl_s``: one TTL for all, one per obstacle (``None`` entries: the default), or
        ``None`` for the store's default. ``scan``: see the module notes.
        """
        if not isinstance(source, str) or not source:
            raise ObstacleStoreError(f"source = {source!r}: must be a non-empty string")
        now = _check_time("now_s", now_s)
        ids, entries = self._entries(source, scan, obstacles, now, ttl_s)
        st = self._source(source)
        st.updates += 1
        st.last_update_s = now
        seen: set[str] = set()
        taken = self._merge(st, ids, entries, now, seen)
        st.obstacles += taken
        gone = 0 if scan is None else self._drop_unseen(source, scan, seen, st)
        if taken or gone:
            self._changed()
        return taken

    def remove_source(self, source: str) -> int:
        """Drop every dynamic entry last written by ``source``; how many went."""
        gone = [oid for oid, e in self._dynamic.items() if e.source == source]
        for oid in gone:
            del self._dynamic[oid]
        if gone:
            self._source(source).removed += len(gone)
            self._changed()
        return len(gone)

    def expire(self, now_s: float) -> int:
        """Remove the dynamic entries whose TTL has run out at ``now_s``; how many went."""
        now = _check_time("now_s", now_s)
        if now < self._next_expiry_s:
            return 0
        gone: list[str] = []
        nxt = math.inf
        for oid, e in self._dynamic.items():
            if e.expires_s <= now:
                gone.append(oid)
            elif e.expires_s < nxt:
                nxt = e.expires_s
        for oid in gone:
            e = self._dynamic.pop(oid)
            self._source(e.source).expired += 1
        self._next_expiry_s = nxt
        if gone:
            self._changed()
        return len(gone)

    # -- reading ------------------------------------------------------------------------------

    def snapshot(self, now_s: float) -> ObstacleSet:
        """Every live obstacle at ``now_s`` (the same object while nothing changed)."""
        if not now_s < self._next_expiry_s:  # also true for NaN: expire() then refuses it
            self.expire(now_s)
        if self._dirty:
            self._rebuild()
        return self._snapshot

    def __len__(self) -> int:
        return len(self._static) + len(self._dynamic)

    def __contains__(self, oid: object) -> bool:
        return oid in self._static or oid in self._dynamic

    def source_of(self, oid: str) -> str | None:
        """Which source wrote ``oid`` last (``"config"`` for static), or None."""
        e = self._static.get(oid) or self._dynamic.get(oid)
        return e.source if e is not None else None

    def source_stats(self, source: str) -> SourceStats:
        """A copy of ``source``'s counters (zeros for a source never seen)."""
        st = self._sources.get(source)
        return replace(st) if st is not None else SourceStats()

    @property
    def sources(self) -> tuple[str, ...]:
        return tuple(self._sources)

    def last_update_s(self, source: str) -> float | None:
        """When ``source`` last called :meth:`upsert` (even with nothing new), or None."""
        st = self._sources.get(source)
        return st.last_update_s if st is not None else None

    @property
    def moving_expected(self) -> bool:
        return self._moving_expected

    def feed_lost(self, source: str, now_s: float, timeout_s: float) -> bool:
        """Movers are expected and ``source`` has been silent for ``timeout_s`` (or ever)."""
        now = _check_time("now_s", now_s)
        timeout = _check_ttl("timeout_s", timeout_s)
        if not self._moving_expected:
            return False
        last = self.last_update_s(source)
        return last is None or now - last > timeout

    # -- internals ----------------------------------------------------------------------------

    def _source(self, source: str) -> SourceStats:
        st = self._sources.get(source)
        if st is None:
            st = self._sources[source] = SourceStats()
        return st

    def _ttls(self, ttl_s: float | Sequence[float | None] | None, n: int) -> list[float]:
        d = self.default_ttl_s
        if ttl_s is None:
            return [d] * n
        if isinstance(ttl_s, int | float):
            return [_check_ttl("ttl_s", ttl_s)] * n
        ttls = list(ttl_s)
        if len(ttls) != n:
            raise ObstacleStoreError(f"ttl_s: {len(ttls)} values for {n} obstacles")
        return [d if t is None else _check_ttl("ttl_s", t) for t in ttls]

    def _entries(
        self,
        source: str,
        scan: str | None,
        obstacles: ObstacleSet | Iterable[Obstacle],
        now: float,
        ttl_s: float | Sequence[float | None] | None,
    ) -> tuple[Sequence[object], list[_Entry | None]]:
        """:meth:`upsert`'s ids and their checked entries (None: refused), in input order."""
        if isinstance(obstacles, ObstacleSet):
            ids: Sequence[object] = obstacles.ids
            if len(ids) >= _ARRAY_CHECKS_FROM:  # a feed's snapshot: checked as arrays
                return ids, _entries_of_set(
                    source, scan, obstacles, now, self._ttls(ttl_s, len(ids))
                )
            obs = _as_obstacles(obstacles)  # the same ids, in the same order
        else:
            obs = _as_obstacles(obstacles)
            ids = [ob.id for ob in obs]
        ttls = self._ttls(ttl_s, len(obs))
        entries = [
            self._entry(source, scan, ob, now, now + ttl) for ob, ttl in zip(obs, ttls, strict=True)
        ]
        return ids, entries

    def _merge(
        self,
        st: SourceStats,
        ids: Sequence[object],
        entries: list[_Entry | None],
        now: float,
        seen: set[str],
    ) -> int:
        """Apply :meth:`upsert`'s entries by the merging rules; how many were taken. Counts
        the refused ones on ``st`` and adds the ids written (or left for a full store) to
        ``seen``."""
        static, dynamic = self._static, self._dynamic
        taken = 0
        for oid, entry in zip(ids, entries, strict=True):
            if oid in static:
                st.static_shadowed += 1
                continue
            if not isinstance(oid, str) or oid in seen:
                st.rejected += 1
                continue
            old = dynamic.get(oid)
            if entry is None or (old is not None and now < old.updated_s):
                st.rejected += 1
                continue
            seen.add(oid)
            if old is not None:
                del dynamic[oid]  # re-inserted at the end: most recently updated
            elif len(static) + len(dynamic) >= self.max_obstacles:
                if not dynamic:
                    st.rejected += 1
                    continue
                self._evict_oldest()
            dynamic[oid] = entry
            if entry.expires_s < self._next_expiry_s:
                self._next_expiry_s = entry.expires_s
            if entry.velocity != (0.0, 0.0, 0.0):
                self._moving_expected = True
            taken += 1
        return taken

    def _drop_unseen(self, source: str, scan: str, seen: set[str], st: SourceStats) -> int:
        """Remove ``source``'s entries of ``scan`` that this scan no longer has; how many."""
        gone = [
            oid
            for oid, e in self._dynamic.items()
            if e.source == source and e.scan == scan and oid not in seen
        ]
        for oid in gone:
            del self._dynamic[oid]
        st.removed += len(gone)
        return len(gone)

    @staticmethod
    def _entry(
        source: str, scan: str | None, ob: Obstacle, now: float, expires: float
    ) -> _Entry | None:
        if not isinstance(ob.id, str) or _ID_RE.match(ob.id) is None:
            return None
        c = _finite_vec(ob.center_ned_m, MAX_ABS_COORD_M)
        v = _finite_vec(ob.velocity_ned_mps, _MAX_ABS_SPEED_MPS)
        try:
            r = float(ob.radius_m)
            h = float(ob.half_height_m)
        except (TypeError, ValueError):
            return None
        if c is None or v is None or not 0.0 < r <= _MAX_RADIUS_M:
            return None
        if not 0.0 <= h <= _MAX_HALF_HEIGHT_M:
            return None
        return _Entry(source, scan, c, v, r, h, now, expires)

    def _evict_oldest(self) -> None:
        oid = next(iter(self._dynamic))
        e = self._dynamic.pop(oid)
        self._source(e.source).evicted += 1
        self._changed()

    def _changed(self) -> None:
        self._dirty = True

    def _rebuild(self) -> None:
        entries = [*self._static.items(), *self._dynamic.items()]
        n = len(entries)
        ids = tuple(oid for oid, _ in entries)
        # one (n, 8) array from one flat list, then each column block copied out whole
        # (contiguous): half the time of four arrays built from four lists
        flat: list[float] = []
        extend, append = flat.extend, flat.append
        for _, e in entries:
            extend(e.center)
            extend(e.velocity)
            append(e.radius)
            append(e.half_height)
        rows = np.array(flat, dtype=np.float64).reshape(n, 8)
        c: FloatArray = rows[:, 0:3].copy()
        v: FloatArray = rows[:, 3:6].copy()
        r: FloatArray = rows[:, 6].copy()
        h: FloatArray = rows[:, 7].copy()
        for a in (c, v, r, h):
            a.flags.writeable = False
        self._snapshot = ObstacleSet(ids, c, v, r, h)
        self._dirty = False
        self.stats.rebuilds += 1
