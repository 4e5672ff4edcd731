"""The ``companion`` command: parse arguments, load configuration, run; nothing else.

Exit codes: 0 success; 1 the run failed its goal (``sim``: not completed, or a
collision); 2 bad input (a bad scenario or configuration file, bad arguments).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Callable, Sequence
from typing import Any

from companion import __version__
from companion.errors import ConfigError

__all__ = ["main"]

EXIT_OK = 0
EXIT_FAILED = 1
EXIT_BAD_INPUT = 2

#: the subcommands that need an extra beyond what `companion run` imports: the extra and the
#: third-party modules it brings (checked before the subcommand imports anything heavy)
EXTRAS_NEEDED: dict[str, tuple[str, tuple[str, ...]]] = {
    # scikit-fuzzy imports scipy, networkx and packaging without declaring them
    "bench": ("bench", ("skfuzzy", "scipy", "networkx", "packaging")),
}


def missing_extra(command: str) -> str | None:
    """None when ``command`` has what it imports, else the message naming the install."""
    import importlib.util  # noqa: PLC0415

    if command not in EXTRAS_NEEDED:
        return None
    extra, modules = EXTRAS_NEEDED[command]
    absent = [m for m in modules if importlib.util.find_spec(m) is None]
    if not absent:
        return None
    return (
        f"companion {command} needs the {extra!r} extra, which is not installed "
        f"(no module {', '.join(absent)}): pip install 'fpid-apfm-companion[{extra}]'"
    )


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="companion",
        description="FPID-APFM offboard companion: planner, simulation and tools.",
    )
    ap.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    sub = ap.add_subparsers(dest="command", required=True, metavar="COMMAND")

    sim = sub.add_parser(
        "sim", help="fly a scenario in-process in simulated time and print its metrics"
    )
    sim.add_argument(
        "--scenario",
        default="paper",
        help="scenario file, or a name from configs/scenarios (default: paper)",
    )
    sim.add_argument("--planner", choices=("fpid", "classic"), help="override the scenario's")
    sim.add_argument(
        "--plant",
        choices=("pointmass", "quadrotor"),
        default="pointmass",
        help="vehicle model (default: pointmass)",
    )
    sim.add_argument("--json", action="store_true", help="one JSON object on stdout")

    run = sub.add_parser("run", help="the daemon: fly the mission through the autopilot")
    run.add_argument("--config", help="TOML file (default: configs/companion.toml)")

    demo = sub.add_parser(
        "demo", help="sim-bridge and the companion in lockstep over loopback UDP: the whole loop"
    )
    demo.add_argument("--scenario", default="paper", help="name or file (default: paper)")
    demo.add_argument("--out", default="out/demo", help="output folder (default: out/demo)")
    demo.add_argument("--personality", choices=("px4", "ardupilot"), default="px4")
    demo.add_argument("--mqtt", default="mqtt://127.0.0.1:1883", help="broker for the movers")
    demo.add_argument("--json", action="store_true", help="one JSON object on stdout")

    check = sub.add_parser(
        "check-config", help="validate a daemon configuration file (and what it refers to)"
    )
    check.add_argument("file", nargs="?", help="TOML file (default: configs/companion.toml)")

    replay = sub.add_parser(
        "replay", help="run the planner open loop over a recorded flight (.tlog)"
    )
    replay.add_argument("file", help="the .tlog to replay")
    replay.add_argument(
        "--config",
        help="companion TOML replayed (default: configs/companion.toml, the log's mission)",
    )
    replay.add_argument("--out", default="out/replay", help="output folder (default: out/replay)")
    replay.add_argument("--json", action="store_true", help="one JSON summary object on stdout")
    pace = replay.add_mutually_exclusive_group()
    pace.add_argument(
        "--realtime",
        action="store_true",
        help="send the recorded telemetry to --to at the recorded pace (as mavplayback does)",
    )
    pace.add_argument(
        "--speed", type=float, metavar="FACTOR", help="like --realtime, FACTOR times faster"
    )
    replay.add_argument(
        "--to",
        default="udpout:127.0.0.1:14540",
        help="endpoint for --realtime/--speed (default: udpout:127.0.0.1:14540)",
    )

    report = sub.add_parser(
        "report", help="the paper's figures (PNG) and an index.html from one .tlog"
    )
    report.add_argument("file", nargs="?", help="the .tlog (optional with --fis)")
    report.add_argument("--out", default="out/report", help="output folder (default: out/report)")
    report.add_argument(
        "--fis", metavar="TOML", help="also draw the fuzzy rule surfaces (Fig 2) of this file"
    )
    report.add_argument(
        "--config", help="companion TOML for the nominal path, obstacles and limits drawn"
    )

    bench = sub.add_parser("bench", help="measure speed and accuracy on this machine")
    bench.add_argument("--json", action="store_true", help="one JSON object on stdout")
    bench.add_argument(
        "--quick", action="store_true", help="small samples (a smoke run, not the figures)"
    )
    return ap


_SIM_ROWS = (
    ("completed", "completed"),
    ("collisions", "collisions (ticks)"),
    ("min_clearance_m", "min clearance (m)"),
    ("tracking_rms_m", "tracking RMS (m)"),
    ("path_length_m", "path length (m)"),
    ("rms_jerk_mps3", "RMS jerk (m/s^3)"),
    ("max_speed_mps", "max speed (m/s)"),
    ("max_lateral_accel_mps2", "max lateral accel (m/s^2)"),
    ("max_tilt_deg", "max tilt (deg)"),
    ("limit_violations", "limit violations"),
    ("escape_episodes", "local-minimum escapes"),
    ("duration_s", "simulated time (s)"),
    ("wall_s", "wall time (s)"),
    ("realtime_factor", "real-time factor"),
)


_MAX_SHOWN = 8


def _print_sim(m: dict[str, Any]) -> None:
    print(f"scenario {m['scenario']}  planner {m['planner']}  plant {m['plant']}")
    for key, label in _SIM_ROWS:
        print(f"  {label:28} {m[key]}")
    by = m["min_clearance_by_obstacle_m"]
    shown = sorted(by.items(), key=lambda kv: math.inf if kv[1] is None else kv[1])[:_MAX_SHOWN]
    more = f" (closest {_MAX_SHOWN} of {len(by)})" if len(by) > _MAX_SHOWN else ""
    print(f"  min clearance by obstacle (m){more}:")
    for k, v in shown:
        print(f"    {k:26} {v}")


def _cmd_sim(args: argparse.Namespace) -> int:
    from sim_bridge.runner import run_scenario  # noqa: PLC0415
    from sim_bridge.scenario import load_scenario  # noqa: PLC0415

    scenario = load_scenario(args.scenario)
    result = run_scenario(scenario, planner=args.planner, plant=args.plant)
    m = result.metrics
    if args.json:
        print(json.dumps(m))
    else:
        _print_sim(m)
    return EXIT_OK if m["completed"] and m["collisions"] == 0 else EXIT_FAILED


def _cmd_bench(args: argparse.Namespace) -> int:
    from fpid_harness.bench import format_bench, run_bench  # noqa: PLC0415

    results = run_bench(quick=args.quick)
    if args.json:
        print(json.dumps(results))
    else:
        print(format_bench(results))
    return EXIT_OK


def _cmd_run(args: argparse.Namespace) -> int:
    import asyncio  # noqa: PLC0415
    import contextlib  # noqa: PLC0415
    import logging  # noqa: PLC0415
    import signal  # noqa: PLC0415

    from companion.logs import configure_logging  # noqa: PLC0415
    from companion.service import CompanionService  # noqa: PLC0415
    from companion.settings import load_companion_config  # noqa: PLC0415

    cfg = load_companion_config(args.config)
    configure_logging(cfg.log.level, cfg.log.format)
    service = CompanionService(cfg)

    async def main() -> None:
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            with contextlib.suppress(NotImplementedError, RuntimeError):
                loop.add_signal_handler(sig, stop.set)
        stats = await service.run(stop)
        logging.getLogger("companion").info(
            "stopped: %d messages in, %d plans, %d setpoints sent",
            stats.messages_in,
            stats.plans,
            stats.setpoints_sent,
            extra={
                "messages_in": stats.messages_in,
                "plans": stats.plans,
                "setpoints_sent": stats.setpoints_sent,
                "brakes": stats.brakes,
            },
        )

    from companion.io.busypoll import new_event_loop  # noqa: PLC0415

    with asyncio.Runner(loop_factory=lambda: new_event_loop(cfg.link.busy_poll_us)) as runner:
        runner.run(main())
    return EXIT_OK


def _cmd_demo(args: argparse.Namespace) -> int:
    from pathlib import Path  # noqa: PLC0415

    from fpid_harness.demo import run_demo  # noqa: PLC0415

    m = run_demo(
        scenario=args.scenario,
        out_dir=Path(args.out),
        personality=args.personality,
        mqtt_url=args.mqtt,
    )
    if args.json:
        print(json.dumps(m))
    else:
        print(
            f"demo {m['scenario']} ({m['personality']}, obstacles via {m['obstacle_source']}): "
            f"{args.out}/flight.tlog, {args.out}/metrics.json"
        )
        for key in (
            "completed",
            "collisions",
            "min_clearance_m",
            "tracking_rms_m",
            "max_speed_mps",
            "max_tilt_deg",
            "limit_violations",
            "setpoints_sent",
            "setpoint_rate_hz",
            "duration_s",
            "wall_s",
        ):
            print(f"  {key:28} {m[key]}")
    return EXIT_OK if m["completed"] and m["collisions"] == 0 else EXIT_FAILED


def _cmd_check_config(args: argparse.Namespace) -> int:
    from companion.fuzzy import load_fuzzy_config  # noqa: PLC0415
    from companion.mission.models import load_mission  # noqa: PLC0415
    from companion.settings import load_companion_config  # noqa: PLC0415

    cfg = load_companion_config(args.file)
    scenario = load_mission(cfg.mission.scenario)
    load_fuzzy_config(scenario.planner.fuzzy_path())
    ep = cfg.link.parsed_endpoint()
    print(f"configuration OK: {args.file or 'configs/companion.toml'}")
    print(f"  link      {ep} as {cfg.link.system_id}/{cfg.link.component_id}")
    print(
        f"  mission   scenario {scenario.name}: {scenario.path.kind} path, "
        f"{len(scenario.obstacles)} configured obstacles, planner {scenario.planner.kind}"
    )
    print(
        f"  mqtt      {'on ' + cfg.mqtt.url + ' ' + cfg.mqtt.topic if cfg.mqtt.enabled else 'off'}"
    )
    print(f"  record    {cfg.record.tlog or 'off'}")
    return EXIT_OK


def _cmd_replay(args: argparse.Namespace) -> int:
    from companion.replay.cli import run_replay_command  # noqa: PLC0415

    return run_replay_command(args)


def _cmd_report(args: argparse.Namespace) -> int:
    from companion.report.cli import run_report_command  # noqa: PLC0415

    return run_report_command(args)


#: each subcommand's function (its heavy imports are inside it)
_COMMANDS: dict[str, Callable[[argparse.Namespace], int]] = {
    "sim": _cmd_sim,
    "bench": _cmd_bench,
    "check-config": _cmd_check_config,
    "run": _cmd_run,
    "demo": _cmd_demo,
    "replay": _cmd_replay,
    "report": _cmd_report,
}


def main(argv: Sequence[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    problem = missing_extra(args.command)
    if problem is not None:
        print(f"companion: {problem}", file=sys.stderr)
        return EXIT_BAD_INPUT
    try:
        return _COMMANDS[args.command](args)  # argparse rejects unknown commands
    except ConfigError as exc:
        print(f"companion: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT


if __name__ == "__main__":
    sys.exit(main())
