"""Training of the NLOS-Patch network on a data set written by ``DatasetWriter``.

A run directory holds ``run.json`` (the training options and model config), ``metrics.csv``
(one row per logged training interval and per validation), ``last.safetensors`` and
``best.safetensors`` (lowest validation position RMSE), periodic
``checkpoints/step-NNNNNNN.safetensors`` (each with a ``.json`` copy of its config),
``trainer.pt`` (model, optimiser, schedule, RNG state and position in the epoch, for
``resume``; tensors only, loaded with ``weights_only=True``) and, when TensorBoard is
installed, ``tensorboard/``.

Determinism: the epoch's step order comes from ``seed + epoch``; token dropout draws from
torch's generator, whose state is checkpointed, so an interrupted run resumed from a
checkpoint continues exactly as the uninterrupted run would (on the same device).

Distributed: launched under ``torchrun`` (``WORLD_SIZE > 1``) it initialises the process group
itself (NCCL on GPUs, Gloo on CPUs), shards each epoch's steps across ranks, wraps the model in
``DistributedDataParallel`` and lets rank 0 alone write; no code or flag changes.
"""

from __future__ import annotations

import csv
import json
import logging
import math
import os
import re
import time
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np
import pydantic
import torch
import torch.distributed as dist

from perception.config import Options
from perception.errors import PerceptionError
from perception.files import atomic_write_text
from perception.nlos.checkpoint import save_checkpoint
from perception.nlos.data import (
    NlosStepDataset,
    TrainBatch,
    code_version,
    collate,
    input_statistics,
    normalisation_from,
    read_manifest,
    split_episodes,
)
from perception.nlos.loss import nlos_loss
from perception.nlos.model import NlosPatchNet, count_parameters
from perception.nlos.normalise import Normalisation
from perception.nlos.options import NlosOptions, preset

log = logging.getLogger(__name__)


class TrainError(PerceptionError):
    """A training run cannot start or resume (names the run directory and the reason)."""


class TrainOptions(Options):
    """Settings of one training run (the model's own settings are in ``NlosOptions``)."""

    data: Path
    out: Path
    preset: str = "small"
    epochs: int = pydantic.Field(20, ge=1)
    batch_size: int = pydantic.Field(32, ge=1, description="steps per optimisation step")
    lr: float = pydantic.Field(3e-4, gt=0)
    weight_decay: float = pydantic.Field(0.05, ge=0)
    warmup_steps: int = pydantic.Field(100, ge=0)
    grad_clip: float = pydantic.Field(1.0, gt=0)
    seed: int = pydantic.Field(0, ge=0, le=2**63 - 1)
    val_fraction: float = pydantic.Field(0.1, ge=0, lt=1)
    device: str = pydantic.Field("auto", description="auto, cpu, cuda or cuda:N")
    workers: int = pydantic.Field(0, ge=0)
    checkpoint_every: int = pydantic.Field(500, ge=1, description="optimisation steps")
    log_every: int = pydantic.Field(20, ge=1)
    resume: bool = False
    verify: bool = True
    amp: bool = pydantic.Field(False, description="bf16 autocast (GPUs, AMX CPUs)")
    #: Stop (with a checkpoint) after this many optimisation steps in this invocation.
    stop_after: int | None = pydantic.Field(None, ge=1)
    progress: bool = True
    #: Overrides of the preset's NlosOptions (nested mapping, e.g. {"loss": {"kind": "nll"}}).
    model: dict[str, Any] = pydantic.Field(default_factory=dict)

    @pydantic.field_validator("device")
    @classmethod
    def _known_device(cls, v: str) -> str:
        # Checked here: torch's own error for an unknown device is a bare RuntimeError.
        if not re.fullmatch(r"auto|cpu|cuda(:\d+)?", v):
            raise ValueError(f"device must be one of auto, cpu, cuda or cuda:N, got {v!r}")
        return v


@dataclass
class Dist:
    """Where this process sits in a (possibly single-process) distributed run."""

    rank: int = 0
    world: int = 1
    local_rank: int = 0

    @property
    def main(self) -> bool:
        """Whether this process writes files."""
        return self.rank == 0


