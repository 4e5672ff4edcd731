"""Reading a MAVLink 2 signing key file: 32 raw bytes, or 64 hex digits (whitespace ok)."""

from __future__ import annotations

from pathlib import Path

from companion.errors import ConfigError

__all__ = ["read_signing_key"]


def read_signing_key(path: Path | str) -> bytes:
    """The 32-byte key in ``path``; :class:`ConfigError` naming the problem otherwise."""
    p = Path(path)
    try:
        raw = p.read_bytes()
    except OSError as exc:
        raise ConfigError(str(p), [f"cannot read the signing key: {exc.strerror}"]) from None
    if len(raw) == 32:
        return raw
    try:
        key = bytes.fromhex(raw.decode().strip())
    except (UnicodeDecodeError, ValueError):
        key = b""
    if len(key) != 32:
        raise ConfigError(str(p), ["signing key: must be 32 bytes (raw) or 64 hex digits"])
    return key
