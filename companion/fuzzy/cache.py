"""The fuzzy gain scheduler's table cache: compile once, keep the tables on disk.

Theory of operation
-------------------
Compiling the default 201 x 201 grid (:func:`~companion.fuzzy.compiler.compile_tables`)
takes about a second, so :func:`compile_fis` caches the tables on disk in
``$XDG_CACHE_HOME/fpid-apfm/`` (or ``~/.cache/fpid-apfm/``, or the ``cache_dir`` argument)
as ``fis-<key>.npz``, where the key (:func:`cache_key`) hashes the canonical definition
with :data:`~companion.fuzzy.compiler.COMPILER_VERSION`, and the file stores that key beside
the tables. A corrupt or unreadable file, or one whose key, shape or values do not fit, is
recompiled and rewritten, never fatal; writes go to a temporary file that is renamed into
place. An in-process memo makes one definition compile (or load) once per process.

This is the fuzzy package's only I/O (besides reading a definition's TOML file);
evaluating a compiled scheduler does none.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import tempfile
import threading
import zipfile
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

# The module, not its names: the version and the compiler are looked up at each call.
from companion.fuzzy import compiler
from companion.fuzzy.definition import OUTPUT_NAMES, FuzzyConfig
from companion.fuzzy.runtime import CompiledFis

if TYPE_CHECKING:
    from numpy.typing import NDArray

    FloatArray = NDArray[np.float64]

__all__ = [
    "cache_key",
    "cache_path",
    "clear_compile_memo",
    "compile_fis",
    "default_cache_dir",
    "load_cached_tables",
    "store_cached_tables",
]

_log = logging.getLogger(__name__)

_MEMO: dict[str, CompiledFis] = {}
_MEMO_LOCK = threading.Lock()


def cache_key(config: FuzzyConfig) -> str:
    """SHA-256 of the canonical definition and the compiler's ``COMPILER_VERSION``.

    The same key, for the same definition and version, as before the scheduler was split
    into this package: existing cache files stay valid.
    """
    canonical = json.dumps(
        {"compiler": compiler.COMPILER_VERSION, "definition": config.model_dump(mode="json")},
        sort_keys=True,
        separators=(",", ":"),
        allow_nan=False,
    )
    return hashlib.sha256(canonical.encode("utf-8")).hexdigest()


def default_cache_dir() -> Path | None:
    """``$XDG_CACHE_HOME/fpid-apfm`` or ``~/.cache/fpid-apfm``; ``None`` without a home."""
    xdg = os.environ.get("XDG_CACHE_HOME", "")
    if xdg and Path(xdg).is_absolute():
        return Path(xdg) / "fpid-apfm"
    try:
        return Path.home() / ".cache" / "fpid-apfm"
    except RuntimeError:
        return None


def clear_compile_memo() -> None:
    """Forget the in-process memo (the next :func:`compile_fis` goes to disk or compiles)."""
    with _MEMO_LOCK:
        _MEMO.clear()


def cache_path(cache_dir: Path, key: str) -> Path:
    """Where the tables of the definition with this key live in ``cache_dir``."""
    return cache_dir / f"fis-{key}.npz"


def load_cached_tables(path: Path, key: str, shape: tuple[int, ...]) -> FloatArray | None:
    """The cached tables, or ``None`` if the file is missing, corrupt or not ours."""
    try:
        with np.load(path, allow_pickle=False) as data:
            stored_key = str(data["key"][()])
            tables = np.array(data["tables"], dtype=np.float64)
    except FileNotFoundError:
        return None
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile) as exc:
        _log.warning("fuzzy cache %s unreadable (%s): recompiling", path, exc)
        return None
    if stored_key != key or tables.shape != shape or not np.all(np.isfinite(tables)):
        _log.warning("fuzzy cache %s does not match its definition: recompiling", path)
        return None
    return tables


def store_cached_tables(path: Path, key: str, tables: FloatArray) -> None:
    """Write atomically (temporary file in the same folder, then rename); never raise."""
    tmp: str | None = None
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=".fis-", suffix=".tmp")
        with os.fdopen(fd, "wb") as fh:
            np.savez(fh, key=np.array(key), tables=tables)
            fh.flush()
            os.fsync(fh.fileno())
        Path(tmp).replace(path)
        tmp = None
    except OSError as exc:
        _log.warning("fuzzy cache %s not written (%s)", path, exc)
    finally:
        if tmp is not None:
            Path(tmp).unlink(missing_ok=True)


def compile_fis(
    config: FuzzyConfig, *, cache_dir: Path | None = None, use_cache: bool = True
) -> CompiledFis:
    """The compiled scheduler for ``config``: memo, else disk cache, else compile (and store).

    ``use_cache=False`` always compiles afresh and touches neither the memo nor the disk.
    """
    key = cache_key(config)
    shape = (len(OUTPUT_NAMES), config.grid.e_nodes, config.grid.de_nodes)
    if not use_cache:
        return CompiledFis(
            config=config, tables=compiler.compile_tables(config), key=key, origin="compiled"
        )
    with _MEMO_LOCK:
        hit = _MEMO.get(key)
        if hit is not None:
            return hit
        folder = cache_dir if cache_dir is not None else default_cache_dir()
        path = cache_path(folder, key) if folder is not None else None
        tables = load_cached_tables(path, key, shape) if path is not None else None
        if tables is not None:
            fis = CompiledFis(config=config, tables=tables, key=key, origin="disk")
        else:
            tables = compiler.compile_tables(config)
            fis = CompiledFis(config=config, tables=tables, key=key, origin="compiled")
            if path is not None:
                store_cached_tables(path, key, tables)
        _MEMO[key] = fis
        return fis
