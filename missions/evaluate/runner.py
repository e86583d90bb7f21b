"""Run the whole evaluation on a held-out data set: one result document (missions.evaluate.schema)
plus the trajectories the plots need.

Held-out check: the document records the training data's seed and scenario from the
checkpoint's provenance; evaluating on a data set generated with the training seed and scenario
(the same episodes) is flagged ``held_out: false`` and warned about, since its figures would be
training figures.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pydantic

from missions.errors import MissionsError
from missions.evaluate import crb as crb_mod
from missions.evaluate import methods, schema
from missions.evaluate.episodes import MOTION_SUBSETS, eval_entries, iter_episodes
from missions.evaluate.metrics import TrialErrors, mean_std, method_summary, trial_errors
from perception.config import Options
from perception.nlos.checkpoints import DEFAULT_CHECKPOINT as _NLOS_DEFAULT

log = logging.getLogger(__name__)

ROOT = Path(__file__).resolve().parents[2]
#: The shipped NLOS-Patch model (the NLOS package's small checkpoint).
DEFAULT_CHECKPOINT = _NLOS_DEFAULT
#: Where the shipped baseline weights live (``<name>.safetensors``).
DEFAULT_BASELINE_DIR = ROOT / "perception" / "baselines" / "weights"


class EvalError(MissionsError):
    """The evaluation cannot run as asked."""


class EvalOptions(Options):
    """What ``pathfinder eval`` evaluates and how."""

    data: Path
    checkpoint: Path | None = None
    checkpoint_no_velocity: Path | None = None
    #: Baseline weights by name; unnamed ones come from ``baseline_dir/<name>.safetensors``.
    baselines: dict[str, Path] = pydantic.Field(default_factory=dict)
    baseline_dir: Path = DEFAULT_BASELINE_DIR
    max_episodes: int | None = pydantic.Field(None, ge=1)
    #: The planes study packs 1 .. max_planes planes.
    max_planes: int = pydantic.Field(10, ge=1, le=64)
    #: Frames per trial for the Cramer-Rao bound (0: skip it).
    crb_frames: int = pydantic.Field(6, ge=0, le=10_000)
    #: Grid (width, height) the bound is evaluated on (None: the camera's full resolution).
    crb_resolution: tuple[int, int] | None = (64, 64)
    verify: bool = True
    progress: bool = True
    threads: int | None = pydantic.Field(None, ge=1)


@dataclass
class Trajectories:
    """What the plots draw: per trial the truth and every method's estimate."""

    t: dict[int, np.ndarray] = field(default_factory=dict)
    truth: dict[int, np.ndarray] = field(default_factory=dict)
    velocity: dict[int, np.ndarray] = field(default_factory=dict)
    room: dict[int, tuple[np.ndarray, float]] = field(default_factory=dict)
    estimates: dict[str, dict[int, np.ndarray]] = field(default_factory=dict)
    errors: dict[str, list[TrialErrors]] = field(default_factory=dict)


def _load_baselines(opts: EvalOptions) -> tuple[dict[str, Any], dict[str, str]]:
    from perception.baselines.checkpoint import load_baseline
    from perception.baselines.options import LEARNED

    nets, status = {}, {}
    for name in LEARNED:
        path = Path(opts.baselines.get(name) or opts.baseline_dir / f"{name}.safetensors")
        if not path.is_file():
            status[name] = (f"not run: no trained weights at {path} (train them with "
                            f"`pathfinder train-baseline {name} --data DIR --out RUN`)")
            continue
        nets[name], _ = load_baseline(path)
        status[name] = "ok"
    unknown = set(opts.baselines) - set(LEARNED)
    if unknown:
        raise EvalError(f"unknown baseline(s) {sorted(unknown)} (learned: {', '.join(LEARNED)})")
    return nets, status


def _checkpoint_info(estimator: Any, path: Path, manifest: dict[str, Any]) -> dict[str, Any]:
    train = (estimator.config or {}).get("train", {})
    same = (train.get("data_seed") is not None and train.get("data_seed") == manifest.get("seed")
            and train.get("data_scenario") == manifest.get("scenario"))
    return {"path": str(path), "train_data_seed": train.get("data_seed"),
            "train_data_scenario": train.get("data_scenario"), "held_out": not same}


