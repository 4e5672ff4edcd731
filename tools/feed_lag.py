"""How late the MQTT obstacle payloads reached the daemon, in the vehicle's time.

For every payload a daemon's tlog records (its feed marker: where the payload was applied),
the lag is the vehicle's clock at that point (the ``time_boot_ms`` of the last
LOCAL_POSITION_NED from the autopilot before the marker) minus the payload's own ``t_s``
(sim-bridge stamps it with simulated time). In a lockstep flight it shows what the broker's
wall-clock latency costs in simulated time.

Run: ``.venv/bin/python tools/feed_lag.py out/demo/flight.tlog``; prints the count and the
median, p90, p99 and max lag in seconds.
"""

from __future__ import annotations

import argparse
import json
import statistics
from pathlib import Path

from companion.io.tlog import iter_tlog
from companion.link.codec import MavlinkCodec
from companion.obstacles.feed_record import FeedRecordReader, is_feed_record

_LOCAL_POSITION_NED = 32


def feed_lags(path: Path, autopilot: tuple[int, int] = (1, 1)) -> list[float]:
    codec = MavlinkCodec(system_id=255, component_id=190)
    reader = FeedRecordReader()
    vehicle_ms: int | None = None
    at: dict[int, int] = {}
    for index, rec in enumerate(iter_tlog(path)):
        msg = codec.receive_frame(rec.frame)
        if msg is None:
            continue
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        if msg.get_msgId() == _LOCAL_POSITION_NED and src == autopilot:
            vehicle_ms = int(msg.time_boot_ms)
        elif is_feed_record(msg):
            marker = reader.feed(msg, index, rec.timestamp_us)
            if marker is not None and vehicle_ms is not None:
                at[index] = vehicle_ms
    lags = []
    for index, feed in reader.feeds.items():
        payload = feed.payload()
        if isinstance(payload, bytes) and index in at:
            lags.append(at[index] / 1000.0 - float(json.loads(payload)["t_s"]))
    return sorted(lags)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("tlog", type=Path)
    lags = feed_lags(ap.parse_args().tlog)
    if not lags:
        print("no recorded MQTT payloads with a vehicle position before them")
        return
    n = len(lags)
    print(
        f"{n} payloads; lag (s of vehicle time): median {statistics.median(lags):.3f}, "
        f"p90 {lags[int(0.9 * (n - 1))]:.3f}, p99 {lags[int(0.99 * (n - 1))]:.3f}, "
        f"max {lags[-1]:.3f}"
    )


if __name__ == "__main__":
    main()
