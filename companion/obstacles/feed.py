"""Obstacle-feed payloads applied to the store (pure: no I/O, no asyncio, time passed in).

Theory of operation
-------------------
:meth:`FeedApplier.apply` is all that one obstacle-feed payload (:mod:`.schema`) does to
an :class:`~companion.obstacles.store.ObstacleStore`. The daemon's MQTT subscriber
(:class:`~companion.io.mqtt.MqttObstacleSubscriber`) calls it for every message it
receives; ``companion replay`` calls it for every payload the daemon recorded
(:mod:`.feed_record`), with the same configuration, at the same point and time, so the
store ends up exactly as it was in flight::

    feed = FeedApplier(source="mqtt", default_ttl_s=2.0)
    feed.apply(store, raw, now_s)  # True: taken; False: refused (counted in feed.stats)

* **One payload.** ``decode_payload(raw)`` -> ``to_obstacle_set(home_wgs84=...)`` ->
  ``store.upsert(source, obstacles, now_s, ttl_s=per-obstacle TTLs, scan=feed.source)``.
  A feed is a whole snapshot, so an obstacle missing from a publisher's newer message is
  removed at once (the scan key is the feed's own ``source`` field, so two publishers on
  one topic do not erase each other); each obstacle's TTL is its ``ttl_s``, else
  ``default_ttl_s``, else the store's default.
* **Bad input.** A payload that does not decode is counted in ``stats.bad`` by
  :class:`~companion.obstacles.schema.PayloadProblem` kind (WGS84 feeds without a
  ``home_wgs84`` count as ``unusable``) and dropped; obstacles the store refuses are
  counted in ``stats.rejected``; reports of configured (static) ids are normal, and
  counted apart (``stats.static_shadowed``). Each of the two troubles is passed to
  ``on_trouble(message, now_s)`` when given (the subscriber logs it at a bounded rate);
  nothing here raises for a payload.
* **Sequence.** ``seq`` is watched per feed source: ``stats.seq_gaps`` counts messages
  missed (a restarted publisher starting again from 0 is not a gap).

The counters are a :class:`FeedStats`, this applier's own or one handed in (the
subscriber's :class:`~companion.io.mqtt.SubscriberStats` is a FeedStats too, so its
counters are these, not copies).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Self

from companion.obstacles.schema import (
    ObstacleFeedError,
    PayloadError,
    PayloadProblem,
    decode_payload,
)
from companion.obstacles.store import ObstacleStore

__all__ = ["FeedApplier", "FeedApplierError", "FeedStats", "check_home"]

Home = tuple[float, float, float]


class FeedApplierError(ObstacleFeedError, ValueError):
    """A :class:`FeedApplier` setting breaks a rule (a caller's bug, never a payload)."""


# No __slots__ here: an edge's stats class (the subscriber's) adds these counters to its
# own connection counters, and only one of two dataclass bases can have slots.
@dataclass
class FeedStats:
    """Counters: ``messages == valid + sum(bad.values())`` always."""

    messages: int = 0  # payloads applied
    valid: int = 0  # decoded and handed to the store
    bad: dict[PayloadProblem, int] = field(default_factory=dict)  # refused, by kind
    obstacles: int = 0  # obstacles the store took
    rejected: int = 0  # obstacles the store refused (bad values, out of order, full)
    static_shadowed: int = 0  # reports of configured (static) ids: the configuration wins
    seq_gaps: int = 0  # messages missed, from the feeds' seq numbers
    last_message_s: float | None = None  # time of the last payload applied

    def snapshot(self) -> Self:
        return replace(self, bad=dict(self.bad))


def check_home(home: Home | None) -> Home | None:
    """``home`` (lat deg, lon deg, alt m AMSL) if it is a place; :class:`FeedApplierError`."""
    if home is not None and not (abs(home[0]) <= 90.0 and abs(home[1]) <= 180.0):
        raise FeedApplierError(f"home {home!r}: latitude within +-90, longitude within +-180 deg")
    return home


class FeedApplier:
    """Applies obstacle-feed payloads to a store, counting (see the module notes)."""

    def __init__(
        self,
        *,
        source: str = "mqtt",
        default_ttl_s: float | None = None,
        home_wgs84: Home | None = None,
        on_trouble: Callable[[str, float], None] | None = None,
        stats: FeedStats | None = None,
    ) -> None:
        if not isinstance(source, str) or not source:
            raise FeedApplierError(f"source = {source!r}: must be a non-empty string")
        if default_ttl_s is not None and not (
            isinstance(default_ttl_s, int | float)
            and not isinstance(default_ttl_s, bool)
            and math.isfinite(default_ttl_s)
            and default_ttl_s > 0.0
        ):
            raise FeedApplierError(
                f"default_ttl_s = {default_ttl_s!r}: a positive number of seconds, or None"
            )
        if on_trouble is not None and not callable(on_trouble):
            raise FeedApplierError("on_trouble: a callable (message, now_s) or None")
        if stats is not None and not isinstance(stats, FeedStats):
            raise FeedApplierError(f"stats: a FeedStats or None, not {type(stats).__name__}")
        self.source = source
        self.default_ttl_s = default_ttl_s
        self.home_wgs84 = check_home(home_wgs84)
        self.on_trouble = on_trouble
        self.stats = FeedStats() if stats is None else stats
        self._seq: dict[str | None, int] = {}

    def apply(self, store: ObstacleStore, raw: bytes, now_s: float) -> bool:
        """Decode ``raw`` and put its obstacles in ``store`` at ``now_s``; False if refused."""
        s = self.stats
        s.messages += 1
        s.last_message_s = now_s
        try:
            feed = decode_payload(raw)
            obstacles = feed.to_obstacle_set(home_wgs84=self.home_wgs84)
        except PayloadError as exc:
            s.bad[exc.kind] = s.bad.get(exc.kind, 0) + 1
            self._trouble(f"bad payload: {exc}", now_s)
            return False
        s.valid += 1
        last = self._seq.get(feed.source)
        if last is not None and feed.seq > last + 1:
            s.seq_gaps += feed.seq - last - 1
        self._seq[feed.source] = feed.seq
        default = self.default_ttl_s
        ttls = [o.ttl_s if o.ttl_s is not None else default for o in feed.obstacles]
        shadowed0 = store.source_stats(self.source).static_shadowed
        taken = store.upsert(self.source, obstacles, now_s, ttl_s=ttls, scan=feed.source or "")
        s.obstacles += taken
        shadowed = store.source_stats(self.source).static_shadowed - shadowed0
        s.static_shadowed += shadowed
        refused = obstacles.count - taken - shadowed
        if refused > 0:
            s.rejected += refused
            self._trouble(f"store refused {refused} obstacles", now_s)
        return True

    def _trouble(self, message: str, now_s: float) -> None:
        if self.on_trouble is not None:
            self.on_trouble(message, now_s)
