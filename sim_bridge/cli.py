"""The ``sim-bridge`` command (the MAVLink SITL endpoint comes with its own issue)."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

__all__ = ["main"]


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="sim-bridge",
        description="MAVLink SITL for the FPID-APFM companion (not yet on the wire).",
    )
    ap.parse_args(argv)
    print(
        "sim-bridge: the MAVLink endpoint is not implemented yet; "
        "fly scenarios in-process with `companion sim`",
        file=sys.stderr,
    )
    return 2


if __name__ == "__main__":
    sys.exit(main())
