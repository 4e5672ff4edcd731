"""``companion replay``: determinism on the project's own flight, configuration diffs,
GLOBAL_POSITION_INT-only logs, the outputs, exit codes, the progress bar."""

from __future__ import annotations

import contextlib
import io
import json
import math
import os
import pty
import select
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

from companion.cli import main
from companion.io.tlog import TlogWriter, iter_tlog
from companion.link.codec import MavlinkCodec
from companion.planner.build import build_planner
from companion.replay.cli import choose_mission
from companion.replay.files import read_timeline
from companion.replay.openloop import ReplaySetup, run_open_loop
from companion.settings import load_companion_config
from sim_bridge.scenario import load_scenario

TLOGS = Path(__file__).resolve().parents[1] / "data" / "tlogs"
ROOT = Path(__file__).resolve().parents[2]
KEYS = ("messages", "bad_records", "planned_steps", "recorded_setpoints", "max_abs_diff_mps")


def _replay_json(capsys: pytest.CaptureFixture[str], *argv: str) -> dict[str, Any]:
    assert main(["replay", *argv, "--json"]) == 0
    out = capsys.readouterr().out
    assert out.count("\n") == 1  # one JSON object
    summary: dict[str, Any] = json.loads(out)
    return summary


@pytest.fixture(scope="module")
def same_config_replay(
    crossing_flight: Path, tmp_path_factory: pytest.TempPathFactory
) -> tuple[dict[str, Any], Path]:
    """The recorded crossing flight replayed once with the configuration it flew with."""
    out = tmp_path_factory.mktemp("same")
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        code = main(
            [
                "replay",
                str(crossing_flight / "flight.tlog"),
                "--config",
                str(crossing_flight / "companion.toml"),
                "--out",
                str(out),
                "--json",
            ]
        )
    assert code == 0
    assert buf.getvalue().count("\n") == 1  # one JSON object
    return json.loads(buf.getvalue()), out


def test_same_config_reproduces_the_recorded_setpoints_exactly(
    same_config_replay: tuple[dict[str, Any], Path],
) -> None:
    s, _ = same_config_replay
    for k in KEYS:
        assert k in s
    assert s["bad_records"] == 0
    assert s["recorded_setpoints"] > 100
    assert s["sessions"][0]["timing"] == "recorded_decisions"
    # every setpoint sent, bit for bit (float32 fields, type mask, stamp), and every gain
    assert s["compared_setpoints"] == s["recorded_setpoints"]
    assert s["exact_setpoints"] == s["recorded_setpoints"]
    assert s["max_abs_diff_mps"] == 0.0
    assert s["velocity_rms_diff_mps"] == [0.0, 0.0, 0.0]
    assert s["compared_gains"] > 100
    assert s["exact_gains"] == s["compared_gains"]
    assert s["obstacle_messages"] > 0  # the movers came on MAVLink, and were used