def evaluate(opts: EvalOptions) -> tuple[dict[str, Any], Trajectories]:
    """Evaluate every method on the held-out data set: (result document, trajectories)."""
    import torch

    from perception.nlos.infer import NlosEstimator

    if opts.threads:
        torch.set_num_threads(opts.threads)
    t_start = time.perf_counter()
    manifest, entries = eval_entries(opts.data, opts.max_episodes, opts.verify)
    ckpt = Path(opts.checkpoint or DEFAULT_CHECKPOINT)
    estimator = NlosEstimator(ckpt)
    nv = NlosEstimator(opts.checkpoint_no_velocity) if opts.checkpoint_no_velocity else None
    nets, status = _load_baselines(opts)
    ckinfo = _checkpoint_info(estimator, ckpt, manifest)
    if not ckinfo["held_out"]:
        log.warning("%s was generated with the training data's seed and scenario: these are "
                    "training episodes, not held-out ones", opts.data)
    ckinfo["plane_order"] = methods.reading_order(estimator)
    ckinfo["no_velocity"] = ("a network trained without the velocity loss: "
                             f"{opts.checkpoint_no_velocity}" if nv is not None else
                             "the same network, fused without the velocity stream")

    variants = list(methods.VARIANTS)
    planes = [methods.planes_variant(k) for k in range(1, opts.max_planes + 1)]
    tr = Trajectories()
    errs: dict[str, list[TrialErrors]] = tr.errors
    planes_used: dict[int, list[float]] = {k: [] for k in range(1, opts.max_planes + 1)}
    motion_of: dict[int, str] = {}
    frames_missing = []
    bar = None
    if opts.progress:
        from tqdm import tqdm

        bar = tqdm(total=len(entries), unit="trial", desc="eval", dynamic_ncols=True)

    def record(name: str, ep, pos, vel, velocity: bool = True) -> None:
        errs.setdefault(name, []).append(
            trial_errors(ep.index, pos, ep.position, vel if velocity else None, ep.velocity))
        tr.estimates.setdefault(name, {})[ep.index] = np.asarray(pos)[:, :2]

    offsets: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
    try:
        for ep in iter_episodes(opts.data, entries):
            tr.t[ep.index], tr.truth[ep.index] = ep.t, ep.position
            tr.velocity[ep.index] = ep.velocity
            tr.room[ep.index] = (ep.room_center, ep.room_size)
            motion_of[ep.index] = ep.motion
            main = methods.plane_estimates(estimator, ep)
            other = methods.plane_estimates(nv, ep) if nv is not None else main
            for v in variants + planes:
                est = other if v.network == "no_velocity" else main
                pos, vel = methods.fuse(v, ep.t, est, ep.room_center)
                record(v.name, ep, pos, vel)
            for k, used in planes_used.items():
                used.append(float(np.mean([min(len(s), k) for s in main])))
            record("room_centre", ep, *methods.room_centre(ep))
            offsets[ep.index] = (ep.position - ep.room_center, ep.velocity, ep.room_center)
            record("background_centroid", ep, *methods.background_centroid(ep))
            for name, net in nets.items():
                if not ep.has_frames:
                    frames_missing.append(ep.index)
                    continue
                record(name, ep, *methods.learned_baseline(net, ep))
            if bar is not None:
                bar.update(1)
    finally:
        if bar is not None:
            bar.close()
    for i, (pos, vel) in methods.room_prior(offsets).items():
        off, v_true, centre = offsets[i]
        errs.setdefault("room_prior", []).append(
            trial_errors(i, pos, off + centre, vel, v_true))
        tr.estimates.setdefault("room_prior", {})[i] = pos
    if frames_missing:
        for name in nets:
            errs.pop(name, None)
            status[name] = (f"not run: {len(set(frames_missing))} trials have no full frames "
                            "(/steps/frame); evaluate on a data set rendered with frames")

    crb_doc, bound_stats = _bounds(opts, manifest, entries, tr)
    doc = _document(opts, manifest, entries, errs, status, ckinfo, planes_used, motion_of,
                    crb_doc, bound_stats, nv is not None)
    doc["seconds"] = time.perf_counter() - t_start
    doc["targets"] = schema.targets(doc)
    return schema.validate(doc), tr


