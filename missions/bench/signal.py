"""Relay-wall error budget: the person's signal against sensor noise and the pipeline's background.

Renders ``--episodes`` episodes of the data-set generator (``--config``: generator options
as for ``pathfinder dataset generate``; ``--scenario`` and ``--seed`` override theirs; nothing
is written) with a signal probe at every step, and reports on ``--cell-m`` wall cells
(missions/signal_budget.py) the RMS of

- ``signal_rms``: the person's true relative change of the walls' brightness;
- ``sensor_rms``: the error of the measured change against the true empty room at the same
  pose (what an observer who knew the room, the Cramer-Rao bound's, would face);
- ``background_rms``: the error of the change MPP-T reads (against the causal running
  background);
- ``nuisance_rms``: the noise-free empty room's own change against its running background:
  what the camera's motion alone makes of static textured walls;

and ``snr_known_room`` (signal / sensor), ``snr_pipeline`` (signal / background) and
``nuisance_over_sensor``. Per episode too (``per_episode``). The figures explain the gap
between ``pathfinder eval``'s bounds and what any estimator reading the relative change can do.

``--probe`` adds ``probe``: ridge regressions of the person's floor position (world x, y) on
the walls' world-fixed cells (missions/signal_budget.py), cross-validated by episode, from

- the true relative signal (``known_room_rmse_m``: a learned reader who knew the empty room);
- the noise-free view's change against its own causal background (``clean_causal_rmse_m``:
  the pipeline with a perfect camera and exact poses);
- the pipeline's relative change (``pipeline_rmse_m``: what MPP-T reads);

against the training folds' mean position (``mean_rmse_m``). The first against the mean is
what the walls' cells tell a learned linear reader at best; the second against the first is
what comparing a view with the wall's earlier views loses (rather than with the empty room
at the same pose); the third against the second is what sensor noise and pose errors cost. The same for the person's floor velocity
(``*_velocity_rmse_m_s``, against the mean and against standing still, ``zero_velocity``), from
each step's cells and their change since the step before (what DPP-T's difference images
hold). A probe wants ~100 episodes (~10 minutes).
"""

from __future__ import annotations

import argparse
import time
from dataclasses import dataclass
from itertools import pairwise
from typing import Any


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``pathfinder bench signal``."""
    parser.add_argument("--config", help="generator options file (TOML/YAML, "
                                         "missions.dataset.GenerateOptions)")
    parser.add_argument("--scenario", help="scenario name or file (overrides the config's)")
    parser.add_argument("--seed", type=int, default=2000, help="generator seed (2000)")
    parser.add_argument("--episodes", type=int, default=3, help="episodes rendered (3)")
    parser.add_argument("--steps", type=int, help="steps per episode (the config's)")
    parser.add_argument("--cell-m", type=float, default=0.25, help="wall cell side (m, 0.25)")
    parser.add_argument("--probe", action="store_true",
                        help="also fit ridge probes of the person's position on world-fixed "
                             "wall cells (needs >= 5 episodes; ~100 for a stable figure)")


def run(args: argparse.Namespace) -> dict[str, Any]:
    """Render the episodes and return the budget."""
    from missions.dataset import DatasetGenerationError, GenerateOptions, render_episode
    from missions.signal_budget import CellBudget
    from perception.config import load_config

    if args.episodes < 1:
        raise DatasetGenerationError(f"--episodes must be at least 1, got {args.episodes}")
    if args.steps is not None and args.steps < 1:
        raise DatasetGenerationError(f"--steps must be at least 1, got {args.steps}")
    if not args.cell_m > 0:
        raise DatasetGenerationError(f"--cell-m must be positive, got {args.cell_m}")
    if args.probe and args.episodes < 5:
        raise DatasetGenerationError(f"--probe needs at least 5 episodes (5-fold "
                                     f"cross-validation by episode), got {args.episodes}")
    opts = load_config(args.config, GenerateOptions) if args.config else GenerateOptions()
    update: dict[str, Any] = {"seed": args.seed}
    if args.scenario:
        update["scenario"] = args.scenario
    if args.steps is not None:
        update["steps"] = args.steps
    opts = GenerateOptions.model_validate({**opts.model_dump(), **update})
    opts = opts.model_copy(update={"signal_probes": opts.steps})  # a probe at every step
    total = CellBudget(args.cell_m)
    per_episode = []
    samples: list[Sample] = []
    t0 = time.perf_counter()
    for index in range(args.episodes):
        one = CellBudget(args.cell_m, probe=args.probe)
        record = render_episode(opts, index, budget=one)
        for k, v in one.values.items():
            total.values[k] += v
        total.episodes += 1
        s = one.summary()
        per_episode.append({k: s[k] for k in ("cells", "signal_rms", "sensor_rms",
                                               "background_rms", "nuisance_rms")})
        if args.probe and one.rows:
            rows = {round(t, 3): r for t, r in one.rows[0].items()}
            for step in record.steps:
                row = rows.get(round(float(step.t), 3))
                if row is not None and row["signal"]:
                    samples.append(Sample(index, float(step.t), row, step.person_position[:2],
                                          step.person_velocity[:2]))
    out = {**total.summary(), "scenario": opts.scenario, "seed": opts.seed,
           "steps": opts.steps, "per_episode": per_episode}
    if args.probe:
        out["probe"] = _probe(samples)
    out["seconds"] = time.perf_counter() - t0
    return out


@dataclass
class Sample:
    """One probed step: its episode, time, world-cell rows and the person's floor state."""

    episode: int
    t: float
    row: dict[str, Any]
    position: Any
    velocity: Any


