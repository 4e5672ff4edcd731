"""Configuration plumbing shared by every pydantic model: strict base model and TOML loading.

Every configuration model derives from :class:`StrictModel` (``extra="forbid"``, frozen),
and files are read with :func:`load_toml_model`, which turns pydantic's validation errors
into a :class:`~companion.errors.ConfigError` whose lines name the field, the value and the
rule that was broken.
"""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Any, TypeVar

from pydantic import BaseModel, ConfigDict, ValidationError

from companion.errors import ConfigError

__all__ = [
    "StrictModel",
    "config_dir",
    "format_validation_error",
    "load_toml_model",
    "read_toml",
    "validate_model",
]

M = TypeVar("M", bound=BaseModel)


class StrictModel(BaseModel):
    """Base for configuration: unknown keys, NaN and inf are errors; values are immutable."""

    model_config = ConfigDict(
        extra="forbid", frozen=True, validate_default=True, allow_inf_nan=False
    )


def format_validation_error(exc: ValidationError) -> list[str]:
    """One line per problem: ``field.path = value: rule``."""
    lines: list[str] = []
    for err in exc.errors():
        loc = ".".join(str(p) for p in err["loc"]) or "<root>"
        value = err.get("input")
        shown = repr(value)
        if len(shown) > 60:
            shown = shown[:57] + "..."
        msg = err["msg"]
        if err["type"] == "missing":
            lines.append(f"{loc}: {msg}")
        else:
            lines.append(f"{loc} = {shown}: {msg}")
    return lines


def validate_model(model: type[M], data: dict[str, Any], source: str) -> M:
    """Validate ``data`` against ``model``; raise :class:`ConfigError` naming every problem."""
    try:
        return model.model_validate(data)
    except ValidationError as exc:
        raise ConfigError(source, format_validation_error(exc)) from None


def read_toml(path: Path) -> dict[str, Any]:
    """Read a TOML file, turning I/O and syntax errors into :class:`ConfigError`."""
    try:
        with path.open("rb") as fh:
            return tomllib.load(fh)
    except FileNotFoundError:
        raise ConfigError(str(path), ["file not found"]) from None
    except IsADirectoryError:
        raise ConfigError(str(path), ["is a directory, not a TOML file"]) from None
    except PermissionError:
        raise ConfigError(str(path), ["permission denied"]) from None
    except UnicodeDecodeError as exc:
        raise ConfigError(str(path), [f"not UTF-8 text: {exc.reason}"]) from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(str(path), [f"TOML syntax error: {exc}"]) from None


def load_toml_model(model: type[M], path: Path | str) -> M:
    """Load and validate one TOML file as ``model``."""
    p = Path(path)
    return validate_model(model, read_toml(p), str(p))


def config_dir() -> Path:
    """The shipped ``configs/`` folder: the checkout's, or the copy inside the wheel."""
    here = Path(__file__).resolve().parent
    checkout = here.parent / "configs"
    if checkout.is_dir():
        return checkout
    return here / "_configs"
