"""``companion replay FILE.tlog``: arguments in, files and a summary out; nothing else.

Without ``--realtime``/``--speed``: read the log (a progress bar on a terminal), run the
planner of ``--config`` open loop over it, write ``OUT/replay.tlog`` and
``OUT/replay.json``, print the summary (``--json``: one JSON object). With them: send the
vehicle's recorded telemetry to ``--to`` at the recorded pace, FACTOR times faster.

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
from pathlib import Path
from typing import IO, Any, Final

from companion.io.tlog import iter_tlog
from companion.link.endpoints import Endpoint, EndpointError, EndpointKind
from companion.replay.files import (
    NotATlogError,
    read_timeline,
    write_replay_json,
    write_replay_tlog,
)
from companion.replay.openloop import ReplaySetup, run_open_loop
from companion.replay.player import play_udp, playback_frames
from companion.replay.summary import format_summary, summarize

__all__ = ["Progress", "run_replay_command"]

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


def run_replay_command(args: argparse.Namespace) -> int:
    path = Path(args.file)
    if not path.exists():
        return _fail(f"{path}: no such file")
    if not path.is_file():
        return _fail(f"{path}: not a file")
    if args.realtime or args.speed is not None:
        return _play(args, path)

    from companion.scenario.models import load_scenario  # noqa: PLC0415 - heavy imports
    from companion.settings import load_companion_config  # noqa: PLC0415
    from companion.sim.runner import build_planner  # noqa: PLC0415

    cfg = load_companion_config(args.config)  # ConfigError: cli.main reports it, exit 2
    scenario = load_scenario(cfg.mission.scenario)
    planner = build_planner(scenario)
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
    result = run_open_loop(timeline, ReplaySetup.from_config(cfg, scenario, planner))
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    tlog_out, json_out = out / "replay.tlog", out / "replay.json"
    write_replay_tlog(path, tlog_out, timeline, result, companion_ids=ids)
    summary = summarize(
        timeline,
        result,
        file=str(path),
        config=args.config or "configs/companion.toml",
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
