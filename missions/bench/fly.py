"""Closed-loop flight: the default mission flown headless in the loop, and whether it keeps up.

Flies ``pathfinder fly`` as a user would (built-in SITL child process at ``--speed``, the
simulator rendering from the reported pose, VIO at camera rate, planes + NLOS + fusion at
2 Hz) and reports the loop's pacing:

- ``realtime_factor``: vehicle seconds per wall second over the whole run (the SITL keeps
  ``--speed`` unless its host starves it);
- ``perception_load``: wall seconds of rendering + perception per camera second if every
  frame were processed (VIO-only frames at the camera rate, estimation frames at 2 Hz; a
  frame rendered on the source's render thread beside the loop's work counts at the pace of
  the slower of the two, ``missions.loop.step_cost``); below 1.0 the loop keeps up without
  dropping frames (the loop's decimation aims below ``load_target``, 0.85);
- ``perception_cpu_load``: the same from the CPU seconds of the whole process (render
  thread, telemetry and recorder included) per processed step;
- ``stage_ms``: mean wall milliseconds per processed step of rendering (``render``, on the
  render thread) and of VIO, planes, NLOS and fusion (the estimation stages at 2 Hz);
- ``frames_skipped``: VIO-only frames the loop dropped to keep up (estimation steps are never
  dropped), ``lag_s`` how far the processed frames trailed the vehicle clock;
- ``keeps_up``: no frame skipped and the lag below one estimation period;
- the tracking figures of ``pathfinder fly --json`` (meaningful only with a trained
  checkpoint: without the shipped one the bench runs an untrained small network, for speed).

``load_average`` (1 min, at the start and the end) says how contended the machine was.

``--repeat N`` flies N times and prints the run with the median ``perception_load`` (its own
figures, consistent with each other), with ``runs`` (the key figures of every flight) and
``range`` (their minimum and maximum): on shared cores the same code measured from 0.48 to
1.24 in consecutive flights, so one flight says little.
"""

from __future__ import annotations

import argparse
import os
import tempfile
from pathlib import Path
from typing import Any

#: Issue 7's target.
TARGETS = {"realtime_factor": 1.0}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``pathfinder bench fly``."""
    from missions.cli.fly import DEFAULT_MISSION

    parser.add_argument("--scenario", default="default", help="scenario name or file")
    parser.add_argument("--seed", type=int, default=None, help="scenario seed")
    parser.add_argument("--mission", default=str(DEFAULT_MISSION), help="mission file")
    parser.add_argument("--speed", type=float, default=1.0, help="SITL speed-up (default 1)")
    parser.add_argument("--planner", choices=("active", "fixed"), default="fixed")
    parser.add_argument("--checkpoint", default=None,
                        help="NLOS checkpoint (default: the shipped one, else untrained)")
    parser.add_argument("--pose", choices=("vio", "truth"), default="vio")
    parser.add_argument("--planes", choices=("oracle", "ransac"), default="oracle")
    parser.add_argument("--stereo-size", default="320x240", metavar="WxH")
    parser.add_argument("--instance", type=int, default=17, help="SITL instance (ports)")
    parser.add_argument("--config", default=None, help="pathfinder fly options file")
    parser.add_argument("--repeat", type=_positive, default=1,
                        help="flights; prints the median one with every flight's key figures")


def _positive(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1, got {value}")
    return value


#: The figures ``--repeat`` lists per flight and spans (``lag_max_s`` from ``lag_s``).
RUN_KEYS = ("perception_load", "realtime_factor", "frames", "frames_skipped", "lag_max_s",
            "rmse_x_mm", "centre_rmse_x_mm")


def summarise_runs(runs: list[dict[str, Any]]) -> dict[str, Any]:
    """The run with the median ``perception_load`` (the lower median for an even count),
    with every run's key figures (``runs``) and their span (``range``: [min, max])."""
    if not runs:
        raise ValueError("no flights to summarise")
    order = sorted(range(len(runs)), key=lambda i: runs[i]["perception_load"])
    median = dict(runs[order[(len(runs) - 1) // 2]])
    rows = [{k: (r.get("lag_s") or {}).get("max") if k == "lag_max_s" else r.get(k)
             for k in RUN_KEYS} for r in runs]
    span = {k: [min(v), max(v)] for k in RUN_KEYS
            if (v := [row[k] for row in rows if isinstance(row[k], int | float)])}
    median.update({"repeat": len(runs), "runs": rows, "range": span})
    return median


def untrained_checkpoint(directory: str | Path, preset_name: str = "small") -> Path:
    """A randomly initialised network's checkpoint (seeded): the speed of a real one."""
    import torch

    from perception.nlos.checkpoint import save_checkpoint
    from perception.nlos.model import NlosPatchNet
    from perception.nlos.normalise import Normalisation
    from perception.nlos.options import preset

    torch.manual_seed(0)
    opts = preset(preset_name)
    return save_checkpoint(Path(directory) / f"untrained-{preset_name}.safetensors",
                           NlosPatchNet(opts.net).eval(),
                           {"options": opts.model_dump(mode="json"),
                            "normalisation": Normalisation().to_dict(), "untrained": True})


def run(args: argparse.Namespace) -> dict[str, Any]:
    """Fly ``--repeat`` times; return the figures (see the module docstring)."""
    repeat = getattr(args, "repeat", 1)
    runs = [fly_once(args) for _ in range(repeat)]
    return runs[0] if repeat == 1 else summarise_runs(runs)


def fly_once(args: argparse.Namespace) -> dict[str, Any]:
    """Fly once; return the figures."""
    from missions.cli.fly import DEFAULT_CHECKPOINT, fly

    with tempfile.TemporaryDirectory(prefix="pathfinder-bench-fly-") as tmp:
        ckpt = args.checkpoint
        untrained = ckpt is None and not DEFAULT_CHECKPOINT.is_file()
        if untrained:
            ckpt = str(untrained_checkpoint(tmp))
        fly_args = argparse.Namespace(
            scenario=args.scenario, seed=args.seed, connect=None, sitl=False, real=False,
            camera="sim", mission=args.mission, planner=args.planner, checkpoint=ckpt,
            out=str(Path(tmp) / "out"), json=True, speed=args.speed, instance=args.instance,
            backend="pymavlink", pose=args.pose, planes=args.planes,
            stereo_size=args.stereo_size, config=args.config, quiet=True)
        load0 = os.getloadavg()[0]
        s = fly(fly_args)
        load1 = os.getloadavg()[0]
    period = 0.5
    lag = s.get("lag_s") or {}
    keeps_up = s.get("frames_skipped") == 0 and (lag.get("max") or 0.0) < period
    keys = ("realtime_factor", "perception_load", "perception_cpu_load", "busy_fraction",
            "frames", "frames_skipped", "vio_stride", "estimation_steps", "estimates", "lag_s",
            "stage_ms", "step_cost_ms", "step_cpu_ms", "duration_s",
            "wall_s", "vehicle_s", "rmse_x_mm", "rmse_v_mm_s", "centre_rmse_x_mm",
            "still_rmse_v_mm_s", "planner",
            "walls_used", "vio")
    out = {k: s.get(k) for k in keys}
    out.update({"keeps_up": bool(keeps_up), "speed": args.speed,
                "stereo_size": args.stereo_size, "pose": args.pose, "planes": args.planes,
                "checkpoint": "untrained small (speed only)" if untrained else ckpt,
                "cores": len(os.sched_getaffinity(0)),
                "load_average": {"start": load0, "end": load1}, "targets": TARGETS})
    return out