def _bounds(opts: EvalOptions, manifest: dict[str, Any], entries: list[dict[str, Any]],
            tr: Trajectories) -> tuple[dict[str, Any], dict[str, Any]]:
    """The CRB and Bayesian bound of every trial, on position and velocity (skipped when
    crb_frames is 0): (the ``crb`` entry, {"crb_x_mm", "bcrb_x_mm", "crb_v_mm_s",
    "bcrb_v_mm_s": mean and std over trials or None})."""
    from missions.evaluate.rigs import (
        MIN_FRAME_AGREEMENT,
        EpisodeRebuildError,
        RigBuilder,
        camera_error,
        check_truth,
        frame_agreement,
    )

    info: dict[str, Any] = {"frames_per_trial": opts.crb_frames,
                            "resolution": list(opts.crb_resolution or []) or "full",
                            "per_trial_mm": {}, "per_trial_bcrb_mm": {},
                            "per_trial_v_mm_s": {}, "per_trial_bcrb_v_mm_s": {}, "errors": []}
    keys = ("crb_x_mm", "bcrb_x_mm", "crb_v_mm_s", "bcrb_v_mm_s")
    if opts.crb_frames == 0:
        info["errors"].append("skipped (--crb-frames 0)")
        return info, dict.fromkeys(keys)
    import json

    import h5py

    try:
        builder = RigBuilder(manifest.get("config") or {})
    except (EpisodeRebuildError, MissionsError) as err:
        info["errors"].append(str(err))
        return info, dict.fromkeys(keys)
    info["errors"] += builder.notes
    prior = crb_mod.prior_information(list(tr.truth.values()))
    info["prior_std_m"] = np.sqrt(np.diag(np.linalg.inv(prior))).tolist()
    v_prior = crb_mod.prior_information(list(tr.velocity.values()))
    info["velocity_prior_std_m_s"] = np.sqrt(np.diag(np.linalg.inv(v_prior))).tolist()
    crbs, bcrbs, crbs_v, bcrbs_v = [], [], [], []
    replayed: list[int] = []
    root = Path(opts.data)
    for e in entries:
        index = int(e["index"])
        try:
            with h5py.File(root / e["file"], "r") as f:
                meta = json.loads(f.attrs.get("meta", "{}"))
                cams = f["steps/world_from_camera"][:]
                first_frame = f["steps/frame"][0] if "steps/frame" in f else None
            rig = builder.rig(index, meta)
            check_truth(rig, tr.t[index], tr.truth[index], index)  # the person, the room
            steps = crb_mod.pick_steps(len(tr.t[index]), opts.crb_frames)
            poses = None
            if not camera_error(rig, tr.t[index], cams) <= 1e-3:
                poses = [cams[k] for k in steps]  # the trajectory generator changed since
                replayed.append(index)
                if first_frame is not None:
                    corr = frame_agreement(rig, float(tr.t[index][0]), cams[0], first_frame)
                    info.setdefault("replay_frame_agreement", {})[str(index)] = corr
                    if not corr >= MIN_FRAME_AGREEMENT:
                        raise EpisodeRebuildError(
                            f"episode {index}: the frame rendered at its stored camera pose "
                            f"does not reproduce the stored frame (correlation {corr:.3f})")
            t = tr.t[index]
            prev = [None if k == 0 else (float(t[k - 1]), None if poses is None else cams[k - 1])
                    for k in steps]
            b = crb_mod.trial_bound(rig, index, [float(t[k]) for k in steps],
                                    tuple(opts.crb_resolution) if opts.crb_resolution else None,
                                    prior, poses, prev, v_prior)
        except EpisodeRebuildError as err:
            info["errors"].append(str(err))
            continue
        info["per_trial_mm"][str(index)] = 1000 * b.crb_m if math.isfinite(b.crb_m) else None
        info["per_trial_bcrb_mm"][str(index)] = 1000 * b.bcrb_m if b.bcrb_m else None
        info["per_trial_v_mm_s"][str(index)] = _finite_mm(b.crb_v_mps)
        info["per_trial_bcrb_v_mm_s"][str(index)] = _finite_mm(b.bcrb_v_mps)
        if b.singular_frames:
            info["errors"].append(f"episode {index}: {b.singular_frames} frames with singular "
                                  "Fisher information (no relay wall in view)")
        crbs.append(b.crb_m)
        bcrbs.append(b.bcrb_m)
        if b.crb_v_mps is not None:
            crbs_v.append(b.crb_v_mps)
        if b.bcrb_v_mps is not None:
            bcrbs_v.append(b.bcrb_v_mps)
    info["camera_replayed"] = replayed
    if replayed:
        info["errors"].append(f"{len(replayed)} trials: the rebuilt camera trajectory differs "
                              "from the stored poses (the generator changed since); their "
                              "bound is evaluated at the stored poses, exposure metered on the "
                              "first stored step")
    return info, dict(zip(keys, (mean_std(crbs, 1000.0), mean_std(bcrbs, 1000.0),
                                 mean_std(crbs_v, 1000.0), mean_std(bcrbs_v, 1000.0)),
                          strict=True))


