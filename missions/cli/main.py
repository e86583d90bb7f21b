"""Entry point of the ``pathfinder`` command: builds the parser and reports user errors.

Each command lives in ``missions/cli/<name>.py`` and exposes ``register(subparsers)``, which
adds its parser and sets ``func``: a callable taking the parsed arguments and returning the
exit code. Command modules import their heavy dependencies inside ``func`` so ``--help``
stays fast.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys
from collections.abc import Sequence

from flight.errors import FlightError
from missions.errors import MissionsError
from perception.errors import PerceptionError
from sim.errors import SimError

#: Command modules under ``missions.cli``, in the order ``--help`` lists them.
COMMANDS: tuple[str, ...] = ("bench", "mission", "train", "sitl", "sim", "demo", "fly", "dataset",
                            "eval", "train_baseline", "replay")

#: Errors caused by the user's input: printed as one line, exit code 2, no traceback.
USER_ERRORS = (PerceptionError, SimError, FlightError, MissionsError)


def build_parser() -> argparse.ArgumentParser:
    """Build the full ``pathfinder`` argument parser."""
    parser = argparse.ArgumentParser(
        prog="pathfinder",
        description="Simulation-in-the-loop drone flight stack for passive NLOS tracking.",
    )
    parser.add_argument("-v", "--verbose", action="count", default=0, help="more logging")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name in COMMANDS:
        importlib.import_module(f"missions.cli.{name}").register(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Run the ``pathfinder`` command and return its exit code."""
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=logging.WARNING - 10 * min(args.verbose, 2),
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
    )
    try:
        return int(args.func(args) or 0)
    except USER_ERRORS as err:
        print(f"pathfinder: error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("pathfinder: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
