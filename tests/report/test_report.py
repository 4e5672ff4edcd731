"""``companion report``: figures and index.html from real tlogs and the recorded flight."""

from __future__ import annotations

import argparse
import builtins
import dataclasses
import json
import re
import struct
import sys
from pathlib import Path

import numpy as np
import pytest

from companion.cli import main
from companion.io.tlog import LINK_SENT, TlogWriter
from companion.link.codec import MavlinkCodec, build_message
from companion.report.analysis import load_report_config, obstacle_tracks, summarize
from companion.report.cli import (
    EXIT_BAD_INPUT,
    EXIT_NO_POSITION,
    INSTALL_HINT,
    make_report,
    run_report_command,
)
from companion.report.data import read_flight

TLOGS = Path(__file__).resolve().parents[1] / "data" / "tlogs"
FUZZY = Path(__file__).resolve().parents[2] / "configs" / "fuzzy" / "default.toml"
DPI = 40  # small figures: the tests check content, not looks
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
WITH_POSITION = [
    "ardupilot_copter_real_flight_2015.tlog",
    "ardupilot_copter_sitl_guided_setpoints.tlog",
    "ardupilot_copter_sitl_mixed_v1_v2.tlog",
    "ardusub_rov_2023.tlog",
]


def png_size(path: Path) -> tuple[int, int]:
    """Width and height from the PNG's IHDR (and that it is a PNG at all)."""
    raw = path.read_bytes()
    assert raw[:8] == PNG_MAGIC, f"{path.name} is not a PNG"
    assert raw[12:16] == b"IHDR"
    w, h = struct.unpack(">II", raw[16:24])
    return int(w), int(h)


def check_page(out: Path, drawn: list[str]) -> str:
    """index.html links exactly the PNGs in the folder, every one a sane PNG."""
    page = (out / "index.html").read_text(encoding="utf-8")
    linked = set(re.findall(r"<img src='([^']+)'", page))
    on_disk = {p.name for p in out.glob("*.png")}
    assert linked == on_disk == set(drawn)
    for name in on_disk:
        assert not Path(name).is_absolute()
        assert "/" not in name
        w, h = png_size(out / name)
        assert 200 <= w <= 4000
        assert 100 <= h <= 4000
        assert (out / name).stat().st_size > 2000
    return page


@pytest.fixture(scope="module")
def crossing_report(crossing_flight: Path, tmp_path_factory: pytest.TempPathFactory):
    out = tmp_path_factory.mktemp("crossing_report")
    result = make_report(
        crossing_flight / "flight.tlog",
        out,
        config=crossing_flight / "companion.toml",
        fis=FUZZY,
        dpi=DPI,
    )
    return out, result


def test_crossing_flight_has_every_figure(crossing_report) -> None:
    out, result = crossing_report
    keys = [f.key for f in result.drawn]
    assert keys == ["fig02", "fig04", "fig05", "fig06", "fig07", "fig08", "fig09_12", "limits"]
    assert not result.skipped
    page = check_page(out, [f.file for f in result.drawn if f.file])
    assert "Figures skipped" not in page
    for oid in ("bird_a", "bird_b", "drone_c", "balloon", "mast"):
        assert f"min clearance to {oid}" in page
    # float32 values at a limit are not flagged as over it (commanded a_lat is 4.0 at most)
    row = re.search(r"max commanded lateral acceleration.*?</tr>", page)
    assert row is not None
    assert "(over)" not in row.group(0)


@pytest.fixture(scope="module")
def crossing_data(crossing_flight: Path):
    return read_flight(crossing_flight / "flight.tlog")


def test_crossing_summary_matches_demo_metrics(crossing_flight: Path, crossing_data) -> None:
    """The window after the first setpoint is demo's: same numbers as its metrics.json."""
    metrics = json.loads((crossing_flight / "metrics.json").read_text())
    data = crossing_data
    cfg, _ = load_report_config(
        crossing_flight / "companion.toml", recorded_by_companion=data.recorded_by_companion
    )
    tracks, source = obstacle_tracks(data, cfg)
    assert source.startswith("the scenario's (crossing)")
    whole, control = summarize(data, cfg, tracks)
    assert control.name == "companion in control"
    for oid, want in metrics["min_clearance_by_obstacle_m"].items():
        assert control.min_clearance_by_obstacle_m[oid] == pytest.approx(want, abs=2e-3)
    assert control.distance_flown_m == pytest.approx(metrics["path_length_m"], abs=0.01)
    assert control.max_speed_mps == pytest.approx(metrics["max_speed_mps"], abs=1e-3)
    assert control.max_tilt_deg == pytest.approx(metrics["max_tilt_deg"], abs=0.01)
    assert control.max_lateral_accel_mps2 == pytest.approx(
        metrics["max_lateral_accel_mps2"], abs=0.01
    )
    assert whole.t_last_s == pytest.approx(metrics["duration_s"], abs=0.05)
    assert whole.samples > control.samples > 0
    # the gains are the companion's, within the fuzzy system's ranges
    lo, hi = control.gains["k_a"]
    assert 0.15 - 1e-6 <= lo < hi <= 1.2 + 1e-6
    assert data.companion_setpoints == metrics["setpoints_sent"]