def _finite_mm(x: float | None) -> float | None:
    return 1000.0 * x if x is not None and math.isfinite(x) else None


def _document(opts, manifest, entries, errs, status, ckinfo, planes_used, motion_of,
              crb_info, bound_stats, nv_given) -> dict[str, Any]:
    velocity = {"ours": "network", "ours_one_plane": "network", "ours_no_optimisation": "network",
                "ours_paper_fusion": "network", "ours_no_tracking": "network",
                "ours_no_velocity": "kalman", "room_centre": "zero", "room_prior": "zero",
                "background_centroid": "finite_difference", "tancik2018": "finite_difference",
                "he2022": "finite_difference", "pacnet2023": "finite_difference"}
    out: dict[str, Any] = {}
    for name in (*schema.REQUIRED_METHODS, "ours_no_tracking", "room_centre", "room_prior"):
        trials = errs.get(name)
        group = ("baseline" if name in schema.BASELINES else
                 "reference" if name in ("room_centre", "room_prior") else "ours")
        entry = {"label": schema.LABELS.get(name, name), "group": group,
                 "velocity": velocity.get(name, "network"), "status": status.get(name, "ok")}
        if trials:
            entry.update(method_summary(trials))
        else:
            entry.update({"rmse_x_mm": None, "rmse_v_mm_s": None, "ate_mm": None, "trials": 0})
        out[name] = entry
    if nv_given:
        out["ours_no_velocity"]["label"] = "w/o velocity (trained without the velocity loss)"
    else:
        out["ours_no_velocity"]["label"] = "w/o velocity (fusion without the velocity stream)"
    planes = {}
    for k, used in planes_used.items():
        s = method_summary(errs[f"planes_{k}"])
        planes[str(k)] = {"rmse_x_mm": s["rmse_x_mm"], "rmse_v_mm_s": s["rmse_v_mm_s"],
                          "mean_planes_used": float(np.mean(used)) if used else 0.0}
    motion: dict[str, Any] = {}
    counts: dict[str, int] = {}
    for m in motion_of.values():
        counts[m] = counts.get(m, 0) + 1
    for subset, label in {"random": "Random (the paper's trajectories)", **MOTION_SUBSETS}.items():
        ids = {i for i, m in motion_of.items() if m == subset}
        trials = [t for t in errs["ours"] if t.episode in ids]
        crb_sub = [crb_info["per_trial_mm"].get(str(i)) for i in ids]
        motion[subset] = {"label": label, "trials": len(trials),
                          "rmse_x_mm": mean_std((t.rmse_x_m for t in trials), 1000.0),
                          "rmse_v_mm_s": mean_std((t.rmse_v_mps for t in trials), 1000.0),
                          "crb_x_mm": mean_std(crb_sub)}
    steps = int(sum(int(e.get("steps", 0)) for e in entries))
    return {"schema": schema.SCHEMA, "methods": out, **bound_stats, "crb": crb_info, "planes": planes, "motion": motion,
            "data": {"root": str(opts.data), "episodes": len(entries), "steps": steps,
                     "seed": manifest.get("seed"), "scenario": manifest.get("scenario"),
                     "code_version": manifest.get("code_version"), "motions": counts,
                     "max_planes_stored": (manifest.get("config") or {}).get("max_planes")},
            "checkpoint": ckinfo}
