"""The daemon's configuration: one TOML file, validated by pydantic, overridable from the
environment.

Sections (each its own model, ``extra="forbid"``): ``[link]`` the MAVLink connection,
``[engage]`` how the companion takes control (arming and takeoff only when allowed),
``[mission]`` what to fly (a scenario file: nominal path, workspace, static obstacles,
limits, planner), ``[obstacles]`` how obstacle reports become obstacles, ``[mqtt]`` the
obstacle feed, ``[record]`` the tlog, ``[failsafe]`` the stale-input rules, ``[log]``.

Environment overrides: ``FPID_APFM__SECTION__KEY=value`` (double underscores between
levels, case-insensitive), applied on top of the file before validation. The value is read
as a TOML value when it parses as one (``5``, ``true``, ``"x"``, ``[1, 2]``), else as a
plain string, so ``FPID_APFM__LINK__ENDPOINT=serial:/dev/ttyAMA0:921600`` and
``FPID_APFM__FAILSAFE__POSITION_STALE_S=0.3`` both work. A bad value (from the file or the
environment) fails at start-up naming the field, the value and the rule; the environment
variable that set it is named too.
"""

from __future__ import annotations

import os
import tomllib
from collections.abc import Mapping
from pathlib import Path
from typing import Any, Literal

from pydantic import Field, SecretStr, field_validator

from companion.config import StrictModel, config_dir, read_toml, validate_model
from companion.errors import ConfigError
from companion.link.endpoints import Endpoint
from companion.link.engage import EngageConfig

__all__ = [
    "ENV_PREFIX",
    "CompanionConfig",
    "FailsafeConfig",
    "LinkConfig",
    "LogConfig",
    "MissionConfig",
    "MqttConfig",
    "ObstaclesConfig",
    "RecordConfig",
    "apply_env_overrides",
    "load_companion_config",
]

ENV_PREFIX = "FPID_APFM__"


class LinkConfig(StrictModel):
    endpoint: str = Field(
        "udpin:0.0.0.0:14540",
        description="udpin:HOST:PORT, udpout:HOST:PORT or serial:DEVICE:BAUD",
    )
    system_id: int = Field(1, ge=1, le=255, description="the companion's MAVLink system id")
    component_id: int = Field(
        191, ge=1, le=255, description="MAV_COMP_ID_ONBOARD_COMPUTER by default"
    )
    signing_key_file: Path | None = Field(
        None, description="32-byte MAVLink 2 signing key (raw or 64 hex digits)"
    )
    busy_poll_us: float = Field(
        0.0,
        ge=0,
        le=20_000,
        description="poll the sockets this long before the event loop sleeps, wall us "
        "(0: never spin; the lockstep demo spins to skip the wake-up cost per frame)",
    )

    @field_validator("endpoint")
    @classmethod
    def _endpoint(cls, v: str) -> str:
        Endpoint.parse(v)  # raises with the reason
        return v

    def parsed_endpoint(self) -> Endpoint:
        return Endpoint.parse(self.endpoint)


class MissionConfig(StrictModel):
    scenario: str = Field("paper", description="scenario file, or a name from configs/scenarios/")


class ObstaclesConfig(StrictModel):
    default_ttl_s: float = Field(1.5, gt=0, description="an obstacle report lives this long, s")
    mavlink_point_radius_m: float = Field(
        0.5, gt=0, description="radius given to point reports (OBSTACLE_DISTANCE_3D), m"
    )
    adsb_radius_m: float = Field(1.0, gt=0, description="radius given to ADS-B traffic, m")
    max_obstacles: int = Field(2000, ge=1, le=100_000)


class MqttConfig(StrictModel):
    enabled: bool = False
    url: str = Field("mqtt://127.0.0.1:1883", description="mqtt://HOST[:PORT] or mqtts://")
    topic: str = "fpid-apfm/obstacles"
    qos: Literal[0, 1, 2] = 0
    username: str | None = None
    password: SecretStr | None = None
    ca_file: Path | None = None
    client_id: str | None = None


class RecordConfig(StrictModel):
    tlog: Path | None = Field(
        Path("flight.tlog"), description="every message in and out, plus decisions; None: off"
    )
    flush_interval_s: float = Field(1.0, gt=0, le=10, description="a kill loses at most this")
    obstacles_hz: float = Field(
        5.0,
        ge=0,
        le=50,
        description="most often the obstacle set the planner used is written to the tlog "
        "(and at once when an id never recorded appears); 0: off",
    )


class FailsafeConfig(StrictModel):
    position_stale_s: float = Field(
        0.5, gt=0, description="LOCAL_POSITION_NED older than this: brake and hold, s"
    )
    obstacle_feed_stale_s: float = Field(
        2.0, gt=0, description="no obstacle update this long while movers are expected, s"
    )
    feed_lost_speed_cap_mps: float = Field(
        1.0, gt=0, description="speed cap while the obstacle feed is lost, m/s"
    )
    min_rate_hz: float = Field(
        10.0, gt=0, description="the watchdog plans at least this often (wall clock), Hz"
    )


class LogConfig(StrictModel):
    level: Literal["debug", "info", "warning", "error"] = "info"
    format: Literal["text", "json"] = "text"


class CompanionConfig(StrictModel):
    link: LinkConfig = LinkConfig()
    engage: EngageConfig = Field(
        default_factory=EngageConfig,
        description="engagement: arming/takeoff permissions, telemetry rates, retries",
    )
    mission: MissionConfig = MissionConfig()
    obstacles: ObstaclesConfig = ObstaclesConfig()
    mqtt: MqttConfig = MqttConfig()
    record: RecordConfig = RecordConfig()
    failsafe: FailsafeConfig = FailsafeConfig()
    log: LogConfig = LogConfig()


def _parse_env_value(raw: str) -> Any:
    try:
        return tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        return raw


def apply_env_overrides(
    data: dict[str, Any], environ: Mapping[str, str] | None = None
) -> tuple[dict[str, Any], dict[str, str]]:
    """``data`` with every ``FPID_APFM__A__B=v`` applied; also which variable set which key."""
    env = os.environ if environ is None else environ
    out: dict[str, Any] = {k: (dict(v) if isinstance(v, dict) else v) for k, v in data.items()}
    origin: dict[str, str] = {}
    for name, raw in env.items():
        if not name.upper().startswith(ENV_PREFIX):
            continue
        path = [p.lower() for p in name[len(ENV_PREFIX) :].split("__") if p]
        if not path:
            continue
        node = out
        for part in path[:-1]:
            old = node.get(part)
            child = dict(old) if isinstance(old, dict) else {}
            node[part] = child
            node = child
        node[path[-1]] = _parse_env_value(raw)
        origin[".".join(path)] = name
    return out, origin


def load_companion_config(
    path: Path | str | None = None, environ: Mapping[str, str] | None = None
) -> CompanionConfig:
    """The daemon's configuration: the file (None: ``configs/companion.toml``) plus the
    environment. Raises :class:`ConfigError` naming every broken rule."""
    p = Path(path) if path is not None else config_dir() / "companion.toml"
    data = read_toml(p)
    merged, origin = apply_env_overrides(data, environ)
    try:
        return validate_model(CompanionConfig, merged, str(p))
    except ConfigError as exc:
        if not origin:
            raise
        lines = []
        for line in exc.problems:
            key = line.split(" ", 1)[0].split(":", 1)[0]
            var = next((v for k, v in origin.items() if key == k or key.startswith(k)), None)
            lines.append(f"{line} (from ${var})" if var else line)
        raise ConfigError(exc.source, lines) from None
