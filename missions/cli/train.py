"""``pathfinder train``: train the NLOS-Patch network on a generated data set."""

from __future__ import annotations

import argparse


def register(sub: argparse._SubParsersAction) -> None:
    """Add the ``train`` command."""
    p = sub.add_parser(
        "train", help="train the NLOS-Patch network on a data set",
        description="Train the NLOS-Patch network (MPP-T + DPP-T) on a data set written by "
        "'pathfinder dataset generate'. Writes checkpoints (safetensors + JSON config), "
        "metrics.csv and run.json to --out; under torchrun (WORLD_SIZE > 1) it trains with "
        "DistributedDataParallel without further flags.")
    p.add_argument("--data", required=True, help="data set directory (holds manifest.json)")
    p.add_argument("--out", required=True, help="run directory to create (or resume)")
    p.add_argument("--preset", default="small", help="model preset: small, paper or tiny")
    p.add_argument("--config", help="TOML/YAML file with training options (flags override it)")
    p.add_argument("--epochs", type=int, help="passes over the training split (default 20)")
    p.add_argument("--batch-size", type=int, help="steps per optimisation step (default 32)")
    p.add_argument("--lr", type=float, help="peak learning rate (default 3e-4)")
    p.add_argument("--seed", type=int, help="seed of the split, order and init (default 0)")
    p.add_argument("--val-fraction", type=float, help="episodes held out (default 0.1)")
    p.add_argument("--resume", action="store_true", help="continue the run in --out")
    p.add_argument("--device", help="auto (default), cpu, cuda or cuda:N")
    p.add_argument("--workers", type=int, help="DataLoader worker processes (default 0)")
    p.add_argument("--threads", type=int, help="torch CPU threads (default: torch's choice)")
    p.add_argument("--checkpoint-every", type=int, help="steps between checkpoints (500)")
    p.add_argument("--loss", choices=("mse", "nll"), help="paper MSE (default) or Gaussian NLL")
    p.add_argument("--amp", action="store_true", help="bf16 autocast (GPU or AMX CPU)")
    p.add_argument("--no-verify", action="store_true", help="skip the data set checksums")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Build the options from file and flags, then train."""
    import json
    import os
    from pathlib import Path

    import torch

    from perception.config import read_mapping, validate
    from perception.nlos.train import TrainError, TrainOptions, train

    if args.threads is not None and args.threads < 1:
        raise TrainError(f"--threads must be at least 1, got {args.threads}")
    data = dict(read_mapping(args.config)) if args.config else {}
    flags = {"data": args.data, "out": args.out, "preset": args.preset, "epochs": args.epochs,
             "batch_size": args.batch_size, "lr": args.lr, "seed": args.seed,
             "val_fraction": args.val_fraction, "device": args.device,
             "workers": args.workers, "checkpoint_every": args.checkpoint_every}
    data.update({k: v for k, v in flags.items() if v is not None})
    if args.resume:
        data["resume"] = True
    if args.amp:
        data["amp"] = True
    if args.no_verify:
        data["verify"] = False
    if args.no_progress:
        data["progress"] = False
    if args.loss:
        data.setdefault("model", {}).setdefault("loss", {})["kind"] = args.loss
    opts = validate(data, TrainOptions, args.config or "command line")
    if args.threads:
        torch.set_num_threads(args.threads)
    result = train(opts)
    if int(os.environ.get("RANK", "0")) == 0:
        print(json.dumps({"run": str(Path(opts.out)), **result}))
    return 0
