"""``pathfinder bench NAME --json``: the project's benchmarks, each printing one JSON object.

Each benchmark lives in ``missions/bench/<name>.py`` and exposes
``add_arguments(parser)`` and ``run(args) -> dict``.
"""

from __future__ import annotations

import argparse
import importlib
import json
import sys

#: Benchmark modules under ``missions.bench``.
BENCHES: tuple[str, ...] = ("nlos", "planes", "sim", "transport", "vio", "fly", "planner", "model",
                            "signal")


def register(sub: argparse._SubParsersAction) -> None:
    """Add ``bench`` and one sub-command per benchmark."""
    parser = sub.add_parser("bench", help="run a benchmark and print its figures")
    benches = parser.add_subparsers(dest="bench", metavar="NAME", required=True)
    for name in BENCHES:
        module = importlib.import_module(f"missions.bench.{name}")
        p = benches.add_parser(name, help=(module.__doc__ or "").strip().splitlines()[0])
        p.add_argument("--json", action="store_true", help="print one JSON object only")
        module.add_arguments(p)
        p.set_defaults(func=lambda args, m=module: _run(m, args))


def _run(module, args: argparse.Namespace) -> int:
    result = module.run(args)
    if args.json:
        json.dump(result, sys.stdout)
        sys.stdout.write("\n")
    else:
        for key, value in result.items():
            print(f"{key:>28}: {value}")
    return 0
