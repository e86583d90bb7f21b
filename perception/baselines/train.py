"""Training of a learned full-frame baseline on a data set with frames.

A run directory holds ``run.json`` (options, split, input statistics), ``metrics.csv`` (one row
per epoch: training loss, validation RMSE of position in metres and of the room-centre
answer), ``best.safetensors`` (lowest validation RMSE; the last epoch's if there is no
validation split) and ``last.safetensors``. Training windows are ``seq_len`` consecutive steps
(1 for the per-frame models: single frames; PAC-Net's recurrence needs sequences), taken with
50 % overlap; validation runs each held-out episode whole, as the evaluation does.
Deterministic for a seed on one thread count.
"""

from __future__ import annotations

import csv
import json
import math
import time
from pathlib import Path
from typing import Any

import numpy as np
import pydantic
import torch

from perception.baselines.checkpoint import save_baseline
from perception.baselines.factory import build_baseline, count_parameters
from perception.baselines.frames import (
    FrameEpisode,
    dataset_episodes,
    frame_statistics,
    read_frame_episode,
)
from perception.baselines.infer import predict_normalised
from perception.baselines.options import BaselineNetOptions, BaselineTrainOptions
from perception.errors import ConfigError, PerceptionError
from perception.files import atomic_write_text
from perception.nlos.data import code_version, read_manifest, split_episodes


class BaselineTrainError(PerceptionError):
    """A baseline cannot be trained as asked (names the run or data set and why)."""


