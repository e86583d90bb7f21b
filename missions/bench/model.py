"""Shipped NLOS model vs the room-centre predictor on held-out simulated episodes.

The held-out episodes come from ``pathfinder dataset generate`` with a seed the model never
saw (``--seed``, default 1000003; refused when it equals the checkpoint's training-data seed),
generated into ``--cache`` (resumable: a second run reuses them) or a temporary directory,
with the training data set's generator options when its manifest is reachable (else the
defaults and the flags). Or ``--data`` names an existing data set to score as it is.

Per plane fed to the network (the first ``planes_per_step`` usable ones in the checkpoint's
``plane_order``, as in training), in the plane's frame (u along the wall, n out of it; floor positions):

- ``rmse_x_m``: RMS of the 2-D position error ``|X_m - X|`` of the network (m);
- ``centre_rmse_x_m``: the same for predicting the hidden room's centre;
- ``mean_rmse_x_m``: the same for predicting the training set's mean plane-frame position
  (the network's zero output);
- ``rmse_v_m_s`` / ``zero_rmse_v_m_s``: velocity error of the network / of predicting zero;
- ``*_norm``: the same divided by the room size (the paper's normalisation);
- ``world_rmse_x_m`` / ``world_centre_rmse_x_m``: per step, the mean of the planes' estimates
  lifted to the world floor, against the room's centre (a naive fusion; perception/fusion
  does better).
``beats_centre`` is ``rmse_x_m < centre_rmse_x_m``.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path
from typing import Any

#: Seed of the default held-out episodes (never a training seed of the shipped model).
HELD_OUT_SEED = 1_000_003


def default_checkpoint() -> Path:
    """The shipped small model."""
    from perception.nlos.checkpoints import DEFAULT_CHECKPOINT

    return DEFAULT_CHECKPOINT


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``pathfinder bench model``."""
    parser.add_argument("--checkpoint", help="model (default: the shipped small checkpoint)")
    parser.add_argument("--episodes", type=int, default=8, help="held-out episodes (8)")
    parser.add_argument("--steps", type=int, help="steps per held-out episode (default: as "
                        "the training data, else 20)")
    parser.add_argument("--seed", type=int, default=HELD_OUT_SEED,
                        help=f"held-out data seed (default {HELD_OUT_SEED})")
    parser.add_argument("--data", help="score this existing (held-out) data set as it is")
    parser.add_argument("--cache", help="generate the held-out episodes here (resumable: a "
                        "second run reuses them) instead of a temporary directory")
    parser.add_argument("--scenario", help="scenario of generated episodes (default: as the "
                        "training data)")
    parser.add_argument("--episodes-per-scene", type=int,
                        help="held-out episodes sharing a room (default: as the training data)")
    parser.add_argument("--workers", type=int, default=1, help="generator workers")
    parser.add_argument("--batch", type=int, default=16, help="steps per network call")


def _training_generator_config(config: dict[str, Any]) -> dict[str, Any] | None:
    """The generator options of the checkpoint's training data, if its manifest is here."""
    data = (config.get("train") or {}).get("data")
    if not data:
        return None
    path = Path(data) / "manifest.json"
    if not path.is_file():
        return None
    try:
        return json.loads(path.read_text()).get("config")
    except (OSError, json.JSONDecodeError):
        return None


def held_out_options(args: argparse.Namespace, config: dict[str, Any]) -> Any:
    """Generator options of the held-out episodes."""
    from missions.dataset import GenerateOptions

    fields = set(GenerateOptions.model_fields)
    base = {k: v for k, v in (_training_generator_config(config) or {}).items() if k in fields}
    base.setdefault("steps", 20)
    over = {"seed": args.seed, "steps": args.steps, "scenario": args.scenario,
            "episodes_per_scene": args.episodes_per_scene}
    base.update({k: v for k, v in over.items() if v is not None})
    return GenerateOptions.model_validate(base)


