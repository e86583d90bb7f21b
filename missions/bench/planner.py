"""Relay-wall planner against the mission as written: RMSE_x over seeded scenarios.

For each of ``--scenarios`` seeds (``--first-seed`` on) of the scenario, the same scene, the
same hidden person's walk (the run clock restarts with each flight) and the same mission are
flown twice in the closed loop against one built-in SITL vehicle: ``fixed`` (the mission as
written) and ``active`` (the relay-wall planner, flying as long as the mission's viewpoints
take: the fixed flight's measured duration is its budget). Per flight: ``rmse_x_mm`` of the fused
estimate, ``centre_rmse_x_mm``, and -- independent of the network -- ``crb_mm``: the
Cramér–Rao bound (``sim.crb``, frame-wise over the trial) of the colour frames the flight
actually took (the reported pose at each estimation step, level, in the air; the texture
Jacobian at the person's true position; a 64 x 64 evaluation grid).

``ratio`` is mean active RMSE_x / mean fixed RMSE_x over the seeds (issue 7's target: <= 0.8);
``ratio_median`` the median of the per-seed ratios; ``crb_ratio`` the same for the bound.
Without a trained checkpoint (the shipped one or ``--checkpoint``) the RMSE figures are those
of an untrained network and mean nothing: the output says so, and only the CRB compares.
"""

from __future__ import annotations

import argparse
import math
import os
import tempfile
from typing import Any

import numpy as np

