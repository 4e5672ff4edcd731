"""``companion report [FILE.tlog] [--out DIR] [--fis TOML] [--config TOML]``.

Writes ``DIR/index.html`` and the PNG figures it links (see :mod:`companion.report.figures`
and :mod:`companion.report.html`).

Exit codes: 0 the report was written; 1 the log has no position data (the report is still
written: log facts, message counts and the list of figures skipped, each with the reason);
2 bad input: no file and no ``--fis``, a file that cannot be read or is not a tlog, a bad
configuration, or matplotlib missing (the message says how to install it).
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

from companion.errors import ConfigError
from companion.report.analysis import (
    ReportConfig,
    load_report_config,
    obstacle_tracks,
    summarize,
)
from companion.report.data import FlightData, ObstacleTrack, read_flight
from companion.report.figures import FigureEntry, render_flight, render_rule_surfaces
from companion.report.html import ReportPage, write_index
from companion.tlogread import NotATlogError

if TYPE_CHECKING:
    from companion.fuzzy import FuzzyConfig

__all__ = [
    "EXIT_BAD_INPUT",
    "EXIT_NO_POSITION",
    "EXIT_OK",
    "INSTALL_HINT",
    "ReportError",
    "ReportResult",
    "make_report",
    "matplotlib_missing",
    "run_report_command",
]

EXIT_OK = 0
EXIT_NO_POSITION = 1
EXIT_BAD_INPUT = 2
INSTALL_HINT = "pip install 'fpid-apfm-companion[plot]'"
DEFAULT_DPI = 100.0


class ReportError(Exception):
    """Bad input for a report (the message says what and why); exit code 2."""


@dataclass(slots=True)
class ReportResult:
    index: Path
    figures: list[FigureEntry]
    data: FlightData | None = None
    notes: list[str] = field(default_factory=list)
    config: ReportConfig | None = None

    @property
    def drawn(self) -> list[FigureEntry]:
        return [f for f in self.figures if f.file]

    @property
    def skipped(self) -> list[FigureEntry]:
        return [f for f in self.figures if not f.file]


def matplotlib_missing() -> str | None:
    """None when matplotlib imports, else the message telling how to install it."""
    try:
        import matplotlib as mpl  # noqa: F401, PLC0415
    except ImportError as exc:
        return (
            f"companion report needs matplotlib, which is not installed ({exc}); "
            f"install the plot extra: {INSTALL_HINT}"
        )
    return None


def _load_fis(fis: Path | None) -> FuzzyConfig | None:
    """The fuzzy system of ``--fis`` (ConfigError when it is bad), or None without one."""
    if fis is None:
        return None
    from companion.fuzzy import load_fuzzy_config  # noqa: PLC0415

    return load_fuzzy_config(fis)


def _read_tlog(tlog: Path | None) -> FlightData | None:
    """The flight in ``tlog`` (ReportError when it cannot be read), or None without one."""
    if tlog is None:
        return None
    try:
        return read_flight(tlog)
    except NotATlogError as exc:
        raise ReportError(str(exc)) from None
    except OSError as exc:
        raise ReportError(f"{tlog}: cannot read ({exc.strerror or exc})") from None


def _obstacle_kind(tracks: list[ObstacleTrack]) -> str:
    """Where the obstacles drawn came from, for the page's note (ReportPage.obstacle_kind)."""
    kind = tracks[0].source if tracks else ""
    if kind not in ("record", "scenario"):
        kind = "log" if tracks else ""
    return kind


def _several_missions_note(data: FlightData) -> str | None:
    if len(set(data.missions)) <= 1:
        return None
    return (
        "the log holds several daemon sessions with different missions ("
        + ", ".join(dict.fromkeys(data.missions))
        + f"): the first, {data.mission!r}, gives the nominal path and limits"
    )


def _report_flight(
    page: ReportPage, data: FlightData, config: Path | None, out_dir: Path, dpi: float
) -> ReportConfig:
    """Fill ``page`` with the flight (its notes, summary and figures, drawn in ``out_dir``);
    return the report configuration used."""
    notes = page.notes
    cfg, cfg_notes = load_report_config(
        config, recorded_by_companion=data.recorded_by_companion, mission=data.mission
    )
    notes.extend(cfg_notes)
    missions_note = _several_missions_note(data)
    if missions_note is not None:
        notes.append(missions_note)
    tracks, source = obstacle_tracks(data, cfg)
    if data.record_incomplete:
        notes.append(
            f"{data.record_incomplete} incomplete obstacle record snapshot(s) (a lost "
            "frame or a cut log) were dropped, not guessed at"
        )
    page.title = f"Flight report: {data.path.name}"
    page.data, page.config, page.obstacle_source = data, cfg, source
    page.obstacle_kind = _obstacle_kind(tracks)
    page.windows = summarize(data, cfg, tracks)
    if not data.has_position:
        notes.append(
            "no position data (LOCAL_POSITION_NED or GLOBAL_POSITION_INT) in this log: "
            "the flight figures are skipped; the log facts and message counts are below"
        )
    page.figures.extend(render_flight(data, cfg, tracks, source, out_dir, dpi))
    return cfg


def make_report(
    tlog: Path | None,
    out_dir: Path,
    *,
    config: Path | None = None,
    fis: Path | None = None,
    dpi: float = DEFAULT_DPI,
) -> ReportResult:
    """Read, draw, write. Raises :class:`ReportError` for bad input, ConfigError for a bad
    configuration file."""
    if tlog is None and fis is None:
        raise ReportError("give a .tlog to report on, or --fis TOML for the rule surfaces")
    fuzzy = _load_fis(fis)
    data = _read_tlog(tlog)
    out_dir.mkdir(parents=True, exist_ok=True)
    figures: list[FigureEntry] = []
    notes: list[str] = []
    result_cfg: ReportConfig | None = None
    page = ReportPage(title="Flight report", figures=figures, notes=notes)
    if fuzzy is not None and fis is not None:
        figures.append(render_rule_surfaces(fuzzy, out_dir, dpi, str(fis)))
    if data is not None:
        result_cfg = _report_flight(page, data, config, out_dir, dpi)
    elif fis is not None:
        page.title = f"Fuzzy rule surfaces: {fis.name}"
    index = write_index(page, out_dir)
    return ReportResult(index, figures, data, notes, result_cfg)


def run_report_command(args: argparse.Namespace) -> int:
    missing = matplotlib_missing()
    if missing is not None:
        print(f"companion: {missing}", file=sys.stderr)
        return EXIT_BAD_INPUT
    tlog = Path(args.file) if args.file else None
    try:
        result = make_report(
            tlog,
            Path(args.out),
            config=Path(args.config) if args.config else None,
            fis=Path(args.fis) if args.fis else None,
        )
    except ReportError as exc:
        print(f"companion: report: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except ConfigError as exc:
        print(f"companion: report: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    for note in result.notes:
        print(f"note: {note}", file=sys.stderr)
    for f in result.skipped:
        print(f"skipped {f.title}: {f.skipped}", file=sys.stderr)
    print(f"report: {result.index} ({len(result.drawn)} figures, {len(result.skipped)} skipped)")
    if result.data is not None and not result.data.has_position:
        print(
            f"companion: report: {result.data.path}: no position data; the report lists what "
            "the log holds",
            file=sys.stderr,
        )
        return EXIT_NO_POSITION
    return EXIT_OK
