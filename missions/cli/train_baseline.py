"""``pathfinder train-baseline``: train a full-frame baseline, or render a data set with frames.

``pathfinder train-baseline NAME --data DIR --out RUN`` trains NAME (``tancik2018``,
``he2022``, ``pacnet2023``) on a data set whose episodes carry full frames; ``best.safetensors``
in RUN is what ``pathfinder eval --baseline NAME=RUN/best.safetensors`` (or the shipped
``perception/baselines/weights/NAME.safetensors``) evaluates.
``pathfinder train-baseline frames --like DIR --out DIR2 [--episodes N]`` renders a data set's
episodes again with their full frames (same planes and truth; ``--seed`` for a held-out set).
``background_centroid`` is not learned: there is nothing to train.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

LEARNED = ("tancik2018", "he2022", "pacnet2023")


def register(sub: argparse._SubParsersAction) -> None:
    """Add ``train-baseline``."""
    p = sub.add_parser("train-baseline", help="train a baseline (Tancik 2018, He 2022, PAC-Net) "
                                              "or render a data set with full frames",
                       description="Train a learned full-frame baseline on a data set with "
                                   "frames, or render such a data set.")
    names = p.add_subparsers(dest="baseline", metavar="NAME", required=True)
    for name in LEARNED:
        t = names.add_parser(name, help=f"train {name}")
        t.add_argument("--data", required=True, help="data set with full frames")
        t.add_argument("--out", required=True, help="run directory to create")
        t.add_argument("--epochs", type=int, help="passes over the training windows (15)")
        t.add_argument("--batch-size", type=int, help="windows per step (16)")
        t.add_argument("--seq-len", type=int, help="steps per window (1; PAC-Net 12)")
        t.add_argument("--lr", type=float, help="peak learning rate (1e-3)")
        t.add_argument("--weight-decay", type=float, help="AdamW weight decay (1e-4)")
        t.add_argument("--dropout", type=float, help="dropout before the output layers (0.2)")
        t.add_argument("--seed", type=int, help="seed of the split, order and init (0)")
        t.add_argument("--val-fraction", type=float, help="episodes held out (0.15)")
        t.add_argument("--max-episodes", type=int, help="use only the first N episodes")
        t.add_argument("--input-size", type=int, help="square network input side (64)")
        t.add_argument("--width", type=int, help="base convolution channels (16)")
        t.add_argument("--hidden", type=int, help="fully connected / recurrent width (128)")
        t.add_argument("--threads", type=int, help="torch CPU threads")
        t.add_argument("--no-verify", action="store_true", help="skip the data set checksums")
        t.add_argument("--no-progress", action="store_true", help="no progress bar")
        t.add_argument("--json", action="store_true", help="print the final figures as JSON")
        t.set_defaults(func=run_train)
    c = names.add_parser("background_centroid", help="not learned (nothing to train)")
    c.set_defaults(func=run_centroid)
    f = names.add_parser("frames", help="render a data set's episodes with their full frames")
    f.add_argument("--like", required=True, help="data set whose generator options to use")
    f.add_argument("--out", required=True, help="directory to write (or resume)")
    f.add_argument("--episodes", type=int, help="episodes 0..N-1 (default: as many as --like)")
    f.add_argument("--seed", type=int, help="another data set seed (a held-out set)")
    f.add_argument("--max-planes", type=int, help="patches stored per step")
    f.add_argument("--episodes-per-scene", type=int, help="episodes sharing one room")
    f.add_argument("--frame-size", type=int, default=64, help="square frame side stored (64)")
    f.add_argument("--workers", type=int, default=1, help="worker processes (1)")
    f.add_argument("--no-progress", action="store_true", help="no progress bar")
    f.set_defaults(func=run_frames)


def run_centroid(args: argparse.Namespace) -> int:
    """``train-baseline background_centroid``: a user error (nothing to learn)."""
    from missions.errors import MissionsError

    raise MissionsError("background_centroid is not learned: there is nothing to train "
                        "(pathfinder eval runs it directly)")


def run_train(args: argparse.Namespace) -> int:
    """``train-baseline NAME``."""
    import pydantic

    from missions.errors import MissionsError
    from perception.baselines.options import BaselineNetOptions, BaselineTrainOptions
    from perception.baselines.train import train_baseline
    from perception.config import field_errors

    for flag in ("epochs", "batch_size", "seq_len", "max_episodes", "input_size", "width",
                 "hidden", "threads"):
        v = getattr(args, flag)
        if v is not None and v < 1:
            raise MissionsError(f"--{flag.replace('_', '-')} must be at least 1, got {v}")
    if not Path(args.data).is_dir():
        raise MissionsError(f"--data {args.data}: no such data set directory")
    if args.seed is not None and args.seed < 0:
        raise MissionsError(f"--seed must be >= 0, got {args.seed}")
    model = {k: getattr(args, k) for k in ("width", "hidden", "dropout")
             if getattr(args, k) is not None}
    if args.input_size is not None:
        model["input_size"] = (args.input_size, args.input_size)
    kw = {k: getattr(args, k) for k in ("epochs", "batch_size", "seq_len", "lr", "seed",
                                         "val_fraction", "max_episodes", "threads",
                                         "weight_decay")
          if getattr(args, k) is not None}
    try:
        # The model options too, here where the error can name the flag (--dropout).
        BaselineNetOptions.model_validate({"name": args.baseline, **model})
        topts = BaselineTrainOptions(name=args.baseline, data=Path(args.data),
                                     out=Path(args.out), verify=not args.no_verify,
                                     progress=not args.no_progress and not args.json,
                                     model=model, **kw)
    except pydantic.ValidationError as err:  # one line naming each option
        raise MissionsError(f"train-baseline {args.baseline}: " + field_errors(
            err, lambda loc: "--" + str(loc[0]).replace("_", "-"))) from None
    result = train_baseline(topts)
    if args.json:
        print(json.dumps(result, indent=1))
    else:
        print(f"{args.baseline}: best validation RMSE_x "
              f"{result.get('best_val_rmse_x_m')} m after {result.get('epoch', 0) + 1} epochs; "
              f"weights in {Path(args.out) / 'best.safetensors'}")
    return 0


def run_frames(args: argparse.Namespace) -> int:
    """``train-baseline frames``."""
    from missions.evaluate.framegen import FrameDataError, generate_with_frames, options_like
    from perception.nlos.data import read_manifest

    if args.frame_size < 8:
        raise FrameDataError(f"--frame-size must be at least 8, got {args.frame_size}")
    if args.workers < 1:
        raise FrameDataError(f"--workers must be at least 1, got {args.workers}")
    if args.episodes is not None and args.episodes < 1:
        raise FrameDataError(f"--episodes must be at least 1, got {args.episodes}")
    like = Path(args.like)
    if not like.is_dir():
        raise FrameDataError(f"--like {like}: no such data set directory")
    opts = options_like(like, seed=args.seed, max_planes=args.max_planes,
                        episodes_per_scene=args.episodes_per_scene)
    episodes = args.episodes
    if episodes is None:  # as many as --like (0 is refused above, not taken for "all")
        episodes = len(read_manifest(like)["episodes"])
        if episodes == 0:
            raise FrameDataError(f"--like {like}: the data set has no episodes to render "
                                 "again; give --episodes N")
    result = generate_with_frames(opts, episodes, args.out, (args.frame_size, args.frame_size),
                                  args.workers, not args.no_progress)
    print(json.dumps(result, indent=1))
    return 0
