"""The daemon's configuration: the shipped file, environment overrides, clear errors."""

from __future__ import annotations

import pytest

from companion.cli import main
from companion.errors import ConfigError
from companion.settings import CompanionConfig, apply_env_overrides, load_companion_config


def test_shipped_config_is_valid_and_equals_the_defaults(configs):
    cfg = load_companion_config(configs / "companion.toml", environ={})
    assert cfg == CompanionConfig()


def test_environment_overrides_are_typed_and_nested(configs):
    env = {
        "FPID_APFM__LINK__ENDPOINT": "serial:/dev/ttyAMA0:921600",
        "FPID_APFM__FAILSAFE__POSITION_STALE_S": "0.3",
        "FPID_APFM__MQTT__ENABLED": "true",
        "UNRELATED": "x",
    }
    cfg = load_companion_config(configs / "companion.toml", environ=env)
    assert cfg.link.parsed_endpoint().baud == 921600
    assert cfg.failsafe.position_stale_s == 0.3
    assert cfg.mqtt.enabled is True
    data, origin = apply_env_overrides(
        {"log": {"level": "info"}}, {"FPID_APFM__LOG__LEVEL": "debug"}
    )
    assert data == {"log": {"level": "debug"}}
    assert origin == {"log.level": "FPID_APFM__LOG__LEVEL"}


def test_bad_values_name_the_field_and_the_variable(configs, tmp_path):
    with pytest.raises(ConfigError) as exc:
        load_companion_config(
            configs / "companion.toml", environ={"FPID_APFM__FAILSAFE__POSITION_STALE_S": "-1"}
        )
    assert "failsafe.position_stale_s" in str(exc.value)
    assert "FPID_APFM__FAILSAFE__POSITION_STALE_S" in str(exc.value)
    bad = tmp_path / "c.toml"
    bad.write_text('[link]\nendpoint = "udpout:127.0.0.1:99999"\ncolour = 1\n')
    with pytest.raises(ConfigError) as exc:
        load_companion_config(bad, environ={})
    text = str(exc.value)
    assert "link.endpoint" in text
    assert "link.colour" in text


def test_check_config_command(configs, tmp_path, capsys):
    assert main(["check-config", str(configs / "companion.toml")]) == 0
    assert "configuration OK" in capsys.readouterr().out
    bad = tmp_path / "c.toml"
    bad.write_text('[mission]\nscenario = "no_such_scenario"\n')
    assert main(["check-config", str(bad)]) == 2
    assert "file not found" in capsys.readouterr().err
