"""Stereo VIO: trajectory error and throughput of the MSCKF on a simulated drone flight.

A seeded flight through the default occluded scene (``sim.rig.SimRig``: rendered, rectified
640 x 480 grey stereo pair at 20 Hz with the sensor model's default noise, 200 Hz IMU with its
default noise and biases), at least 60 s of the random drone-like trajectory with full fast-yaw
turns, is fed to ``perception.vio.StereoMsckf`` packet by packet. Figures (evo's definitions,
computed by ``perception.metrics``):

- ``ate_rmse_m``: RMSE of position errors after SE(3) Umeyama alignment of the estimated
  trajectory (frames the filter marked healthy) to the truth;
- ``rpe_m_per_m``: RMSE of relative translation errors over 1 m path segments, per metre;
- ``drift_percent``: ``ate_rmse_m`` as a percentage of ``path_length_m`` (truth, same frames);
- ``frames_per_s``: stereo frames per wall-clock second of ``StereoMsckf.process`` alone
  (the flight is rendered first and kept in memory, ~0.75 GB for 60 s, so rendering is
  excluded); ``cpu_ms_per_frame`` is its process CPU time per frame (all threads), the
  figure to read on a machine shared with other jobs (``load_avg`` says how busy it was).

Also reported: the share of healthy estimates, re-initialisations, when the filter was first
initialised, and the trajectory's peak speed and yaw rate.

The VIO gets the stereo camera's photometric calibration (vignetting, encoding) from the
scenario's sensor model unless ``--options`` names an options file.

The NLOS signal (the hidden person's sub-percent effect on wall brightness) is switched off
for this benchmark (``StaticRoomTransport``): it changes nothing for odometry and its
per-frame light transport would dominate the run time. Rendering 60 s takes minutes.
"""

from __future__ import annotations

import argparse
import logging
import math
import os
import time
from typing import Any

log = logging.getLogger(__name__)

#: Targets of issue 4 for the VIO.
TARGETS = {"drift_percent": 1.0, "frames_per_s": 20.0}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``pathfinder bench vio``."""
    parser.add_argument("--scenario", default="default", help="scenario name or file")
    parser.add_argument("--seed", type=int, default=0, help="scenario seed")
    parser.add_argument("--duration", type=float, default=60.0, help="flight length (s)")
    parser.add_argument("--width", type=int, default=640, help="stereo image width")
    parser.add_argument("--height", type=int, default=480, help="stereo image height")
    parser.add_argument("--fast-yaw-segments", type=int, default=2,
                        help="full turns inserted into the trajectory")
    parser.add_argument("--fast-yaw-rate-dps", type=float, default=180.0,
                        help="mean yaw rate of those turns (deg/s)")
    parser.add_argument("--options", default=None,
                        help="VIO options file (TOML/YAML, perception.vio.VioOptions)")
    parser.add_argument("--initial-pose", action="store_true",
                        help="start the filter at the true pose (the figures align anyway)")


class StaticRoomTransport:
    """The light transport of the empty room: the person casts no NLOS signal."""

    def __init__(self, transport: Any) -> None:
        self.transport = transport
        self.background = transport.background

    def radiance(self, person: Any) -> dict:
        """The empty room's radiance textures, whatever the person does."""
        return self.background

    def person_radiance(self, person: Any) -> Any:
        """The person's own outgoing radiance (if the camera ever sees them)."""
        return self.transport.person_radiance(person)


def _scenario(args: argparse.Namespace) -> Any:
    from missions.errors import MissionsError
    from sim.scenario import load_scenario

    if args.duration < 1.0:
        raise MissionsError(f"--duration must be at least 1 s, got {args.duration}")
    for name in ("width", "height"):
        value = getattr(args, name)
        if not 0 < value <= 8192:
            raise MissionsError(f"--{name} must be in 1..8192, got {value}")
    if args.fast_yaw_segments < 0:
        raise MissionsError(f"--fast-yaw-segments must be at least 0, got "
                            f"{args.fast_yaw_segments}")
    if not math.isfinite(args.fast_yaw_rate_dps):
        raise MissionsError(f"--fast-yaw-rate-dps must be finite, got {args.fast_yaw_rate_dps}")
    sc = load_scenario(args.scenario).with_seed(args.seed)
    d = sc.model_dump()
    d["duration"] = float(args.duration)
    d["camera"]["stereo"].update(width=args.width, height=args.height, enabled=True)
    # The colour camera is rendered with every packet but unused here: keep it tiny.
    d["camera"]["color"].update(width=32, height=24)
    d["trajectory"].update(fast_yaw_segments=args.fast_yaw_segments,
                           fast_yaw_rate_dps=args.fast_yaw_rate_dps)
    return sc.model_validate(d)


