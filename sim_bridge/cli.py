"""The ``sim-bridge`` command: the MAVLink SITL on UDP. Parse, load, serve; nothing else.

Exit codes: 0 clean stop (Ctrl-C, SIGTERM, or ``--duration`` reached); 2 bad input.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import signal
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from companion.config import load_toml_model, validate_model
from companion.errors import ConfigError
from companion.io.keys import read_signing_key
from companion.link.endpoints import Endpoint, EndpointError

__all__ = ["main"]


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="sim-bridge",
        description="Quadrotor SITL that speaks MAVLink 2 over UDP like PX4 or ArduPilot.",
    )
    ap.add_argument("--config", type=Path, help="TOML file (ServerConfig); flags override it")
    ap.add_argument("--scenario", default="paper", help="scenario file or name (default paper)")
    ap.add_argument("--personality", choices=("px4", "ardupilot"))
    ap.add_argument(
        "--endpoint",
        action="append",
        metavar="URL",
        help="udpout:HOST:PORT or udpin:HOST:PORT, repeatable; the first is the offboard "
        "(lockstep) link. Default: udpout:127.0.0.1:14540 and udpout:127.0.0.1:14550",
    )
    pacing = ap.add_mutually_exclusive_group()
    pacing.add_argument("--speed", type=float, metavar="FACTOR", help="N times real time")
    pacing.add_argument(
        "--lockstep", action="store_true", help="advance only as fast as the companion answers"
    )
    ap.add_argument(
        "--lockstep-depth",
        type=int,
        metavar="N",
        help="with --lockstep: positions the companion may have in flight (1, the default: "
        "each frame waits for the answer to the last position; 2: the next frame is computed "
        "while the companion plans, with its previous answer)",
    )
    ap.add_argument("--duration", type=float, metavar="S", help="stop after S simulated s")
    ap.add_argument("--mqtt", metavar="URL", help="publish the obstacles on this MQTT broker")
    ap.add_argument("--signing-key", type=Path, metavar="FILE", help="32-byte key, hex or raw")
    ap.add_argument("--stats", action="store_true", help="print counters as JSON on exit")
    return ap


def _config(args: argparse.Namespace) -> Any:
    """The ServerConfig: the ``--config`` file (or the defaults), the flags over it."""
    from sim_bridge.server import ServerConfig  # noqa: PLC0415

    base = load_toml_model(ServerConfig, args.config) if args.config else ServerConfig()
    data = base.model_dump()
    _override_links(args, data)
    _override_pacing(args, data)
    _override_session(args, data)
    return validate_model(ServerConfig, data, "command line")


def _override_links(args: argparse.Namespace, data: dict[str, Any]) -> None:
    """``--endpoint`` (each checked here, so the error names the flag) and ``--mqtt``."""
    if args.endpoint:
        for e in args.endpoint:
            try:
                Endpoint.parse(e)
            except EndpointError as exc:
                raise ConfigError("--endpoint", [str(exc)]) from None
        data["endpoints"] = args.endpoint
    if args.mqtt:
        # the broadcaster already schedules the payloads in simulated time (10 Hz by
        # default); the publisher's wall-clock cap must not thin them out when sim-bridge
        # runs faster than real time
        data["mqtt"] = {"rate_hz": 1000.0, **(data.get("mqtt") or {}), "url": args.mqtt}


def _override_pacing(args: argparse.Namespace, data: dict[str, Any]) -> None:
    """``--speed`` (which turns lockstep off), ``--lockstep``, its depth, ``--duration``."""
    if args.speed is not None:
        data["speed"] = args.speed
        data["lockstep"] = False
    if args.lockstep:
        data["lockstep"] = True
    if args.lockstep_depth is not None:
        data["lockstep_depth"] = args.lockstep_depth
    if args.duration is not None:
        data["duration_s"] = args.duration


def _override_session(args: argparse.Namespace, data: dict[str, Any]) -> None:
    """``--personality`` and ``--signing-key`` (the key file read here)."""
    if args.personality:
        data["session"]["personality"] = args.personality
    if args.signing_key:
        data["session"]["signing_key_hex"] = read_signing_key(args.signing_key).hex()


async def _run(args: argparse.Namespace) -> int:
    from sim_bridge.scenario import load_scenario  # noqa: PLC0415
    from sim_bridge.server import serve  # noqa: PLC0415

    scenario = load_scenario(args.scenario)
    cfg = _config(args)
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        with contextlib.suppress(NotImplementedError, RuntimeError):
            loop.add_signal_handler(sig, stop.set)

    def ready(addrs: list[tuple[str, int]]) -> None:
        shown = ", ".join(
            f"{e} (local {h}:{p})" for e, (h, p) in zip(cfg.endpoints, addrs, strict=True)
        )
        pacing = "lockstep" if cfg.lockstep else f"{cfg.speed:g}x real time"
        print(
            f"sim-bridge: {cfg.session.personality} SITL, scenario {scenario.name}, {pacing}; "
            f"links: {shown}",
            file=sys.stderr,
            flush=True,
        )

    stats = await serve(scenario, cfg, stop=stop, on_ready=ready)
    if args.stats:
        print(
            json.dumps(
                {
                    "frames": stats.frames,
                    "sim_s": round(stats.sim_s, 3),
                    "wall_s": round(stats.wall_s, 3),
                    "lockstep_wait_s": round(stats.lockstep_wait_s, 3),
                    "lockstep_frames": stats.lockstep_frames,
                    "lockstep_timeouts": stats.lockstep_timeouts,
                    "links": stats.session,
                    "mqtt": stats.mqtt,
                }
            )
        )
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    try:
        return asyncio.run(_run(args))
    except ConfigError as exc:
        print(f"sim-bridge: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