def score(estimator: Any, root: Path, batch: int = 16) -> dict[str, Any]:
    """Figures of ``estimator`` on every step of the data set at ``root``."""
    import h5py
    import numpy as np

    from perception.nlos.data import NlosStepDataset, plane_targets, read_manifest

    manifest = read_manifest(root)
    ds = NlosStepDataset(root, estimator.opts.net, planes_per_step=estimator.opts.planes_per_step,
                         plane_order=estimator.opts.plane_order)
    truth: dict[int, tuple[np.ndarray, np.ndarray]] = {}
    for e in ds.entries:
        with h5py.File(root / e["file"], "r") as f:
            truth[int(e["index"])] = (f["steps/person_position"][:],
                                      f["steps/person_velocity"][:])
    off = np.asarray(estimator.norm.position_offset, float)
    acc = {k: 0.0 for k in ("x", "c", "m", "v", "z", "xn", "cn", "w", "wc")}
    n = n_steps = 0
    seconds = 0.0
    items = list(range(len(ds)))
    for start in range(0, len(items), batch):
        chunk = items[start:start + batch]
        steps = [[p for p in ds.read_planes(i) if estimator.usable(p)] for i in chunk]
        keep = [(i, s) for i, s in zip(chunk, steps, strict=True) if s]
        if not keep:
            continue
        # Each step's hidden space (its episode's room centre): the prior a center_offset
        # model reads, as the scene gives it at run time.
        centers = np.array([ds.room_center[ds.items[i][0]] for i, _ in keep], float)
        t0 = time.perf_counter()
        out = estimator.estimate_steps([s for _, s in keep], hidden_center=centers)
        seconds += time.perf_counter() - t0
        for (i, planes), ests in zip(keep, out, strict=True):
            episode, step, _ = ds.items[i]
            X, V = truth[episode][0][step], truth[episode][1][step]
            T = np.array([p.world_from_plane for p in planes])
            tp, tv = plane_targets(T, X, V)
            c = ds.room_center[episode]
            tc, _ = plane_targets(T, [c[0], c[1], 0.0], np.zeros(3))
            room = ds.room_size[episode]
            px = np.array([e.position for e in ests])
            pv = np.array([e.velocity for e in ests])
            ex = np.sum((px - tp) ** 2, axis=1)
            ec = np.sum((tc - tp) ** 2, axis=1)
            acc["x"] += ex.sum()
            acc["c"] += ec.sum()
            acc["m"] += np.sum((off - tp) ** 2)
            acc["v"] += np.sum((pv - tv) ** 2)
            acc["z"] += np.sum(tv ** 2)
            acc["xn"] += (ex / room ** 2).sum()
            acc["cn"] += (ec / room ** 2).sum()
            n += len(ests)
            # naive fusion: the mean of the planes' floor estimates in the world
            world = [e.world_from_plane[:3, :3] @ np.array([pos[0], 0.0, pos[1]])
                     + e.world_from_plane[:3, 3] for e, pos in zip(ests, px, strict=True)]
            w = np.mean(np.array(world)[:, :2], axis=0)
            acc["w"] += float(np.sum((w - X[:2]) ** 2))
            acc["wc"] += float(np.sum((np.asarray(c) - X[:2]) ** 2))
            n_steps += 1
    ds.close()
    if n == 0:
        from missions.errors import MissionsError

        raise MissionsError(f"{root}: no step has a plane the network can read")

    def r(k: str, d: int) -> float:
        return float(np.sqrt(acc[k] / d))

    return {
        "rmse_x_m": r("x", n), "centre_rmse_x_m": r("c", n), "mean_rmse_x_m": r("m", n),
        "rmse_v_m_s": r("v", n), "zero_rmse_v_m_s": r("z", n),
        "rmse_x_norm": r("xn", n), "centre_rmse_x_norm": r("cn", n),
        "world_rmse_x_m": r("w", n_steps), "world_centre_rmse_x_m": r("wc", n_steps),
        "beats_centre": bool(acc["x"] < acc["c"]),
        "episodes": len(ds.entries), "steps": n_steps, "planes": n,
        "data_seed": manifest.get("seed"), "scenario": manifest.get("scenario"),
        "network_s": seconds,
    }


def run(args: argparse.Namespace) -> dict[str, Any]:
    """Generate (or read) held-out episodes and score the model on them."""
    from missions.dataset import generate
    from missions.errors import MissionsError
    from perception.nlos.infer import NlosEstimator

    if args.episodes < 1 or args.batch < 1:
        raise MissionsError("--episodes and --batch must be at least 1")
    ckpt = Path(args.checkpoint) if args.checkpoint else default_checkpoint()
    estimator = NlosEstimator(ckpt)
    config = estimator.config
    train_seed = (config.get("train") or {}).get("data_seed")
    tmp = None
    generated = None
    try:
        if args.data:
            root = Path(args.data)  # an existing data set, scored as it is
        else:
            opts = held_out_options(args, config)
            if train_seed is not None and int(train_seed) == opts.seed:
                raise MissionsError(f"--seed {opts.seed} is the seed of the model's training "
                                    "data: held-out episodes need another")
            if args.cache:
                root = Path(args.cache)
            else:
                tmp = tempfile.TemporaryDirectory(prefix="pf-bench-model-")
                root = Path(tmp.name)
            generated = generate(opts, args.episodes, root, workers=args.workers,
                                 progress=False)
        from perception.nlos.data import DatasetError, read_manifest

        try:
            seed = read_manifest(root).get("seed")
        except DatasetError as err:
            raise MissionsError(str(err)) from None
        if train_seed is not None and seed == train_seed:
            raise MissionsError(f"{root}: has the seed of the model's training data ({seed}); "
                                "it is not held out")
        out = score(estimator, root, args.batch)
    finally:
        if tmp is not None:
            tmp.cleanup()
    out.update({"checkpoint": str(ckpt), "train_data_seed": train_seed,
                "generate_seconds": generated["seconds"] if generated else None})
    return out
