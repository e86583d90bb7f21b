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


def run(args: argparse.Namespace) -> dict[str, Any]:
    """Render the episodes and return the budget."""
    from missions.dataset import DatasetGenerationError, GenerateOptions, render_episode
    from missions.signal_budget import CellBudget
    from perception.config import load_config

    if args.episodes < 1:
        raise DatasetGenerationError(f"--episodes must be at least 1, got {args.episodes}")
    if not args.cell_m > 0:
        raise DatasetGenerationError(f"--cell-m must be positive, got {args.cell_m}")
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
    t0 = time.perf_counter()
    for index in range(args.episodes):
        one = CellBudget(args.cell_m)
        render_episode(opts, index, budget=one)
        for k, v in one.values.items():
            total.values[k] += v
        total.episodes += 1
        s = one.summary()
        per_episode.append({k: s[k] for k in ("cells", "signal_rms", "sensor_rms",
                                               "background_rms", "nuisance_rms")})
    return {**total.summary(), "scenario": opts.scenario, "seed": opts.seed,
            "steps": opts.steps, "per_episode": per_episode,
            "seconds": time.perf_counter() - t0}