TARGETS = {"ratio": 0.8}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``pathfinder bench planner``."""
    from missions.cli.fly import DEFAULT_MISSION

    parser.add_argument("--scenarios", type=int, default=10, help="seeded scenarios (>= 1)")
    parser.add_argument("--first-seed", type=int, default=0, help="first seed")
    parser.add_argument("--scenario", default="default", help="scenario name or file")
    parser.add_argument("--mission", default=str(DEFAULT_MISSION), help="mission file")
    parser.add_argument("--speed", type=float, default=1.0, help="SITL speed-up (default 1)")
    parser.add_argument("--checkpoint", default=None,
                        help="NLOS checkpoint (default: the shipped one, else untrained)")
    parser.add_argument("--pose", choices=("vio", "truth"), default="vio",
                        help="perception poses: VIO (default) or the reported pose")
    parser.add_argument("--stereo-size", default="320x240", metavar="WxH")
    parser.add_argument("--no-crb", action="store_true", help="skip the Cramér–Rao bound")
    parser.add_argument("--instance", type=int, default=18, help="SITL instance (ports)")


def flight_crb(rig: Any, series: dict[str, Any], exposure_s: float, min_z: float = 0.5
               ) -> float:
    """The frame-wise Cramér–Rao bound (mm) of the colour frames a flight took in the air."""
    from perception.geometry import se3, yaw_pitch_roll_to_rot
    from sim import crb

    cam = rig.color_camera.scaled(64, 64)
    bounds = []
    for t, v in zip(series["t"], series["vehicle"]):
        if v is None or v[2] is None or v[2] < min_z:
            continue
        body = se3(yaw_pitch_roll_to_rot(float(v[3])), [float(x) for x in v[:3]])
        jac = crb.texture_jacobian(rig.transport, rig.person.pose(float(t)))
        f = crb.view_fisher(rig.scene, rig.transport, rig.renderer, rig.color_sensor,
                            body @ rig.rig.body_from_color, jac, cam, exposure_s, rig.detail)
        bounds.append(f.crb_m)
    if not bounds:
        return math.nan
    return 1000.0 * math.sqrt(float(np.mean(np.square(bounds))))


def run(args: argparse.Namespace) -> dict[str, Any]:
    """Fly every seed with both pilots; return the comparison."""
    from flight.links import api_url
    from flight.mission import load_mission
    from flight.vehicle import connect_vehicle
    from missions.bench.fly import untrained_checkpoint
    from missions.cli.fly import DEFAULT_CHECKPOINT, _config_model, _size
    from missions.errors import MissionsError
    from missions.loop import BuiltinSitl, run_flight
    from missions.planner import RelayWallPlanner
    from missions.sources.sim import SimSource
    from perception.nlos.infer import NlosEstimator
    from sim.scenario import load_scenario

    if args.scenarios < 1:
        raise MissionsError("--scenarios must be at least 1")
    if not (math.isfinite(args.speed) and 0 < args.speed <= 1000):
        raise MissionsError(f"--speed must be a finite number in (0, 1000], got {args.speed}")
    if not 0 <= args.instance <= 999:
        raise MissionsError(f"--instance must be in 0..999, got {args.instance}")
    model = _config_model()
    base = model().model_dump()
    base["pipeline"]["pose_source"] = args.pose
    base["pipeline"]["planes"]["detector"]["kind"] = "oracle"
    base["source"]["stereo_size"] = list(_size(args.stereo_size))
    mission = load_mission(args.mission)
    scenario0 = load_scenario(args.scenario)
    rows: list[dict[str, Any]] = []
    with tempfile.TemporaryDirectory(prefix="pathfinder-bench-planner-") as tmp:
        ckpt = args.checkpoint
        untrained = ckpt is None and not DEFAULT_CHECKPOINT.is_file()
        if untrained:
            ckpt = str(untrained_checkpoint(tmp))
        elif ckpt is None:
            ckpt = str(DEFAULT_CHECKPOINT)
        configs = {kind: model.model_validate({**base, "planner": {**base["planner"],
                                                                   "kind": kind}})
                   for kind in ("fixed", "active")}
        estimator = NlosEstimator(ckpt, configs["fixed"].pipeline.nlos.infer)
        sitl = BuiltinSitl(args.speed, args.instance).start()
        vehicle = connect_vehicle(api_url(args.instance), "pymavlink", timeout=30.0)
        try:
            vehicle.wait_ready(timeout=60.0)
            for seed in range(args.first_seed, args.first_seed + args.scenarios):
                rows.append(_seed(seed, scenario0.with_seed(seed), vehicle, mission, estimator,
                                  configs, not args.no_crb, SimSource, RelayWallPlanner,
                                  run_flight))
        finally:
            vehicle.close()
            sitl.stop()

    def mean(kind: str, key: str) -> float:
        v = [r[kind][key] for r in rows if r[kind][key] is not None]
        return float(np.mean(v)) if v else math.nan

    def ratio(key: str) -> tuple[float, float]:
        a, f = mean("active", key), mean("fixed", key)
        per = [r["active"][key] / r["fixed"][key] for r in rows
               if r["active"][key] and r["fixed"][key]]
        return (a / f if f else math.nan), (float(np.median(per)) if per else math.nan)

    r, r_med = ratio("rmse_x_mm")
    c, c_med = ratio("crb_mm") if not args.no_crb else (math.nan, math.nan)
    return {"ratio": r, "ratio_median": r_med, "crb_ratio": c, "crb_ratio_median": c_med,
            "fixed_rmse_x_mm": mean("fixed", "rmse_x_mm"),
            "active_rmse_x_mm": mean("active", "rmse_x_mm"),
            "fixed_crb_mm": mean("fixed", "crb_mm"), "active_crb_mm": mean("active", "crb_mm"),
            "centre_rmse_x_mm": mean("fixed", "centre_rmse_x_mm"),
            "scenarios": len(rows), "seeds": [r["seed"] for r in rows], "per_seed": rows,
            "checkpoint": "untrained small (RMSE meaningless)" if untrained else ckpt,
            "pose": args.pose, "speed": args.speed, "cores": len(os.sched_getaffinity(0)),
            "targets": TARGETS}


def _seed(seed: int, scenario: Any, vehicle: Any, mission: Any, estimator: Any,
          configs: dict[str, Any], with_crb: bool, SimSource: Any, RelayWallPlanner: Any,
          run_flight: Any) -> dict[str, Any]:
    """Both flights of one seed on one scene."""
    row: dict[str, Any] = {"seed": seed}
    source = SimSource(scenario, vehicle, configs["fixed"].source)
    rig = source.sim_rig
    try:
        planner = RelayWallPlanner(rig, mission, configs["active"].planner)
        for kind in ("fixed", "active"):
            config = configs[kind]
            if kind == "active":
                source = SimSource(scenario, vehicle, config.source.model_copy(
                    update={"warm_up": False}), rig=rig)
                # as long as the mission took: touch down when the fixed flight did
                config = config.model_copy(update={"planner": config.planner.model_copy(
                    update={"budget_s": row["fixed"]["duration_s"]})})
            s = run_flight(vehicle, source, mission, estimator, config,
                           planner=planner if kind == "active" else None,
                           run_options={"seed": seed})
            crb_mm = flight_crb(rig, s["series"], rig.color_sensor.exposure_s) \
                if with_crb else None
            row[kind] = {"rmse_x_mm": s["rmse_x_mm"], "rmse_v_mm_s": s["rmse_v_mm_s"],
                         "centre_rmse_x_mm": s["centre_rmse_x_mm"], "crb_mm": crb_mm,
                         "duration_s": s["duration_s"], "scored_steps": s["scored_steps"],
                         "frames_skipped": s["frames_skipped"], "walls_used": s["walls_used"]}
    finally:
        rig.close()
    return row