def _calibrated_options(options_type: Any, sc: Any) -> Any:
    """VIO options with the stereo camera's photometric calibration (lens vignetting and
    pixel encoding) taken from the scenario's sensor model, as a calibrated rig would have."""
    stereo = sc.sensor.stereo
    gamma = {"srgb": 2.2, "gamma": stereo.gamma, "linear": 1.0}[stereo.encoding]
    return options_type(frontend={"vignetting_exponent": stereo.vignetting_exponent,
                                  "encoding_gamma": gamma})


def _motion_stats(poses: Any, dt: float) -> tuple[float, float]:
    import numpy as np

    p = poses[:, :3, 3]
    yaw = np.unwrap(np.arctan2(poses[:, 1, 0], poses[:, 0, 0]))
    speed = float(np.linalg.norm(np.diff(p, axis=0), axis=1).max() / dt)
    return speed, float(np.degrees(np.abs(np.diff(yaw)).max() / dt))


def run(args: argparse.Namespace) -> dict[str, Any]:
    """Render the flight, run the VIO on it and score it."""
    import numpy as np

    from perception.config import load_config
    from perception.metrics import trajectory_errors
    from perception.vio import StereoMsckf, VioOptions
    from sim import world
    from sim.rig import SimRig
    from sim.transport import LightTransport

    sc = _scenario(args)
    options = (load_config(args.options, VioOptions) if args.options
               else _calibrated_options(VioOptions, sc))
    t_build = time.perf_counter()
    scene = world.build_scene(sc)
    transport = StaticRoomTransport(LightTransport(scene, sc.transport))
    sim = SimRig.from_scenario(sc, transport=transport)
    build_s = time.perf_counter() - t_build
    n = round(sc.duration * sc.camera.rate_hz) + 1
    # Render everything first, then time the VIO alone: the renderer's thread pools would
    # otherwise share the cores (and the process CPU clock) with it.
    packets, truth = [], []
    t0 = time.perf_counter()
    try:
        sim.reset()
        for k in range(n):
            packet, gt = sim.packet(k)
            packets.append(packet)
            truth.append(gt.world_from_body)
            if k % 200 == 0:
                log.info("rendered %d/%d", k, n)
    finally:
        sim.close()
    render_s = time.perf_counter() - t0
    vio = StereoMsckf(sim.rig, options,
                      initial_pose=truth[0] if args.initial_pose else None)
    est = []
    w0, c0 = time.perf_counter(), time.process_time()
    for k, packet in enumerate(packets):
        est.append(vio.process(packet))
        if k % 200 == 0:
            log.info("frame %d/%d t=%.2f s: %s", k, n, packet.t, est[-1].status)
    vio_s, vio_cpu = time.perf_counter() - w0, time.process_time() - c0
    load = os.getloadavg()[0]
    ok = np.array([e.healthy for e in est])
    T_true = np.array(truth)
    T_est = np.array([e.world_from_body for e in est])
    speed, yaw_rate = _motion_stats(T_true, 1.0 / sc.camera.rate_hz)
    first = next((e.t for e in est if e.healthy), None)
    result: dict[str, Any] = {
        "scenario": sc.name, "seed": args.seed, "duration_s": sc.duration, "frames": n,
        "resolution": [args.width, args.height],
    }
    if ok.sum() >= 3:
        err = trajectory_errors(T_est[ok], T_true[ok], delta_m=1.0)
        result.update(ate_rmse_m=err.ate_rmse_m, rpe_m_per_m=err.rpe_m_per_m,
                      drift_percent=err.drift_percent, path_length_m=err.path_length_m)
    else:
        result.update(ate_rmse_m=None, rpe_m_per_m=None, drift_percent=None,
                      path_length_m=None)
    result.update({
        "frames_per_s": n / vio_s if vio_s > 0 else None,
        "cpu_ms_per_frame": 1e3 * vio_cpu / n,
        "load_avg": load,
        "healthy_fraction": float(ok.mean()),
        "reinitialisations": vio.reinit_count,
        "first_healthy_t_s": first,
        "max_speed_mps": speed, "max_yaw_rate_dps": yaw_rate,
        "render_s": render_s, "build_s": build_s,
        "targets": TARGETS,
    })
    result["meets_targets"] = {
        k: (result[k] is not None and (result[k] <= v if k == "drift_percent" else
                                        result[k] >= v)) for k, v in TARGETS.items()}
    return result