def test_crossing_without_config_uses_the_obstacles_in_the_log(
    crossing_flight: Path, crossing_data
) -> None:
    """From the log's reports (as for a log without the companion's obstacle record, which
    the report prefers: tests/report/test_record.py): OBSTACLE_DISTANCE_3D points give the
    same closest clearance."""
    metrics = json.loads((crossing_flight / "metrics.json").read_text())
    assert crossing_data.record_tracks
    data = dataclasses.replace(crossing_data, record_tracks=[])
    cfg, _ = load_report_config(None, recorded_by_companion=True)
    tracks, source = obstacle_tracks(data, cfg)
    assert "OBSTACLE_DISTANCE_3D" in source
    assert {t.source for t in tracks} == {"OBSTACLE_DISTANCE_3D", "ADSB_VEHICLE"}
    control = summarize(data, cfg, tracks)[1]
    point_tracks = {
        k: v for k, v in control.min_clearance_by_obstacle_m.items() if k.startswith("mav3d")
    }
    want = metrics["min_clearance_m"]
    # points arrive at 10 Hz (the scenario samples at 50 Hz): a few cm of difference at most
    assert min(point_tracks.values()) == pytest.approx(want, abs=0.05)


def test_crossing_report_from_the_command_line(crossing_flight: Path, tmp_path: Path) -> None:
    out = tmp_path / "r"
    rc = main(["report", str(crossing_flight / "flight.tlog"), "--out", str(out)])
    assert rc == 0
    page = (out / "index.html").read_text(encoding="utf-8")
    assert "fig04_path.png" in page
    assert "fig06_k_a.png" in page


@pytest.mark.parametrize("name", WITH_POSITION)
def test_real_logs_with_position_give_a_report(name: str, tmp_path: Path) -> None:
    result = make_report(TLOGS / name, tmp_path, dpi=DPI)
    drawn = {f.key for f in result.drawn}
    assert {"fig04", "limits"} <= drawn
    page = check_page(tmp_path, [f.file for f in result.drawn if f.file])
    skipped = {f.key for f in result.skipped}
    # foreign logs: no planner gains, so Figs 6-8 are skipped and said to be
    assert {"fig06", "fig07", "fig08"} <= skipped
    for key in skipped:
        assert f"id='skipped-{key}'" in page
    assert result.data is not None
    assert result.data.position.count > 100
    assert "No position data" not in page


def test_real_2015_flight_numbers(tmp_path: Path) -> None:
    """The 2015 ArduCopter flight: SOURCES.md says 13.3 m highest relative altitude; its
    GLOBAL_POSITION_INT-only stretches are placed through the first fix and aligned."""
    data = read_flight(TLOGS / "ardupilot_copter_real_flight_2015.tlog")
    assert data.messages == 75_477
    assert data.dropped == {"bad_crc": 1314}
    assert data.position_from_global.any()
    assert not data.position_from_global.all()
    assert data.global_origin is not None
    assert "aligned" in data.global_origin
    alt = -data.position.values[:, 2]
    assert 12.0 < float(alt.max()) < 14.5
    assert float(alt.min()) > -3.0
    assert np.all(np.diff(data.position.t) >= 0)
    assert data.segments == 2  # the vehicle's clock restarted once within the log


def test_real_sitl_log_has_wind_and_setpoints(tmp_path: Path) -> None:
    result = make_report(TLOGS / "ardupilot_copter_sitl_guided_setpoints.tlog", tmp_path, dpi=DPI)
    assert result.data is not None
    assert result.data.wind_message == "WIND"
    assert result.data.setpoints == 41
    assert "fig05" in {f.key for f in result.drawn}


def test_px4_bench_log_without_position_exits_1_with_a_report(tmp_path: Path, capsys) -> None:
    out = tmp_path / "px4"
    rc = main(["report", str(TLOGS / "px4_quad_bench_v1_to_v2.tlog"), "--out", str(out)])
    assert rc == EXIT_NO_POSITION
    err = capsys.readouterr().err
    assert "no position data" in err
    page = (out / "index.html").read_text(encoding="utf-8")
    assert "No position data" in page
    assert "<img" not in page
    assert "HEARTBEAT" in page  # the message counts are there
    assert not list(out.glob("*.png"))


def test_fis_alone_draws_the_rule_surfaces(tmp_path: Path) -> None:
    rc = main(["report", "--fis", str(FUZZY), "--out", str(tmp_path)])
    assert rc == 0
    check_page(tmp_path, ["fig02_rule_surfaces.png"])


