"""A subcommand whose extra is not installed exits 2 and names the install that fixes it,
before it imports anything (no traceback); the others do not ask for it."""

from __future__ import annotations

import importlib.util

import pytest

from companion import cli


@pytest.fixture
def without_skfuzzy(monkeypatch: pytest.MonkeyPatch) -> None:
    real = importlib.util.find_spec

    def find_spec(name: str, package: str | None = None) -> object:
        if name.split(".", maxsplit=1)[0] == "skfuzzy":
            return None
        return real(name, package)

    monkeypatch.setattr(importlib.util, "find_spec", find_spec)


@pytest.mark.usefixtures("without_skfuzzy")
def test_bench_without_its_extra_exits_2_naming_the_install(
    capsys: pytest.CaptureFixture[str],
) -> None:
    assert cli.main(["bench", "--quick"]) == cli.EXIT_BAD_INPUT
    err = capsys.readouterr().err
    assert "pip install 'fpid-apfm-companion[bench]'" in err
    assert "skfuzzy" in err


@pytest.mark.usefixtures("without_skfuzzy")
def test_the_daemons_commands_need_no_extra(capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.missing_extra("run") is None
    assert cli.missing_extra("check-config") is None
    assert cli.main(["check-config"]) == cli.EXIT_OK
    assert "configuration OK" in capsys.readouterr().out


def test_with_the_extra_installed_nothing_is_missing() -> None:
    assert cli.missing_extra("bench") is None
