"""Signing key files: raw or hex, anything else named as an error."""

from __future__ import annotations

import pytest

from companion.errors import ConfigError
from companion.io.keys import read_signing_key


def test_raw_and_hex_keys(tmp_path):
    raw = bytes(range(32))
    (tmp_path / "raw").write_bytes(raw)
    (tmp_path / "hex").write_text(raw.hex() + "\n")
    assert read_signing_key(tmp_path / "raw") == raw
    assert read_signing_key(tmp_path / "hex") == raw


def test_bad_keys_are_named(tmp_path):
    (tmp_path / "short").write_text("abcd")
    with pytest.raises(ConfigError, match="32 bytes"):
        read_signing_key(tmp_path / "short")
    with pytest.raises(ConfigError, match="cannot read"):
        read_signing_key(tmp_path / "missing")
