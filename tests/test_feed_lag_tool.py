"""tools/feed_lag.py on a daemon's own MQTT-fed flight: every recorded payload is found,
none was applied before it was made, and all arrived well within their TTL."""

from __future__ import annotations

import importlib.util
from pathlib import Path

TOOL = Path(__file__).resolve().parent.parent / "tools" / "feed_lag.py"


def test_feed_lags_of_an_mqtt_flight(crossing_mqtt_flight: Path, capsys) -> None:
    spec = importlib.util.spec_from_file_location("feed_lag", TOOL)
    assert spec is not None
    assert spec.loader is not None
    tool = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(tool)
    lags = tool.feed_lags(crossing_mqtt_flight / "flight.tlog")
    assert len(lags) > 100
    assert lags == sorted(lags)
    assert lags[0] >= 0.0  # the vehicle's clock had reached the payload's own time
    assert lags[-1] < 1.5  # the default TTL: no payload arrived stale
