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
the walls' world-fixed cells (missions/signal_budget.py), cross-validated by episode, from the
true relative signal (``known_room_rmse_m``: a learned reader who knew the empty room) and
from the pipeline's relative change (``pipeline_rmse_m``: what MPP-T reads), against the
training folds' mean position (``mean_rmse_m``). The gap between the first and the third is
what the walls' cells tell a learned linear reader at best; between the second and the first
is what the pipeline's background loses. A probe wants ~100 episodes (~10 minutes).
"""

from __future__ import annotations

import argparse
import time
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
    samples: list[tuple[int, dict[str, Any], Any]] = []  # (episode, cells, person position)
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
                    samples.append((index, row, step.person_position[:2]))
    out = {**total.summary(), "scenario": opts.scenario, "seed": opts.seed,
           "steps": opts.steps, "per_episode": per_episode}
    if args.probe:
        out["probe"] = _probe(samples)
    out["seconds"] = time.perf_counter() - t0
    return out


def _probe(samples: list[tuple[int, dict[str, Any], Any]]) -> dict[str, Any]:
    """Ridge probes of the person's floor position on the world cells, from the true signal
    (the bound's observer's change) and from the pipeline's relative change."""
    import numpy as np

    from missions.dataset import DatasetGenerationError
    from missions.signal_budget import ridge_probe

    episodes = len({e for e, _, _ in samples})
    if episodes < 5:
        raise DatasetGenerationError(
            f"--probe: only {episodes} of the episodes had relay-wall cells with a background "
            "(5 needed); render more episodes or steps")
    keys = sorted({k for _, row, _ in samples for name in ("signal", "pipeline")
                   for k in row[name]})
    index = {k: i for i, k in enumerate(keys)}
    groups = np.array([e for e, _, _ in samples])
    Y = np.array([np.asarray(p, float) for _, _, p in samples]).reshape(-1, 2)
    out: dict[str, Any] = {"samples": len(samples), "episodes": len(set(groups.tolist())),
                           "cells": len(keys)}
    for name, label in (("signal", "known_room"), ("pipeline", "pipeline")):
        X = np.zeros((len(samples), len(keys)))
        for i, (_, row, _) in enumerate(samples):
            for k, v in row[name].items():
                X[i, index[k]] = v
        fit = ridge_probe(X, Y, groups)
        out[f"{label}_rmse_m"] = fit["rmse"]
        out[f"{label}_lambda"] = fit["lambda"]
        out["mean_rmse_m"] = fit["mean_rmse"]
    return out
