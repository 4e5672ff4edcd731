"""``companion replay FILE.tlog``: arguments in, files and a summary out; nothing else.

Without ``--realtime``/``--speed``: read the log (a progress bar on a terminal), run the
planner of ``--config`` open loop over it, write ``OUT/replay.tlog`` and
``OUT/replay.json``, print the summary (``--json``: one JSON object). With them: send the
vehicle's recorded telemetry to ``--to`` at the recorded pace, FACTOR times faster.

The mission (:func:`choose_mission`), as ``companion report`` takes it: without
``--config``, the one the log names (the daemon's ``FPID mission: <name>`` record, found
by name only with :func:`companion.tlogread.resolve_mission`), with the default
configuration's other settings; a note on stderr says so. A log that names none is
replayed with the default configuration's mission; one whose mission does not resolve
too, with a warning. With ``--config``, its mission, and a warning when the log names
another. Warnings go to stderr and into ``replay.json``'s ``warnings``; notes and
warnings alike never touch stdout, so ``--json`` stays one object.

Exit codes: 0 done; 2 bad input (no such file, not a tlog, a bad configuration, a bad
``--to`` or ``--speed``).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any, Final

from companion.io.tlog import iter_tlog
from companion.link.endpoints import Endpoint, EndpointError, EndpointKind
from companion.mission.models import Mission, load_mission
from companion.replay.files import (
    NotATlogError,
    read_timeline,
    write_replay_json,
    write_replay_tlog,
)
from companion.replay.openloop import ReplaySetup, run_open_loop
from companion.replay.player import play_udp, playback_frames
from companion.replay.summary import format_summary, summarize
from companion.settings import CompanionConfig
from companion.tlogread import resolve_mission

__all__ = ["MissionChoice", "Progress", "choose_mission", "run_replay_command"]

EXIT_OK: Final = 0
EXIT_BAD_INPUT: Final = 2
#: Files smaller than this replay in a blink: no progress bar.
PROGRESS_MIN_BYTES: Final = 1 << 20


class Progress:
    """A one-line progress bar on ``stream`` when it is a terminal; silent otherwise."""

    def __init__(
        self, total: int, *, stream: IO[str], label: str = "reading", width: int = 30
    ) -> None:
        self.total = max(total, 1)
        self.stream = stream
        self.label = label
        self.width = width
        isatty = getattr(stream, "isatty", None)
        self.enabled = bool(isatty and isatty())
        self._last = -1.0
        self._shown = False

    def __call__(self, done: int) -> None:
        if not self.enabled:
            return
        now = time.monotonic()
        if now - self._last < 0.1 and done < self.total:
            return
        self._last = now
        frac = min(max(done / self.total, 0.0), 1.0)
        fill = round(frac * self.width)
        bar = "#" * fill + "." * (self.width - fill)
        mb = 1 << 20
        self.stream.write(
            f"\r{self.label} [{bar}] {frac * 100:3.0f}%  {done / mb:.1f}/{self.total / mb:.1f} MB"
        )
        self.stream.flush()
        self._shown = True

    def close(self) -> None:
        if self._shown:
            self.stream.write("\r" + " " * (self.width + 40) + "\r")
            self.stream.flush()
            self._shown = False


def _fail(text: str) -> int:
    print(f"companion replay: {text}", file=sys.stderr)
    return EXIT_BAD_INPUT


@dataclass(slots=True)
class MissionChoice:
    """The mission replayed, where it came from, and what to tell the user about it."""

    config: CompanionConfig  # its ``mission.scenario`` names the mission replayed
    mission: Mission
    source: str  # where the mission came from, for the summary
    notes: list[str] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)


def choose_mission(
    cfg: CompanionConfig, *, explicit: bool, log_missions: list[str]
) -> MissionChoice:
    """The mission to replay (module notes): ``cfg`` is ``--config``'s when ``explicit``,
    else the default configuration; ``log_missions`` the names the log's mission records
    give, in file order. Raises ConfigError when the configuration's mission is the one
    replayed and does not load."""
    named = list(dict.fromkeys(log_missions))
    if explicit:
        sc = load_mission(cfg.mission.scenario)
        choice = MissionChoice(cfg, sc, "--config")
        other = [m for m in named if m != sc.name]
        if other:
            choice.warnings.append(
                f"the log says mission {', '.join(map(repr, other))} was flown, but "
                f"--config's mission is {sc.name!r}: the replay plans {sc.name!r}, so its "
                "setpoints need not match the recorded ones"
            )
        return choice
    if not named:
        return MissionChoice(cfg, load_mission(cfg.mission.scenario), "the default configuration")
    msc, where = resolve_mission(named[0])
    if msc is not None:
        mission_cfg = cfg.mission.model_copy(update={"scenario": where})
        choice = MissionChoice(
            cfg.model_copy(update={"mission": mission_cfg}), msc, "the log's mission record"
        )
        choice.notes.append(
            f"the log names mission {msc.name!r}: replaying it ({where}) with the default "
            "configuration's other settings (give --config for others)"
        )
    else:
        choice = MissionChoice(cfg, load_mission(cfg.mission.scenario), "the default configuration")
        choice.warnings.append(
            f"the log names mission {named[0]!r}, which does not resolve to a scenario "
            f"({where}): the default configuration's mission {choice.mission.name!r} is "
            "replayed instead (give --config for the right one)"
        )
    if len(named) > 1:
        choice.warnings.append(
            f"the log holds daemon runs of several missions ({', '.join(map(repr, named))}): "
            f"every session is replayed with {choice.mission.name!r}"
        )
    return choice


def run_replay_command(args: argparse.Namespace) -> int:
    path = Path(args.file)
    if not path.exists():
        return _fail(f"{path}: no such file")
    if not path.is_file():
        return _fail(f"{path}: not a file")
    if args.realtime or args.speed is not None:
        return _play(args, path)

    from companion.planner.build import build_planner  # noqa: PLC0415 - heavy imports
    from companion.settings import load_companion_config  # noqa: PLC0415

    cfg = load_companion_config(args.config)  # ConfigError: cli.main reports it, exit 2
    ids = (cfg.link.system_id, cfg.link.component_id)
    size = path.stat().st_size
    progress = Progress(size, stream=sys.stderr) if size >= PROGRESS_MIN_BYTES else None
    try:
        timeline = read_timeline(path, companion_ids=ids, progress=progress)
    except NotATlogError as exc:
        return _fail(str(exc))
    finally:
        if progress is not None:
            progress.close()
    choice = choose_mission(cfg, explicit=args.config is not None, log_missions=timeline.missions)
    for note in choice.notes:
        print(f"companion replay: note: {note}", file=sys.stderr)
    for warning in choice.warnings:
        print(f"companion replay: warning: {warning}", file=sys.stderr)
    planner = build_planner(choice.mission)
    result = run_open_loop(
        timeline, ReplaySetup.from_config(choice.config, choice.mission, planner)
    )
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    tlog_out, json_out = out / "replay.tlog", out / "replay.json"
    write_replay_tlog(path, tlog_out, timeline, result, companion_ids=ids)
    summary = summarize(
        timeline,
        result,
        file=str(path),
        config=args.config or "configs/companion.toml",
        mission=choice.mission.name,
        mission_source=choice.source,
        warnings=choice.warnings,
        outputs={"tlog": str(tlog_out), "json": str(json_out)},
    )
    write_replay_json(json_out, summary)
    if args.json:
        print(json.dumps(summary))
    else:
        print(format_summary(summary))
    return EXIT_OK


def _play(args: argparse.Namespace, path: Path) -> int:
    speed = 1.0 if args.speed is None else float(args.speed)
    if not (math.isfinite(speed) and speed > 0):
        return _fail(f"--speed {args.speed}: must be a number > 0")
    try:
        ep = Endpoint.parse(args.to)
    except EndpointError as exc:
        return _fail(f"--to {args.to}: {exc}")
    if ep.kind is not EndpointKind.UDPOUT:
        return _fail(f"--to {args.to}: playback sends to a udpout:HOST:PORT endpoint")
    host, port = ep.address
    try:
        timeline = read_timeline(path)
    except NotATlogError as exc:
        return _fail(str(exc))
    frames = playback_frames(((r.timestamp_us, r.frame) for r in iter_tlog(path)), timeline)
    recorded_s = frames[-1][0] if frames else 0.0
    if not args.json:
        print(
            f"playing {len(frames):,} vehicle frames ({recorded_s:.1f} s recorded) "
            f"to {ep} at {speed:g}x",
            file=sys.stderr,
        )
    try:
        st = asyncio.run(play_udp(frames, host, port, speed=speed))
    except KeyboardInterrupt:
        print("companion replay: stopped", file=sys.stderr)
        return EXIT_OK
    summary: dict[str, Any] = {
        "file": str(path),
        "mode": "play",
        "to": str(ep),
        "speed": speed,
        "messages": timeline.stats.messages,
        "bad_records": timeline.stats.bad_records,
        "frames_sent": st.frames,
        "recorded_s": round(recorded_s, 3),
        "duration_s": round(st.duration_s, 3),
        "late_frames": st.late_frames,
    }
    if args.json:
        print(json.dumps(summary))
    else:
        print(
            f"sent {st.frames:,} frames in {st.duration_s:.1f} s "
            f"({st.late_frames} late by more than 50 ms)"
        )
    return EXIT_OK
