"""``pathfinder eval``: the paper's evaluation on held-out simulated trials.

``pathfinder eval --data DIR [--checkpoint CKPT] [--json] [--out DIR]`` runs ours (all planes),
its ablations (one plane, without velocity, without optimisation, the paper's fusion), the
planes study (1..10 planes), the camera-motion subsets, the baselines (Tancik 2018, He 2022,
PAC-Net 2023, background-subtraction centroid) and the Cramer-Rao bound, and prints a Markdown
table laid out like the paper's Table 1 (``--json``: the result document instead, see
missions/evaluate/schema.py). ``--out DIR`` also writes ``results.json``, ``tables.md`` and the
PNG plots there.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def register(sub: argparse._SubParsersAction) -> None:
    """Add ``eval``."""
    p = sub.add_parser("eval", help="evaluate ours, ablations and baselines on held-out trials",
                       description="Evaluate the tracker like the paper (Table 1, planes and "
                                   "camera-motion studies, baselines, Cramer-Rao bound) on a "
                                   "held-out data set.")
    p.add_argument("--data", required=True, help="held-out data set directory (manifest.json)")
    p.add_argument("--checkpoint", help="NLOS-Patch checkpoint (default: the shipped model)")
    p.add_argument("--checkpoint-no-velocity", metavar="CKPT",
                   help="a network trained without the velocity loss, for 'w/o velocity' "
                        "(default: the main network fused without its velocity stream)")
    p.add_argument("--baseline", action="append", default=[], metavar="NAME=CKPT",
                   help="weights of a learned baseline (tancik2018, he2022, pacnet2023); "
                        "repeatable")
    p.add_argument("--baseline-dir", help="folder of <name>.safetensors baseline weights "
                                          "(default: the shipped ones)")
    p.add_argument("--json", action="store_true", help="print the result document as JSON")
    p.add_argument("--out", help="folder for results.json, tables.md and the PNG plots")
    p.add_argument("--max-episodes", type=int, help="evaluate only the first N trials")
    p.add_argument("--max-planes", type=int, default=10, help="planes study up to K (10)")
    p.add_argument("--crb-frames", type=int, default=6,
                   help="frames per trial for the Cramer-Rao bound (0: skip; default 6)")
    p.add_argument("--crb-resolution", default="64x64",
                   help="grid WxH the bound is evaluated on, or 'full' (default 64x64)")
    p.add_argument("--threads", type=int, help="torch CPU threads")
    p.add_argument("--no-verify", action="store_true", help="skip the data set's checksums")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def parse_resolution(text: str) -> tuple[int, int] | None:
    """``WxH`` -> (W, H); ``full`` -> None."""
    from missions.evaluate.runner import EvalError

    if text.lower() == "full":
        return None
    try:
        w, h = (int(x) for x in text.lower().split("x"))
    except ValueError:
        raise EvalError(f"--crb-resolution: expected WxH or 'full', got {text!r}") from None
    if not (4 <= w <= 4096 and 4 <= h <= 4096):
        raise EvalError(f"--crb-resolution: sides must be in 4..4096, got {text!r}")
    return w, h


def options_from(args: argparse.Namespace):
    """``EvalOptions`` from the command line (errors name the flag). Weights the user named
    must exist; only the default ``--baseline-dir`` may lack some (those rows say so)."""
    from missions.evaluate.runner import EvalError, EvalOptions
    from missions.outputs import check_out_dir
    from perception.baselines.options import LEARNED

    baselines = {}
    for item in args.baseline:
        name, sep, path = item.partition("=")
        if not sep or not name or not path:
            raise EvalError(f"--baseline: expected NAME=CKPT, got {item!r}")
        if name in LEARNED and not Path(path).is_file():  # (an unknown name: the runner's)
            raise EvalError(f"--baseline {item}: no such weights file")
        baselines[name] = Path(path)
    if args.baseline_dir and not Path(args.baseline_dir).is_dir():
        raise EvalError(f"--baseline-dir {args.baseline_dir}: no such directory")
    if args.out:  # before the evaluation (minutes), not after it
        check_out_dir(args.out)
    for flag in ("max_episodes", "max_planes", "threads"):
        v = getattr(args, flag)
        if v is not None and v < 1:
            raise EvalError(f"--{flag.replace('_', '-')} must be at least 1, got {v}")
    if args.crb_frames < 0:
        raise EvalError(f"--crb-frames must be >= 0, got {args.crb_frames}")
    data = Path(args.data)
    if not data.is_dir():
        raise EvalError(f"--data {data}: no such data set directory")
    kw = {"data": data, "checkpoint": args.checkpoint,
          "checkpoint_no_velocity": args.checkpoint_no_velocity, "baselines": baselines,
          "max_episodes": args.max_episodes, "max_planes": args.max_planes,
          "crb_frames": args.crb_frames, "crb_resolution": parse_resolution(args.crb_resolution),
          "verify": not args.no_verify, "progress": not args.no_progress and not args.json,
          "threads": args.threads}
    if args.baseline_dir:
        kw["baseline_dir"] = Path(args.baseline_dir)
    return EvalOptions(**kw)


def run(args: argparse.Namespace) -> int:
    """``pathfinder eval``."""
    from missions.evaluate import plots, table
    from missions.evaluate.runner import EvalError, evaluate
    from perception.files import atomic_write_text

    doc, trajectories = evaluate(options_from(args))
    text = json.dumps(doc, indent=1, allow_nan=False)
    md = table.markdown(doc)
    if args.out:
        out = Path(args.out)
        try:
            out.mkdir(parents=True, exist_ok=True)
        except OSError as err:  # made meanwhile, or unwritable (checked before: rare)
            raise EvalError(f"--out {out}: cannot create the directory: {err}") from None
        atomic_write_text(out / "results.json", text + "\n")
        atomic_write_text(out / "tables.md", md + "\n")
        plots.write_all(doc, trajectories, out)
    print(text if args.json else md)
    return 0
