"""Logging set-up for the daemon: human text, or structured JSON (one object per line).

JSON lines are what journald, Loki, Vector or ``jq`` want: every record is one object
with ``t`` (UTC, ISO 8601 with milliseconds), ``level``, ``logger``, ``msg`` (the message
with its arguments applied), any fields given with ``extra={...}`` (values that are not
JSON become strings, non-finite floats their names), and ``exc`` (the formatted traceback)
when there is one. Messages are escaped by the JSON encoder, so quotes and newlines in them
never break a line.
"""

from __future__ import annotations

import datetime as dt
import json
import logging
import math
import sys
from typing import Any, Final, TextIO

__all__ = ["JsonFormatter", "configure_logging"]

#: attributes every LogRecord has: not copied as extra fields
_STANDARD: Final = frozenset(
    set(vars(logging.LogRecord("", 0, "", 0, "", None, None))) | {"message", "asctime", "taskName"}
)
TEXT_FORMAT: Final = "%(asctime)s %(levelname)s %(name)s: %(message)s"


class JsonFormatter(logging.Formatter):
    def format(self, record: logging.LogRecord) -> str:
        t = dt.datetime.fromtimestamp(record.created, tz=dt.UTC)
        out: dict[str, Any] = {
            "t": t.isoformat(timespec="milliseconds").replace("+00:00", "Z"),
            "level": record.levelname.lower(),
            "logger": record.name,
            "msg": record.getMessage(),
        }
        for k, v in vars(record).items():
            if k not in _STANDARD and k not in out:
                out[k] = _plain(v)
        if record.exc_info:
            out["exc"] = self.formatException(record.exc_info)
        return json.dumps(out, default=str, allow_nan=False)


def _plain(v: object) -> object:
    """A value JSON can hold: non-finite floats (not JSON) become their names."""
    if isinstance(v, float) and not math.isfinite(v):
        return str(v)
    if isinstance(v, dict):
        return {str(k): _plain(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [_plain(x) for x in v]
    return v


def configure_logging(level: str, fmt: str, stream: TextIO | None = None) -> None:
    """Root logger to ``stream`` (stderr) at ``level``, as text or JSON lines."""
    handler = logging.StreamHandler(stream or sys.stderr)
    handler.setFormatter(JsonFormatter() if fmt == "json" else logging.Formatter(TEXT_FORMAT))
    root = logging.getLogger()
    for h in list(root.handlers):
        root.removeHandler(h)
    root.addHandler(handler)
    root.setLevel(level.upper())