def test_other_config_reports_per_axis_differences(
    crossing_flight: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    cfg_text = (crossing_flight / "companion.toml").read_text()
    scenario = load_scenario("crossing")
    src = ROOT / "configs" / "scenarios" / "crossing.toml"
    text = src.read_text()
    assert '[planner]\nkind = "fpid"' in text
    changed = tmp_path / "crossing_leash.toml"
    changed.write_text(
        text.replace('[planner]\nkind = "fpid"', '[planner]\nkind = "fpid"\nleash_mps = 0.7')
    )
    assert scenario.planner.leash_mps != 0.7
    cfg = tmp_path / "companion.toml"
    cfg.write_text(
        "\n".join(
            f"scenario = {json.dumps(str(changed))}" if line.startswith("scenario =") else line
            for line in cfg_text.splitlines()
        )
    )
    s = _replay_json(
        capsys,
        str(crossing_flight / "flight.tlog"),
        "--config",
        str(cfg),
        "--out",
        str(tmp_path / "other"),
    )
    assert s["compared_setpoints"] == s["recorded_setpoints"] > 100
    assert s["exact_setpoints"] < s["compared_setpoints"]
    vmax, vrms = s["velocity_max_abs_diff_mps"], s["velocity_rms_diff_mps"]
    assert len(vmax) == len(vrms) == 3
    assert s["max_abs_diff_mps"] == max(vmax) > 0.01
    assert all(0.0 <= r <= m for r, m in zip(vrms, vmax, strict=True))
    assert all(math.isfinite(x) for x in vmax)


def test_without_config_the_mission_the_log_names_is_replayed(
    crossing_flight: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """No --config: the crossing mission the log names (not the default's paper), with the
    default configuration's other settings, and a note that says so."""
    default_cfg = load_companion_config(None, environ={})
    assert load_scenario(default_cfg.mission.scenario).name != "crossing"
    out = tmp_path / "no_config"
    argv = ["replay", str(crossing_flight / "flight.tlog"), "--out", str(out), "--json"]
    assert main(argv) == 0
    captured = capsys.readouterr()
    assert captured.out.count("\n") == 1  # one JSON object: the note is on stderr
    s = json.loads(captured.out)
    assert s["mission"] == "crossing"
    assert s["log_missions"] == ["crossing"]
    assert "mission record" in s["mission_source"]
    assert "note" in captured.err
    assert "mission 'crossing'" in captured.err
    assert "warning" not in captured.err
    assert not [w for w in s["warnings"] if "mission" in w]
    # the flight's own mission and the default settings it flew with: the recorded
    # setpoints come back bit for bit (with the paper mission none did)
    assert s["compared_setpoints"] == s["recorded_setpoints"] > 100
    assert s["exact_setpoints"] == s["compared_setpoints"]
    assert json.loads((out / "replay.json").read_text())["mission"] == "crossing"


def test_config_with_another_mission_warns_on_stderr_and_in_replay_json(
    crossing_flight: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    cfg = tmp_path / "paper.toml"
    cfg.write_text(
        "\n".join(
            'scenario = "paper"' if line.startswith("scenario =") else line
            for line in (crossing_flight / "companion.toml").read_text().splitlines()
        )
    )
    out = tmp_path / "paper"
    argv = ["replay", str(crossing_flight / "flight.tlog"), "--config", str(cfg)]
    assert main([*argv, "--out", str(out), "--json"]) == 0
    captured = capsys.readouterr()
    s = json.loads(captured.out)
    assert s["mission"] == "paper"
    assert s["mission_source"] == "--config"
    (warning,) = [w for w in s["warnings"] if "mission" in w]
    assert "'crossing'" in warning
    assert "'paper'" in warning
    assert f"warning: {warning}" in captured.err
    assert "note" not in captured.err
    assert json.loads((out / "replay.json").read_text())["warnings"] == s["warnings"]
    assert s["exact_setpoints"] < s["compared_setpoints"]  # another mission's plans


def test_mission_choice_when_the_log_names_none_one_unknown_or_several() -> None:
    default = load_companion_config(None, environ={})
    paper = load_scenario(default.mission.scenario).name
    none = choose_mission(default, explicit=False, log_missions=[])
    assert (none.mission.name, none.notes, none.warnings) == (paper, [], [])
    assert none.source == "the default configuration"
    unknown = choose_mission(default, explicit=False, log_missions=["no_such_mission"])
    assert unknown.mission.name == paper
    (warning,) = unknown.warnings
    assert "'no_such_mission'" in warning
    assert "does not resolve" in warning
    several = choose_mission(default, explicit=False, log_missions=["crossing", "trap"] * 2)
    assert several.mission.name == "crossing"
    assert several.config.mission.scenario.endswith("crossing.toml")
    assert several.config.link == default.link  # the default's other settings
    (warning,) = several.warnings
    assert "'crossing', 'trap'" in warning
    same = choose_mission(default, explicit=True, log_missions=[paper])
    assert (same.mission.name, same.notes, same.warnings) == (paper, [], [])


def test_replay_tlog_is_a_standard_tlog(
    same_config_replay: tuple[dict[str, Any], Path], monkeypatch: pytest.MonkeyPatch
) -> None:
    s, out = same_config_replay
    assert json.loads((out / "replay.json").read_text())["decisions"] == s["decisions"]
    monkeypatch.setenv("MAVLINK20", "1")
    from pymavlink import mavutil

    conn = mavutil.mavlink_connection(
        str(out / "replay.tlog"), dialect="ardupilotmega", robust_parsing=True
    )
    counts: dict[str, int] = {}
    ka = 0
    while (m := conn.recv_match()) is not None:
        t = m.get_type()
        counts[t] = counts.get(t, 0) + 1
        if t == "SET_POSITION_TARGET_LOCAL_NED":
            assert (m.get_srcSystem(), m.get_srcComponent()) == (1, 191)
        if t == "NAMED_VALUE_FLOAT" and m.name == "FPID_KA":
            ka += 1
    conn.close()
    assert "BAD_DATA" not in counts
    assert counts["SET_POSITION_TARGET_LOCAL_NED"] == s["decisions"]
    assert ka == s["decisions"] - s["decisions_by_reason"].get("no_position", 0)
    assert counts["LOCAL_POSITION_NED"] > 1000  # the vehicle's telemetry is kept


def _setup() -> ReplaySetup:
    cfg = load_companion_config(None, environ={})
    sc = load_scenario(cfg.mission.scenario)
    return ReplaySetup.from_config(cfg, sc, build_planner(sc))


def test_global_position_only_log_goes_through_home(tmp_path: Path) -> None:
    """Strip LOCAL_POSITION_NED from the ArduSub log: positions come from
    GLOBAL_POSITION_INT around HOME_POSITION, and agree with the local ones."""
    codec = MavlinkCodec(system_id=250, component_id=250)
    local: dict[int, tuple[float, float, float]] = {}
    stripped = tmp_path / "global_only.tlog"
    with TlogWriter(path=stripped) as w:
        for r in iter_tlog(TLOGS / "ardusub_rov_2023.tlog"):
            m = codec.receive_frame(r.frame)
            if m is not None and m.get_type() == "LOCAL_POSITION_NED":
                local[int(m.time_boot_ms)] = (m.x, m.y, m.z)
                continue
            w.write(r.timestamp_us, r.frame)
    tl = read_timeline(stripped)
    assert tl.sessions[0].local_positions == 0
    assert tl.sessions[0].global_positions > 780  # 792, less those before the HEARTBEAT
    setup = _setup()
    seen: list[tuple[float, float, float, float]] = []
    orig = setup.planner.step

    def spy(state: Any, obstacles: Any) -> Any:
        p = state.position_ned_m
        seen.append((state.t_s, float(p[0]), float(p[1]), float(p[2])))
        return orig(state, obstacles)

    setup.planner.step = spy  # type: ignore[method-assign]
    result = run_open_loop(tl, setup)
    assert result.sessions[0].position_source == "global_position_int"
    assert result.planned_steps > 700
    close = [
        math.dist((x, y, z), local[round(t * 1000)])
        for t, x, y, z in seen
        if round(t * 1000) in local
    ]
    assert len(close) > 500
    assert max(close) < 3.0  # a few metres: the EKF origin is not exactly home


def test_foreign_setpoints_counted_sessions_reset(
    capsys: pytest.CaptureFixture[str], tmp_path: Path
) -> None:
    s = _replay_json(
        capsys, str(TLOGS / "ardupilot_copter_sitl_guided_setpoints.tlog"), "--out", str(tmp_path)
    )
    assert s["messages"] == 38_012
    assert s["recorded_setpoints"] == 41
    assert s["max_abs_diff_mps"] is None  # position targets: no velocity of its own
    assert len(s["sessions"]) == 2
    assert all(ss["timing"] == "positions" for ss in s["sessions"])
    assert s["sessions"][1]["planned_steps"] > 0
    assert any("reset" in w for w in s["warnings"])


@pytest.mark.parametrize(
    "content",
    [b"", b"just some text\n" * 50, bytes(range(256)) * 300],
    ids=["empty", "text", "bytes"],
)
def test_not_a_tlog_exits_2(
    tmp_path: Path, content: bytes, capsys: pytest.CaptureFixture[str]
) -> None:
    p = tmp_path / "f.tlog"
    p.write_bytes(content)
    assert main(["replay", str(p), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert "not a tlog" in err
    assert not (tmp_path / "o" / "replay.tlog").exists()


def test_missing_file_and_bad_config_exit_2(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["replay", str(tmp_path / "nope.tlog")]) == 2
    assert "no such file" in capsys.readouterr().err
    bad = tmp_path / "bad.toml"
    bad.write_text("[failsafe]\nposition_stale_s = -1\n")
    log = TLOGS / "ardupilot_copter_sitl_mixed_v1_v2.tlog"
    assert main(["replay", str(log), "--config", str(bad), "--out", str(tmp_path)]) == 2
    assert "position_stale_s" in capsys.readouterr().err


def test_truncated_tlog_replays_with_a_summary(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    data = (TLOGS / "ardupilot_copter_sitl_mixed_v1_v2.tlog").read_bytes()
    p = tmp_path / "cut.tlog"
    p.write_bytes(data[: len(data) - 20])
    assert main(["replay", str(p), "--out", str(tmp_path / "o")]) == 0
    out = capsys.readouterr().out
    assert "truncated" in out
    assert "bad records skipped" in out
    s = json.loads((tmp_path / "o" / "replay.json").read_text())
    assert s["truncated_records"] == 1
    assert s["bad_records"] == 0


def test_progress_bar_only_on_a_terminal(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    log = TLOGS / "ardusub_rov_2023.tlog"  # 1.5 MB: above the bar's threshold
    assert main(["replay", str(log), "--out", str(tmp_path / "pipe")]) == 0
    assert capsys.readouterr().err == ""  # not a terminal: quiet
    master, slave = pty.openpty()
    try:
        proc = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "companion.cli",
                "replay",
                str(log),
                "--out",
                str(tmp_path / "tty"),
            ],
            stdout=subprocess.DEVNULL,
            stderr=slave,
            cwd=ROOT,
        )
        os.close(slave)
        seen = b""
        while True:
            r, _, _ = select.select([master], [], [], 60)
            if not r:
                break
            try:
                chunk = os.read(master, 4096)
            except OSError:
                break
            if not chunk:
                break
            seen += chunk
        assert proc.wait(60) == 0
    finally:
        os.close(master)
    assert b"reading [" in seen
    assert b"%" in seen