def setup_distributed(device: str) -> Dist:
    """Join the process group if launched under torchrun (``WORLD_SIZE > 1``)."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return Dist()
    d = Dist(int(os.environ["RANK"]), world, int(os.environ.get("LOCAL_RANK", "0")))
    if not dist.is_initialized():
        cuda = device.startswith("cuda") or (device == "auto" and torch.cuda.is_available())
        backend = "nccl" if cuda else "gloo"
        dist.init_process_group(backend=backend)
    return d


def pick_device(requested: str, d: Dist) -> torch.device:
    """``auto`` -> this rank's GPU if there is one, else the CPU."""
    if requested == "auto":
        requested = "cuda" if torch.cuda.is_available() else "cpu"
    if requested.startswith("cuda"):
        if not torch.cuda.is_available():
            raise TrainError("--device cuda: no CUDA device is available")
        if requested == "cuda":
            requested = f"cuda:{d.local_rank}"
        torch.cuda.set_device(torch.device(requested))
    return torch.device(requested)


def epoch_batches(n_items: int, batch_size: int, seed: int, epoch: int, d: Dist,
                  pad: bool = True) -> list[list[int]]:
    """This rank's batches of item indices for ``epoch``.

    ``pad``: repeat a few items so every rank gets the same number of batches (DDP training
    needs it); without, every item appears exactly once over all ranks (validation).
    """
    order = np.random.default_rng([seed, epoch]).permutation(n_items)
    if pad and len(order) % d.world:
        order = np.concatenate([order, order[: d.world - len(order) % d.world]])
    mine = order[d.rank:: d.world]
    per_rank = max(1, batch_size // d.world)
    return [mine[i: i + per_rank].tolist() for i in range(0, len(mine), per_rank)]


def lr_factor(step: int, total: int, warmup: int) -> float:
    """Linear warm-up then cosine decay to 5 % of the peak."""
    if warmup and step < warmup:
        return (step + 1) / warmup
    frac = min(1.0, (step - warmup) / max(1, total - warmup))
    return 0.05 + 0.95 * 0.5 * (1.0 + math.cos(math.pi * frac))


class MetricsLog:
    """Appends rows to ``metrics.csv`` (and TensorBoard when installed)."""

    FIELDS = ("kind", "epoch", "step", "lr", "loss", "mse_position", "mse_velocity",
              "rmse_position_m", "rmse_velocity_mps", "baseline_mean_position_m",
              "baseline_center_position_m", "baseline_zero_velocity_mps", "planes", "seconds")

    def __init__(self, run: Path, enabled: bool):
        self.path, self.enabled, self.tb = run / "metrics.csv", enabled, None
        if not enabled:
            return
        if not self.path.exists():
            with open(self.path, "w", newline="") as f:
                csv.writer(f).writerow(self.FIELDS)
        try:
            from torch.utils.tensorboard import SummaryWriter

            self.tb = SummaryWriter(str(run / "tensorboard"))
        except ImportError:  # TensorBoard is optional
            self.tb = None

    def write(self, row: dict[str, Any]) -> None:
        """Append one row; missing fields stay empty."""
        if not self.enabled:
            return
        with open(self.path, "a", newline="") as f:
            csv.writer(f).writerow([_fmt(row.get(k, "")) for k in self.FIELDS])
        if self.tb is not None:
            for k, v in row.items():
                if isinstance(v, float) and k not in ("epoch", "step"):
                    self.tb.add_scalar(f"{row['kind']}/{k}", v, row["step"])

    def close(self) -> None:
        """Flush TensorBoard."""
        if self.tb is not None:
            self.tb.close()


def _fmt(v: Any) -> Any:
    return f"{v:.6g}" if isinstance(v, float) else v


@torch.no_grad()
def evaluate(net: torch.nn.Module, loader, norm: Normalisation, device: torch.device,
             d: Dist) -> dict[str, float]:
    """Validation RMSE (m, m/s) of every plane's estimate, and of simple baselines."""
    was = net.training
    net.eval()
    sums = torch.zeros(6, dtype=torch.float64, device=device)
    for batch in loader:
        batch = batch.to(device)
        out = net(batch.packed)
        s_p, s_v = norm.position_scale, norm.velocity_scale
        sums[0] += (((out.position - batch.position) * s_p) ** 2).sum().double()
        sums[1] += (((out.velocity - batch.velocity) * s_v) ** 2).sum().double()
        # The mean predictor: the training set's mean (u, n), whatever the target's origin.
        origin = torch.as_tensor(norm.position_offset, dtype=torch.float32, device=device)
        if norm.relative_to_center:
            truth_m = batch.position * s_p + batch.packed.prior * s_p
        else:
            truth_m = batch.position * s_p + origin
        sums[2] += ((truth_m - origin) ** 2).sum().double()
        sums[3] += (((batch.center - batch.position) * s_p) ** 2).sum().double()
        sums[4] += ((batch.velocity * s_v) ** 2).sum().double()  # predicting standing still
        sums[5] += batch.position.shape[0]
    if d.world > 1:
        dist.all_reduce(sums)
    net.train(was)
    n = max(float(sums[5]), 1.0)
    r = [math.sqrt(float(x) / n) for x in sums[:5]]
    return {"rmse_position_m": r[0], "rmse_velocity_mps": r[1],
            "baseline_mean_position_m": r[2], "baseline_center_position_m": r[3],
            "baseline_zero_velocity_mps": r[4], "planes": int(sums[5])}


def _collate_train(samples, norm, max_tokens) -> TrainBatch:
    return collate(samples, norm, max_tokens)


def default_hidden_center(ds: NlosStepDataset) -> list[float] | None:
    """The training episodes' hidden-space centre (world x, y) if they all share one, else
    None: the estimator's fallback when its caller gives none (see ``NlosEstimator``)."""
    centers = {tuple(np.round(c, 6)) for c in ds.room_center.values()}
    return [float(v) for v in centers.pop()] if len(centers) == 1 else None


def _model_config(opts: NlosOptions, norm: Normalisation, topts: TrainOptions,
                  manifest: dict[str, Any], extra: dict[str, Any],
                  hidden_center: list[float] | None = None) -> dict[str, Any]:
    return {
        "options": opts.model_dump(mode="json"),
        "normalisation": norm.to_dict(),
        "prior": {"default_hidden_center": hidden_center},
        "train": {"data": str(topts.data), "data_seed": manifest.get("seed"),
                  "data_scenario": manifest.get("scenario"),
                  "data_code_version": manifest.get("code_version"),
                  "seed": topts.seed, "code_version": code_version(), **extra},
    }


def train(topts: TrainOptions) -> dict[str, Any]:
    """Train (or resume) a run; returns the last validation metrics."""
    d = setup_distributed(topts.device)
    if d.world <= 1:
        return _train(topts, d)
    # No teardown after a failure: a rank still inside a collective would never meet it
    # (torchrun stops the others). After success, all ranks meet first: a rank that left
    # the group while rank 0 still wrote its files died at exit in gloo's threads (SIGABRT,
    # "terminate called without an active exception"; 1 in 2 runs on a loaded host).
    metrics = _train(topts, d)
    if dist.is_initialized():
        dist.barrier()
        dist.destroy_process_group()
    return metrics


def _train(topts: TrainOptions, d: Dist) -> dict[str, Any]:
    device = pick_device(topts.device, d)
    run = topts.out
    opts = preset(topts.preset, **topts.model)
    state_path = run / "trainer.pt"
    # Every rank checks (same file system, same verdict), so none waits for a failed one.
    if topts.resume and not state_path.is_file():
        raise TrainError(f"{run}: nothing to resume (no trainer.pt)")
    if run.exists() and not run.is_dir():
        raise TrainError(f"--out {run}: exists and is not a directory")
    if not topts.resume and run.exists() and any(run.iterdir()):
        raise TrainError(f"{run}: already holds a run; pass --resume or choose another --out")
    if d.world > 1:
        dist.barrier()

    torch.manual_seed(topts.seed)
    manifest = read_manifest(topts.data)
    indices = [int(e["index"]) for e in manifest["episodes"]]
    train_eps, val_eps = split_episodes(indices, topts.val_fraction, topts.seed)
    verify = topts.verify and d.main  # one rank hashes the files
    train_ds = NlosStepDataset(topts.data, opts.net, episodes=train_eps,
                               planes_per_step=opts.planes_per_step, verify=verify,
                               plane_order=opts.plane_order)
    val_ds = NlosStepDataset(topts.data, opts.net, episodes=val_eps,
                             planes_per_step=opts.planes_per_step, verify=verify,
                             plane_order=opts.plane_order) \
        if val_eps else None
    if len(train_ds) == 0:
        raise TrainError(f"{topts.data}: no training step has a plane of at least "
                         f"{opts.net.patch}x{opts.net.patch} px")
    # Created only once the data set has been read, so a data error leaves no empty run
    # directory behind; after the barrier above, so no rank finds it before its own check.
    if d.main:
        run.mkdir(parents=True, exist_ok=True)

    net = NlosPatchNet(opts.net)
    norm = normalisation_from(train_ds, opts.net.target == "center_offset")
    stats = input_statistics(train_ds, seed=topts.seed)
    with torch.no_grad():
        for stream, key in ((net.mppt, "raw"), (net.dppt, "diff")):
            stream.in_mean.copy_(torch.from_numpy(stats[f"{key}_mean"]))
            stream.in_std.copy_(torch.from_numpy(stats[f"{key}_std"]))
    if opts.loss.alpha == 0:
        # No velocity loss: the velocity means get no gradient, so start (and stay) at zero,
        # the standing-still predictor, rather than at a random untrained output.
        with torch.no_grad():
            net.dppt.head[2].weight[:2].zero_()
            net.dppt.head[2].bias[:2].zero_()
    net.to(device)
    decay = [p for n, p in net.named_parameters() if p.ndim >= 2 and "pos_" not in n]
    no_decay = [p for n, p in net.named_parameters() if not (p.ndim >= 2 and "pos_" not in n)]
    optim = torch.optim.AdamW([{"params": decay, "weight_decay": topts.weight_decay},
                               {"params": no_decay, "weight_decay": 0.0}], lr=topts.lr)
    steps_per_epoch = len(epoch_batches(len(train_ds), topts.batch_size, 0, 0, d))
    total = steps_per_epoch * topts.epochs
    sched = torch.optim.lr_scheduler.LambdaLR(
        optim, partial(lr_factor, total=total, warmup=min(topts.warmup_steps, total // 5)))

    step, epoch, skip, best, rng_state, cuda_rng = 0, 0, 0, math.inf, None, None
    if topts.resume:
        state = torch.load(state_path, map_location="cpu", weights_only=True)
        saved = json.loads((run / "run.json").read_text())
        if saved["options"] != opts.model_dump(mode="json"):
            raise TrainError(f"{run}: was trained with other model options (preset "
                             f"{saved['options'].get('preset')!r}); cannot resume with these")
        net.load_state_dict(state["model"])
        optim.load_state_dict(state["optimizer"])
        sched.load_state_dict(state["scheduler"])
        step, epoch, skip = int(state["step"]), int(state["epoch"]), int(state["batch_in_epoch"])
        best = float(state["best"])
        rng_state = state["rng"]
        cuda_rng = state.get("cuda_rng")
        norm = Normalisation.from_dict(saved["normalisation"], str(run / "run.json"))
    elif d.main:
        atomic_write_text(run / "run.json", json.dumps({
            "train": topts.model_dump(mode="json"), "options": opts.model_dump(mode="json"),
            "normalisation": norm.to_dict(), "input_statistics": {
                k: v.tolist() for k, v in stats.items()},
            "episodes": {"train": train_eps, "val": val_eps},
            "parameters": count_parameters(net)}, indent=2) + "\n")

    model = net
    if d.world > 1:
        model = torch.nn.parallel.DistributedDataParallel(
            net, device_ids=[device.index] if device.type == "cuda" else None)
    metrics = MetricsLog(run, d.main)
    val_loader = None
    if val_ds is not None and len(val_ds):
        val_batches = [b for b in epoch_batches(len(val_ds), topts.batch_size, 0, 0, d,
                                                pad=False) if b]
        val_loader = torch.utils.data.DataLoader(
            val_ds, batch_sampler=val_batches, num_workers=topts.workers,
            collate_fn=partial(_collate_train, norm=norm,
                               max_tokens=opts.max_tokens_per_sequence))

    def config(extra):
        return _model_config(opts, norm, topts, manifest, {"epoch": epoch, "step": step, **extra},
                             default_hidden_center(train_ds))

    def checkpoint(batch_in_epoch: int, names: list[str], extra: dict[str, Any]) -> None:
        if not d.main:
            return
        for name in names:
            save_checkpoint(run / name, net, config(extra))
        state = {"model": net.state_dict(), "optimizer": optim.state_dict(),
                 "scheduler": sched.state_dict(), "step": step, "epoch": epoch,
                 "batch_in_epoch": batch_in_epoch, "best": best, "rng": torch.get_rng_state()}
        if device.type == "cuda":  # token dropout draws on the GPU's generator there
            state["cuda_rng"] = torch.cuda.get_rng_state(device)
        tmp = state_path.with_suffix(".tmp")
        torch.save(state, tmp)
        os.replace(tmp, state_path)

    amp = torch.autocast(device.type, dtype=torch.bfloat16, enabled=topts.amp)
    last_val: dict[str, Any] = {}
    done_here = 0
    t0 = time.perf_counter()
    progress = None
    if d.main and topts.progress:
        from tqdm import tqdm

        progress = tqdm(total=total, initial=step, unit="step", desc="train", dynamic_ncols=True)
    acc: dict[str, float] = {"loss": 0.0, "mse_position": 0.0, "mse_velocity": 0.0, "n": 0}
    try:
        while epoch < topts.epochs:
            batches = epoch_batches(len(train_ds), topts.batch_size, topts.seed, epoch, d)
            loader = torch.utils.data.DataLoader(
                train_ds, batch_sampler=batches[skip:], num_workers=topts.workers,
                collate_fn=partial(_collate_train, norm=norm,
                                   max_tokens=opts.max_tokens_per_sequence))
            it = iter(loader)
            if rng_state is not None:  # after the loader drew its seed, as the first run did
                torch.set_rng_state(rng_state)
                if cuda_rng is not None and device.type == "cuda":
                    torch.cuda.set_rng_state(cuda_rng, device)
                rng_state = None
            model.train()
            for k, batch in enumerate(it, start=skip):
                batch = batch.to(device)
                with amp:
                    out = model(batch.packed)
                loss, parts = nlos_loss(out, batch.position, batch.velocity, batch.num_steps,
                                        opts.loss)
                if not torch.isfinite(loss):
                    raise TrainError(f"{run}: loss became {loss.item()} at step {step}; "
                                     "lower --lr")
                optim.zero_grad(set_to_none=True)
                loss.backward()
                torch.nn.utils.clip_grad_norm_(net.parameters(), topts.grad_clip)
                optim.step()
                sched.step()
                step += 1
                done_here += 1
                acc["loss"] += float(loss.detach())
                acc["mse_position"] += parts["mse_position"]
                acc["mse_velocity"] += parts["mse_velocity"]
                acc["n"] += 1
                if progress is not None:
                    progress.update(1)
                    progress.set_postfix(loss=f"{float(loss):.4f}", epoch=epoch)
                if step % topts.log_every == 0:
                    n = acc.pop("n")
                    metrics.write({"kind": "train", "epoch": epoch, "step": step,
                                   "lr": sched.get_last_lr()[0],
                                   **{key: v / n for key, v in acc.items()},
                                   "seconds": time.perf_counter() - t0})
                    acc = {"loss": 0.0, "mse_position": 0.0, "mse_velocity": 0.0, "n": 0}
                stop = topts.stop_after is not None and done_here >= topts.stop_after
                if step % topts.checkpoint_every == 0 or stop:
                    names = [f"checkpoints/step-{step:07d}.safetensors", "last.safetensors"]
                    checkpoint(k + 1, names, {})
                if stop:
                    return {"stopped_at_step": step, **last_val}
            skip = 0
            epoch += 1
            if val_loader is not None:
                # The bare module: no DDP collectives, so ranks may hold unequal shards.
                last_val = evaluate(net, val_loader, norm, device, d)
                metrics.write({"kind": "val", "epoch": epoch - 1, "step": step,
                               **last_val, "seconds": time.perf_counter() - t0})
                if progress is not None:
                    progress.write(f"epoch {epoch}: val position RMSE "
                                   f"{last_val['rmse_position_m']:.3f} m (room centre "
                                   f"{last_val['baseline_center_position_m']:.3f} m, mean "
                                   f"{last_val['baseline_mean_position_m']:.3f} m), velocity "
                                   f"{last_val['rmse_velocity_mps']:.3f} m/s")
            improved = bool(last_val) and last_val["rmse_position_m"] < best
            if improved:
                best = last_val["rmse_position_m"]
            names = ["last.safetensors"] + (["best.safetensors"] if improved or not last_val
                                            else [])
            checkpoint(0, names, {"metrics": last_val})
    finally:
        if progress is not None:
            progress.close()
        metrics.close()
        train_ds.close()
        if val_ds is not None:
            val_ds.close()
    return {"step": step, "epochs": epoch, **last_val}