def _matrix(rows: list[dict[Any, float]], index: dict[Any, int]) -> Any:
    """Feature rows on the cell index (cells not seen at a step read 0)."""
    import numpy as np

    X = np.zeros((len(rows), len(index)))
    for i, row in enumerate(rows):
        for k, v in row.items():
            X[i, index[k]] = v
    return X


def _previous(samples: list[Sample]) -> list[int | None]:
    """Per sample, the index of its episode's sample one step before (None for none)."""
    import numpy as np

    order = sorted(range(len(samples)), key=lambda i: (samples[i].episode, samples[i].t))
    gaps = [samples[b].t - samples[a].t for a, b in pairwise(order)
            if samples[a].episode == samples[b].episode]
    step = float(np.median(gaps)) if gaps else 0.0
    prev: list[int | None] = [None] * len(samples)
    for a, b in pairwise(order):
        if samples[a].episode == samples[b].episode and \
                samples[b].t - samples[a].t <= 1.5 * step:
            prev[b] = a
    return prev


def _probe(samples: list[Sample]) -> dict[str, Any]:
    """Ridge probes of the person's floor position and velocity on the world cells, from the
    true signal (the bound's observer's change) and from the pipeline's relative change."""
    import numpy as np

    from missions.dataset import DatasetGenerationError
    from missions.signal_budget import PROBED, ridge_probe

    episodes = len({s.episode for s in samples})
    if episodes < 5:
        raise DatasetGenerationError(
            f"--probe: only {episodes} of the episodes had relay-wall cells with a background "
            "(5 needed); render more episodes or steps")
    keys = sorted({k for s in samples for name in PROBED for k in s.row[name]})
    index = {k: i for i, k in enumerate(keys)}
    groups = np.array([s.episode for s in samples])
    Y = np.array([np.asarray(s.position, float) for s in samples]).reshape(-1, 2)
    V = np.array([np.asarray(s.velocity, float) for s in samples]).reshape(-1, 2)
    prev = _previous(samples)
    has = np.array([p is not None for p in prev])
    back = np.array([p if p is not None else i for i, p in enumerate(prev)])
    out: dict[str, Any] = {"samples": len(samples), "episodes": len(set(groups.tolist())),
                           "cells": len(keys), "velocity_samples": int(has.sum())}
    for name, label in (("signal", "known_room"), ("clean", "clean_causal"),
                        ("pipeline", "pipeline")):
        X = _matrix([s.row[name] for s in samples], index)
        fit = ridge_probe(X, Y, groups)
        out[f"{label}_rmse_m"] = fit["rmse"]
        out[f"{label}_lambda"] = fit["lambda"]
        out["mean_rmse_m"] = fit["mean_rmse"]
        if len(set(groups[has].tolist())) >= 5:
            # velocity: this step's cells and their change since the step before
            Xv = np.c_[X, X - X[back]][has]
            fit = ridge_probe(Xv, V[has], groups[has])
            out[f"{label}_velocity_rmse_m_s"] = fit["rmse"]
            out[f"{label}_velocity_lambda"] = fit["lambda"]
            out["mean_velocity_rmse_m_s"] = fit["mean_rmse"]
    if "mean_velocity_rmse_m_s" in out:
        out["zero_velocity_rmse_m_s"] = float(np.sqrt(np.mean(np.sum(V[has] ** 2, 1))))
    return out