def windows(episodes: list[FrameEpisode], length: int) -> list[tuple[int, int]]:
    """(episode position, first step) of every training window, 50 % overlap."""
    stride = max(1, length // 2)
    out = []
    for k, e in enumerate(episodes):
        n = len(e.t)
        if n < length:
            continue
        out += [(k, s) for s in range(0, n - length + 1, stride)]
    return out


def episode_rmse(net, episodes: list[FrameEpisode]) -> tuple[float, float]:
    """Pooled position RMSE (m) over the episodes' steps, and that of the room centre."""
    se = sc = n = 0.0
    for e in episodes:
        pred = e.decode(predict_normalised(net, e.frames))
        se += float(((pred - e.position) ** 2).sum())
        sc += float(((e.room_center - e.position) ** 2).sum())
        n += len(e.t)
    return math.sqrt(se / max(n, 1)), math.sqrt(sc / max(n, 1))


def train_baseline(topts: BaselineTrainOptions) -> dict[str, Any]:
    """Train one learned baseline; returns the final figures (also in ``run.json``)."""
    if topts.threads:
        torch.set_num_threads(topts.threads)
    run = Path(topts.out)
    if run.exists() and any(run.iterdir()):
        raise BaselineTrainError(f"{run}: already holds a run; choose another --out")
    try:
        opts = BaselineNetOptions.model_validate({"name": topts.name, **topts.model})
    except pydantic.ValidationError as err:  # names the field
        raise ConfigError(f"baseline model options: {err}") from None
    torch.manual_seed(topts.seed)
    manifest = read_manifest(topts.data)
    entries = sorted(dataset_episodes(topts.data, verify=topts.verify),
                     key=lambda e: int(e["index"]))
    if topts.max_episodes:
        entries = entries[: topts.max_episodes]
    train_ids, val_ids = split_episodes([int(e["index"]) for e in entries], topts.val_fraction,
                                        topts.seed)
    by_id = {int(e["index"]): e for e in entries}
    root = Path(topts.data)

    def load(ids):
        return [read_frame_episode(root / by_id[i]["file"], i, opts.input_size) for i in ids]

    train_eps, val_eps = load(train_ids), load(val_ids)
    length = topts.window()
    wins = windows(train_eps, length)
    if not wins:
        raise BaselineTrainError(f"{topts.data}: no episode has {length} steps for a window")
    channels = train_eps[0].frames.shape[-1]
    if channels != opts.channels:
        opts = opts.model_copy(update={"channels": int(channels)})
    net = build_baseline(opts)
    if topts.zero_init_output:
        net.zero_output()
    stats = frame_statistics(train_eps)
    with torch.no_grad():
        net.in_mean.copy_(torch.from_numpy(stats["mean"]))
        net.in_std.copy_(torch.from_numpy(stats["std"]))
        net.diff_std.copy_(torch.from_numpy(stats["diff_std"]))
    frames = [torch.from_numpy(e.frames).permute(0, 3, 1, 2).contiguous() for e in train_eps]
    targets = [torch.from_numpy(e.normalised_position()) for e in train_eps]
    optim = torch.optim.AdamW(net.parameters(), lr=topts.lr, weight_decay=topts.weight_decay)
    per_epoch = math.ceil(len(wins) / topts.batch_size)
    sched = torch.optim.lr_scheduler.OneCycleLR(optim, max_lr=topts.lr,
                                                total_steps=per_epoch * topts.epochs,
                                                pct_start=0.15)
    run.mkdir(parents=True, exist_ok=True)
    info = {"train": topts.model_dump(mode="json"), "model": opts.model_dump(mode="json"),
            "episodes": {"train": train_ids, "val": val_ids}, "windows": len(wins),
            "window": length, "parameters": count_parameters(net),
            "input_statistics": {k: v.tolist() for k, v in stats.items()},
            "data_seed": manifest.get("seed"), "data_scenario": manifest.get("scenario"),
            "code_version": code_version()}
    atomic_write_text(run / "run.json", json.dumps(info, indent=2) + "\n")
    log_path = run / "metrics.csv"
    with open(log_path, "w", newline="") as f:
        csv.writer(f).writerow(["epoch", "loss", "val_rmse_x_m", "val_centre_rmse_x_m",
                                "seconds"])
    bar = None
    if topts.progress:
        from tqdm import tqdm

        bar = tqdm(total=per_epoch * topts.epochs, unit="batch", desc=f"train {opts.name}",
                   dynamic_ncols=True)
    best, t0, last = math.inf, time.perf_counter(), {}
    mse = torch.nn.functional.mse_loss
    try:
        for epoch in range(topts.epochs):
            net.train()
            order = np.random.default_rng([topts.seed, epoch]).permutation(len(wins))
            total = 0.0
            for b in range(per_epoch):
                pick = [wins[i] for i in order[b * topts.batch_size:(b + 1) * topts.batch_size]]
                x = torch.stack([frames[k][s:s + length] for k, s in pick])
                y = torch.stack([targets[k][s:s + length] for k, s in pick])
                pred = net(x)
                loss = mse(pred, y)
                if net.recurrent and length > 1 and topts.alpha_v > 0:
                    # PAC-Net's velocity loss: consecutive position differences
                    loss = loss + topts.alpha_v * mse(pred.diff(dim=1), y.diff(dim=1))
                if not torch.isfinite(loss):
                    raise BaselineTrainError(f"{run}: loss became {float(loss)} in epoch "
                                             f"{epoch}; lower --lr")
                optim.zero_grad(set_to_none=True)
                loss.backward()
                torch.nn.utils.clip_grad_norm_(net.parameters(), 5.0)
                optim.step()
                sched.step()
                total += float(loss.detach()) * len(pick)
                if bar is not None:
                    bar.update(1)
                    bar.set_postfix(loss=f"{float(loss.detach()):.4f}", epoch=epoch)
            val, centre = episode_rmse(net, val_eps) if val_eps else (math.nan, math.nan)
            last = {"epoch": epoch, "loss": total / len(wins), "val_rmse_x_m": val,
                    "val_centre_rmse_x_m": centre, "seconds": time.perf_counter() - t0}
            with open(log_path, "a", newline="") as f:
                csv.writer(f).writerow([f"{v:.6g}" if isinstance(v, float) else v
                                        for v in last.values()])
            cfg = {"train": info["train"], "episodes": info["episodes"],
                   "data_seed": info["data_seed"], "code_version": info["code_version"],
                   "metrics": last}
            improved = not val_eps or val < best
            if improved:
                best = val if val_eps else best
                save_baseline(run / "best.safetensors", net, cfg)
            save_baseline(run / "last.safetensors", net, cfg)
            if bar is not None:
                bar.write(f"epoch {epoch}: loss {last['loss']:.4f}, val RMSE_x {val:.3f} m "
                          f"(room centre {centre:.3f} m)")
    finally:
        if bar is not None:
            bar.close()
    summary = {**last, "best_val_rmse_x_m": best if val_eps else None,
               "parameters": info["parameters"], "run": str(run)}
    info["result"] = summary
    atomic_write_text(run / "run.json", json.dumps(info, indent=2) + "\n")
    return summary