def test_not_a_tlog_is_bad_input(tmp_path: Path, capsys) -> None:
    bad = tmp_path / "notes.tlog"
    bad.write_text("this is not a telemetry log\n" * 50)
    assert main(["report", str(bad), "--out", str(tmp_path / "o")]) == EXIT_BAD_INPUT
    assert "not a tlog" in capsys.readouterr().err
    assert main(["report", str(tmp_path / "missing.tlog")]) == EXIT_BAD_INPUT
    assert "cannot read" in capsys.readouterr().err
    assert main(["report", "--out", str(tmp_path / "o")]) == EXIT_BAD_INPUT
    assert "--fis" in capsys.readouterr().err


def test_bad_config_is_bad_input(tmp_path: Path, capsys) -> None:
    cfg = tmp_path / "bad.toml"
    cfg.write_text("[link]\nsystem_id = 999\n")
    tlog = TLOGS / "ardupilot_copter_sitl_mixed_v1_v2.tlog"
    rc = main(["report", str(tlog), "--config", str(cfg), "--out", str(tmp_path / "o")])
    assert rc == EXIT_BAD_INPUT
    assert "system_id" in capsys.readouterr().err
    rc = main(["report", "--fis", str(cfg), "--out", str(tmp_path / "o")])
    assert rc == EXIT_BAD_INPUT


def test_missing_matplotlib_says_how_to_install(monkeypatch, tmp_path: Path, capsys) -> None:
    real_import = builtins.__import__

    def no_matplotlib(name: str, *args, **kwargs):
        if name == "matplotlib" or name.startswith("matplotlib."):
            raise ModuleNotFoundError(f"No module named {name!r}", name=name)
        return real_import(name, *args, **kwargs)

    for mod in [m for m in sys.modules if m == "matplotlib" or m.startswith("matplotlib.")]:
        monkeypatch.delitem(sys.modules, mod)
    monkeypatch.setattr(builtins, "__import__", no_matplotlib)
    args = argparse.Namespace(file=None, out=str(tmp_path / "o"), fis=str(FUZZY), config=None)
    assert run_report_command(args) == EXIT_BAD_INPUT
    err = capsys.readouterr().err
    assert INSTALL_HINT in err
    assert "pip install 'fpid-apfm-companion[plot]'" in err
    assert not (tmp_path / "o").exists()


def _write_foreign(path: Path, *, gains: bool) -> None:
    """A small synthetic log: positions (and, if asked, FPID gains), no wind, no obstacles."""
    veh = MavlinkCodec(system_id=1, component_id=1)
    comp = MavlinkCodec(system_id=1, component_id=191)
    with TlogWriter(path=path) as w:
        for i in range(200):
            t_ms = 1000 + 20 * i
            ts = 1_700_000_000_000_000 + t_ms * 1000
            x = 0.05 * i
            msg = build_message(
                "LOCAL_POSITION_NED", time_boot_ms=t_ms, x=x, y=0.0, z=-5.0, vx=2.5, vy=0.0, vz=0.0
            )
            w.write(ts, veh.send(msg), link=0)
            if gains:
                nv = build_message(
                    "NAMED_VALUE_FLOAT", time_boot_ms=t_ms, name="FPID_KA", value=0.5
                )
                w.write(ts + 100, comp.send(nv), link=LINK_SENT)


def test_missing_pieces_are_skipped_and_listed(tmp_path: Path) -> None:
    log = tmp_path / "synthetic.tlog"
    _write_foreign(log, gains=True)
    out = tmp_path / "o"
    result = make_report(log, out, dpi=DPI)
    drawn = {f.key for f in result.drawn}
    skipped = {f.key: f.skipped for f in result.skipped}
    assert drawn == {"fig04", "fig06", "limits"}
    assert set(skipped) == {"fig05", "fig07", "fig08", "fig09_12"}
    page = check_page(out, [f.file for f in result.drawn if f.file])
    assert "no wind messages" in page
    assert "no FPID_KB values" in page
    assert "no obstacles" in page
    w = result.data
    assert w is not None
    (whole,) = summarize(w, load_report_config(None, recorded_by_companion=True)[0], [])
    assert whole.distance_flown_m == pytest.approx(0.05 * 199, rel=1e-6)
    assert whole.gains["k_a"] == (0.5, 0.5)


@pytest.mark.slow
@pytest.mark.parametrize("name", [*WITH_POSITION, "px4_quad_bench_v1_to_v2.tlog"])
def test_real_logs_full_size(name: str, tmp_path: Path) -> None:
    """The command as users run it (default dpi), with --fis, on every real log."""
    rc = main(["report", str(TLOGS / name), "--fis", str(FUZZY), "--out", str(tmp_path)])
    assert rc == (EXIT_NO_POSITION if name.startswith("px4") else 0)
    drawn = [p.name for p in tmp_path.glob("*.png")]
    assert "fig02_rule_surfaces.png" in drawn
    check_page(tmp_path, drawn)
