"""Structured logs: one JSON object per line, whatever the message holds."""

from __future__ import annotations

import io
import json
import logging

import pytest
from hypothesis import given
from hypothesis import strategies as st

from companion.logs import JsonFormatter, configure_logging


@pytest.fixture
def restore_root():
    root = logging.getLogger()
    saved = (list(root.handlers), root.level)
    yield
    root.handlers[:] = saved[0]
    root.setLevel(saved[1])


def test_json_lines_carry_fields_extras_and_tracebacks(restore_root) -> None:
    buf = io.StringIO()
    configure_logging("info", "json", buf)
    log = logging.getLogger("companion.test")
    log.debug("not shown")
    log.info('a "quoted"\nmessage %d', 3, extra={"plans": 7, "gain": float("nan"), "p": (1, 2)})
    try:
        raise ValueError("boom")  # noqa: TRY301
    except ValueError:
        log.exception("planning failed")
    lines = buf.getvalue().splitlines()
    assert len(lines) == 2  # the newline in the message did not split the record
    first, second = (json.loads(x) for x in lines)
    assert first["msg"] == 'a "quoted"\nmessage 3'
    assert first["level"] == "info"
    assert first["logger"] == "companion.test"
    assert first["plans"] == 7
    assert first["gain"] == "nan"  # JSON has no NaN
    assert first["p"] == [1, 2]
    assert first["t"].endswith("Z")
    assert second["level"] == "error"
    assert "ValueError: boom" in second["exc"]


def test_text_format_is_plain(restore_root) -> None:
    buf = io.StringIO()
    configure_logging("warning", "text", buf)
    logging.getLogger("companion").warning("link lost")
    logging.getLogger("companion").info("hidden")
    out = buf.getvalue()
    assert "WARNING companion: link lost" in out
    assert "hidden" not in out


@given(st.text(), st.dictionaries(st.sampled_from(["a", "b", "c"]), st.floats() | st.text()))
def test_any_message_and_extras_give_one_valid_json_line(
    msg: str, extra: dict[str, float | str]
) -> None:
    rec = logging.LogRecord("x", logging.INFO, __file__, 1, "%s", (msg,), None)
    for k, v in extra.items():
        setattr(rec, k, v)
    line = JsonFormatter().format(rec)
    assert "\n" not in line
    assert json.loads(line)["msg"] == msg
