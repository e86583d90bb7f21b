"""``pathfinder dataset generate|info``: NLOS training data sets from the simulator."""

from __future__ import annotations

import argparse


def register(sub: argparse._SubParsersAction) -> None:
    """Add the ``dataset`` command and its sub-commands."""
    p = sub.add_parser(
        "dataset", help="generate or inspect NLOS training data sets",
        description="Render simulated episodes (random rooms, people, walking paths, camera "
        "trajectories, lights and sensor noise), cut and rectify the relay walls with the "
        "plane front-end, and write the network's per-step inputs and ground truth (HDF5 "
        "episodes + manifest.json). Seeded per (seed, episode), resumable, parallel on Ray.")
    actions = p.add_subparsers(dest="action", metavar="ACTION", required=True)

    g = actions.add_parser(
        "generate", help="render episodes into a data set directory (or resume one)",
        description="Generate episodes 0..N-1 into --out; episodes already there (checksums "
        "correct) are kept, so re-running the same command resumes an interrupted run.")
    g.add_argument("--episodes", type=int, required=True, help="number of episodes N")
    g.add_argument("--out", required=True, help="data set directory")
    g.add_argument("--config", help="TOML/YAML file with generator options (flags override)")
    g.add_argument("--seed", type=int, help="data set seed S (default 0)")
    g.add_argument("--scenario", help="scenario file or shipped name (default: default)")
    g.add_argument("--workers", type=int, default=1,
                   help="parallel workers: a local Ray cluster on 127.0.0.1 (process pool "
                   "without Ray); default 1 = in this process")
    g.add_argument("--ray", metavar="ADDRESS",
                   help="connect to an existing Ray cluster (e.g. 127.0.0.1:6379)")
    g.add_argument("--backend", choices=("auto", "ray", "pool", "serial"), default="auto",
                   help="executor of --workers: auto (Ray if installed, else a process pool), "
                   "ray, pool or serial")
    g.add_argument("--planes", choices=("oracle", "extracted"),
                   help="plane front-end: simulator ground truth (default) or depth RANSAC")
    g.add_argument("--steps", type=int, help="estimation steps per episode (default 40)")
    g.add_argument("--step-s", type=float, help="seconds between steps (default 0.5: 2 Hz)")
    g.add_argument("--width", type=int, help="colour image width (default 256)")
    g.add_argument("--height", type=int, help="colour image height (default 256)")
    g.add_argument("--episodes-per-scene", type=int,
                   help="episodes sharing one room (default 1; >1 saves the transport set-up)")
    g.add_argument("--max-planes", type=int, help="patches stored per step (default 3)")
    g.add_argument("--resolution-m", type=float, help="rectified wall pixel (m, default 0.04)")
    g.add_argument("--pose-noise", choices=("none", "vio_like"),
                   help="rectify with the true pose (default) or with VIO-like drift")
    g.add_argument("--no-progress", action="store_true", help="no progress bar")
    g.set_defaults(func=run_generate)

    i = actions.add_parser("info", help="print a data set's statistics as JSON")
    i.add_argument("root", help="data set directory")
    i.add_argument("--no-verify", action="store_true",
                   help="skip the episodes' checksums (reads every file: slow on large sets)")
    i.set_defaults(func=run_info)


def run_generate(args: argparse.Namespace) -> int:
    """Build the options from file and flags, then generate."""
    import json

    from missions.dataset import GenerateOptions, generate
    from perception.config import read_mapping, validate

    data = dict(read_mapping(args.config)) if args.config else {}
    flags = {"seed": args.seed, "scenario": args.scenario, "planes": args.planes,
             "steps": args.steps, "step_s": args.step_s, "width": args.width,
             "height": args.height, "episodes_per_scene": args.episodes_per_scene,
             "max_planes": args.max_planes, "resolution_m": args.resolution_m,
             "pose_noise": args.pose_noise}
    data.update({k: v for k, v in flags.items() if v is not None})
    opts = validate(data, GenerateOptions, args.config or "command line")
    summary = generate(opts, args.episodes, args.out, workers=args.workers,
                       ray_address=args.ray, backend=args.backend,
                       progress=not args.no_progress)
    print(json.dumps(summary))
    return 0


def run_info(args: argparse.Namespace) -> int:
    """Print the data set's statistics."""
    import json

    from missions.dataset import summarise

    print(json.dumps(summarise(args.root, verify=not args.no_verify), indent=1))
    return 0
