"""``pathfinder fly``: fly a mission while estimating the hidden person, in the closed loop.

With no options it builds the default occluded-room scenario, starts the built-in SITL vehicle
(a ``pathfinder sitl`` child process), takes off, flies, runs VIO -> planes -> NLOS network ->
fusion at every camera step with the cameras rendered from the pose the autopilot reports and
the IMU from its HIGHRES_IMU, sends VIO back as external vision, and lands. It writes to
``--out`` (default ``out/fly``) the flight recording ``flight.mcap`` (images, poses, IMU,
per-plane estimates, the fused trajectory, the ground truth when simulated: Foxglove and ROS 2
tools read it), ``report.json``, the PNG plots and ``report.html``; with ``--json`` it prints
the figures. Ctrl-C lands the vehicle and still writes everything recorded (exit 130).

- ``--connect URL`` flies an already running vehicle (PX4 SITL: ``udpin://127.0.0.1:14540``).
  A vehicle the loop did not start may be real: ``--sitl`` declares it a simulator;
  ``--real`` flies a real vehicle after pre-flight checks (link, GPS or vision, health,
  battery, geofence) and refuses if any fails. Without either flag, ``--connect`` is refused.
- ``--planner active`` (default) steers toward the most informative relay walls
  (``missions.planner``); ``--planner fixed`` flies the mission as written.
- ``--camera DEVICE|FILE|realsense`` replaces the simulator's cameras with live frames
  (``missions.sources.camera.open_live_source``; options in ``[camera]``/``[realsense]``),
  with the vehicle's IMU and pose. The simulator's oracle walls and the active planner's
  forward model do not exist there, so the defaults become ``--planes ransac`` and
  ``--planner fixed``. An OpenCV camera or video must be a side-by-side stereo pair
  (``[camera] layout = "side_by_side"``): a mono one has neither the stereo pair for VIO nor
  depth for the walls, and is refused. A video file that ends lands the vehicle. RealSense
  needs ``pyrealsense2`` (refused before anything starts without it).
- Without ``--checkpoint`` and without the shipped checkpoint in the checkout, the flight
  still runs -- VIO, relay walls, recording and report -- with a warning and no NLOS network:
  no person estimate (``nlos_network: "absent"`` in report.json, RMSE null). A
  ``--checkpoint`` that does not exist is an error.
- ``--config FILE`` (TOML/YAML) sets any option: sections ``[pipeline]``
  (``perception.pipeline.PipelineOptions``), ``[planner]``, ``[loop]``, ``[source]``,
  ``[recording]`` (``missions.recording.RecordingOptions``), ``[report]``, ``[preflight]``,
  ``[camera]``, ``[realsense]``; flags win.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import Any

from missions.outputs import check_out_dir
from perception.nlos.checkpoints import DEFAULT_CHECKPOINT  # the default of --checkpoint

#: The default mission.
DEFAULT_MISSION = Path(__file__).resolve().parents[1] / "plans" / "default.plan"
#: Figures ``--json`` always prints.
JSON_KEYS = ("rmse_x_mm", "rmse_v_mm_s", "centre_rmse_x_mm", "still_rmse_v_mm_s",
             "duration_s", "realtime_factor", "planner", "walls_used")


def register(sub: argparse._SubParsersAction) -> None:
    """Add ``fly``."""
    p = sub.add_parser("fly", help="fly a mission in the closed loop, estimating the hidden "
                                   "person (built-in SITL and simulator by default)",
                       description=(__doc__ or "").split("\n\n")[1])
    p.add_argument("--scenario", default="default", help="scenario file or shipped name")
    p.add_argument("--seed", type=int, default=None, help="scenario seed (default: the file's)")
    p.add_argument("--connect", metavar="URL", default=None,
                   help="fly the vehicle at URL instead of starting the built-in SITL")
    p.add_argument("--sitl", action="store_true",
                   help="the vehicle at --connect is a simulator (PX4 SITL)")
    p.add_argument("--real", action="store_true",
                   help="the vehicle at --connect is real: fly after pre-flight checks")
    p.add_argument("--camera", default="sim",
                   help="sensor source: sim (default), a V4L2 device or video file (a "
                        "side-by-side stereo pair: [camera] layout in --config), realsense")
    p.add_argument("--mission", default=str(DEFAULT_MISSION),
                   help="mission (.plan, .toml, .yaml; default missions/plans/default.plan)")
    p.add_argument("--planner", choices=("active", "fixed"), default=None,
                   help="active: steer to informative relay walls (default); fixed: the mission")
    p.add_argument("--checkpoint", default=None,
                   help=f"NLOS-Patch checkpoint (default: the shipped {DEFAULT_CHECKPOINT.name})")
    p.add_argument("--out", default="out/fly", help="output directory (default out/fly)")
    p.add_argument("--json", action="store_true", help="print the figures as one JSON object")
    p.add_argument("--speed", type=float, default=1.0,
                   help="built-in SITL speed-up K (lockstep clock; default 1: real time)")
    p.add_argument("--instance", type=int, default=0,
                   help="built-in SITL instance N (PX4 SITL ports 14540+N; default 0)")
    p.add_argument("--backend", choices=("pymavlink", "mavsdk"), default="pymavlink",
                   help="Vehicle API (default pymavlink: every 200 Hz HIGHRES_IMU sample)")
    p.add_argument("--pose", choices=("vio", "truth"), default=None,
                   help="poses for perception: vio (default) or the reported pose (ablation)")
    p.add_argument("--planes", choices=("oracle", "ransac"), default=None,
                   help="relay walls: the simulator's oracle (default in sim) or RANSAC on depth")
    p.add_argument("--stereo-size", default=None, metavar="WxH",
                   help="stereo resolution (default 320x240 in the loop)")
    p.add_argument("--config", default=None, metavar="FILE",
                   help="options file: [pipeline], [planner], [loop], [source] sections")
    p.add_argument("--quiet", action="store_true", help="no status line")
    p.set_defaults(func=run)


def _config_model() -> Any:
    from missions.loop import LoopOptions
    from missions.planner import PlannerOptions
    from missions.preflight import PreflightOptions
    from missions.recording import RecordingOptions
    from missions.report import ReportOptions
    from missions.sources.camera import CameraOptions
    from missions.sources.realsense import RealSenseOptions
    from missions.sources.sim import SimSourceOptions
    from perception.config import Options
    from perception.pipeline import PipelineOptions

    class FlyConfig(Options):
        """The sections of a ``pathfinder fly --config`` file. In the simulator the plane
        detector defaults to the oracle (the simulator knows its walls)."""

        pipeline: PipelineOptions = PipelineOptions.model_validate(
            {"planes": {"detector": {"kind": "oracle"}}})
        planner: PlannerOptions = PlannerOptions(kind="active")
        loop: LoopOptions = LoopOptions()
        # rendering in a child process: more frames processed when the host is slow
        # (SimSourceOptions.render_process has the figures)
        source: SimSourceOptions = SimSourceOptions(stereo_size=(320, 240),
                                                    render_process=True)
        recording: RecordingOptions = RecordingOptions()
        report: ReportOptions = ReportOptions()
        preflight: PreflightOptions = PreflightOptions()
        camera: CameraOptions = CameraOptions()
        realsense: RealSenseOptions = RealSenseOptions()

    return FlyConfig


def _size(text: str) -> tuple[int, int]:
    from missions.errors import MissionsError

    try:
        w, h = (int(x) for x in text.lower().split("x"))
        if w <= 0 or h <= 0:
            raise ValueError
    except ValueError:
        raise MissionsError(f"--stereo-size must be WIDTHxHEIGHT, got {text!r}") from None
    return w, h


def _merge(base: dict, over: dict) -> dict:
    out = dict(base)
    for k, v in over.items():
        out[k] = _merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def build_config(args: argparse.Namespace) -> Any:
    """The run's options: defaults, then ``--config``, then the flags."""
    from perception.config import read_mapping, validate

    model = _config_model()
    data = model().model_dump()
    source = "defaults"
    given = read_mapping(args.config) if args.config else {}
    if getattr(args, "camera", "sim") != "sim":
        # live frames: no oracle walls, no forward model for the active planner (the file's
        # values still win)
        data = _merge(data, {"pipeline": {"planes": {"detector": {"kind": "ransac"}}},
                             "planner": {"kind": "fixed"}})
    if args.config:
        data = _merge(data, given)
        source = args.config
    flags: dict[str, Any] = {}
    if args.planner is not None:
        flags.setdefault("planner", {})["kind"] = args.planner
    if args.pose is not None:
        flags.setdefault("pipeline", {})["pose_source"] = args.pose
    if args.planes is not None:
        flags.setdefault("pipeline", {}).setdefault("planes", {}).setdefault(
            "detector", {})["kind"] = args.planes
    if args.stereo_size is not None:
        flags.setdefault("source", {})["stereo_size"] = list(_size(args.stereo_size))
    return validate(_merge(data, flags), model, source)


def check_args(args: argparse.Namespace) -> None:
    """Refuse what cannot or must not fly, before anything starts."""
    from missions.errors import MissionsError

    # an output found unwritable after the flight loses the flight (a file there, a typo)
    check_out_dir(args.out)
    if args.camera == "realsense":
        from missions.sources.realsense import import_pyrealsense2

        import_pyrealsense2()  # a clear MissionsError without the SDK, before anything starts
    if args.camera != "sim" and args.planner == "active":
        raise MissionsError(f"--planner active needs the simulator's forward model; with "
                            f"--camera {args.camera} use --planner fixed")
    if not (math.isfinite(args.speed) and args.speed > 0):
        raise MissionsError(f"--speed must be a positive number, got {args.speed}")
    if args.real and args.sitl:
        raise MissionsError("--real and --sitl contradict each other")
    if (args.real or args.sitl) and args.connect is None:
        raise MissionsError("--real and --sitl describe the vehicle at --connect URL")
    if args.connect is not None and not (args.real or args.sitl):
        raise MissionsError(f"refusing to fly the vehicle at {args.connect}: it may be real. "
                            "Pass --real to fly a real vehicle (after pre-flight checks) or "
                            "--sitl if it is a simulator")


#: What ``pathfinder fly`` says when it flies without the network.
NO_NETWORK = ("the shipped NLOS checkpoint {path} is not in this checkout: flying without the "
              "NLOS network (VIO, relay walls, recording and report; no person estimate). "
              "Pass --checkpoint CKPT, or train one: `pathfinder train --preset small`")


def checkpoint_path(args: argparse.Namespace) -> Path | None:
    """The NLOS checkpoint to use; None when none was asked for and the shipped one is not
    in the checkout (the flight then runs without the network); a clear error when an asked
    one is missing."""
    from missions.errors import MissionsError

    if args.checkpoint is None:
        return DEFAULT_CHECKPOINT if DEFAULT_CHECKPOINT.is_file() else None
    path = Path(args.checkpoint)
    if not path.is_file():
        raise MissionsError(f"NLOS checkpoint {path}: no such file")
    return path


def make_recorders(out_dir: Path, config: Any, floor_plan: Any = None) -> list[Any]:
    """The recorders of a flight (``missions.recording_api.Recorder``), in closing order: the
    MCAP recording, then the report (report.json, PNG plots, HTML)."""
    from missions.report import flight_recorders

    return flight_recorders(out_dir, config.recording, config.report, floor_plan)


def fly(args: argparse.Namespace, status: Any = None) -> dict[str, Any]:
    """Run one closed-loop flight as the flags say; returns the summary (report.json), with
    ``recorders_failed`` where a recorder failed during the flight."""
    check_args(args)  # first: before the imports below (seconds) and anything they start
    from flight.links import api_url
    from flight.mission import load_mission
    from flight.vehicle import connect_vehicle
    from missions.errors import MissionsError
    from missions.loop import BuiltinSitl, NoNetwork, run_flight
    from missions.preflight import run_preflight
    from missions.recording_api import RecorderSet
    from missions.report import FloorPlan
    from perception.pipeline import echo_options

    config = build_config(args)
    ckpt = checkpoint_path(args)
    estimator: Any
    if ckpt is None:
        estimator = NoNetwork()
    else:
        from perception.nlos.infer import NlosEstimator

        # read before any vehicle starts: a foreign or damaged checkpoint is refused on the
        # ground
        estimator = NlosEstimator(str(ckpt), config.pipeline.nlos.infer)
    mission = load_mission(args.mission)
    live = args.camera != "sim"
    if live and args.camera != "realsense" and config.camera.layout == "mono":
        raise MissionsError(f"--camera {args.camera}: a mono camera gives neither the stereo "
                            "pair VIO needs nor the depth the relay-wall detector needs; a "
                            "side-by-side stereo camera or video works with [camera] layout = "
                            "\"side_by_side\" in --config, or use --camera realsense")
    scenario = None
    if not live:
        from sim.scenario import load_scenario

        scenario = load_scenario(args.scenario)
        if args.seed is not None:
            scenario = scenario.with_seed(args.seed)
    out_dir = Path(args.out)
    say = status if status is not None else sys.stderr
    if ckpt is None:  # a warning even with --json or --quiet (on stderr)
        say.write(f"pathfinder fly: warning: {NO_NETWORK.format(path=DEFAULT_CHECKPOINT)}\n")
        say.flush()
    if status is not None:
        where = f"camera {args.camera}" if live else \
            f"scenario {scenario.name} (seed {scenario.seed})"
        status.write(f"pathfinder fly: {where}, mission {args.mission}, planner "
                     f"{config.planner.kind}, checkpoint {ckpt or 'none'}\n"
                     + echo_options(config.pipeline) + "\n")
        status.flush()

    sitl = vehicle = source = None
    try:
        if args.connect is None:
            sitl = BuiltinSitl(args.speed, args.instance).start()
            url = api_url(args.instance)
        else:
            url = args.connect
        vehicle = connect_vehicle(url, args.backend, timeout=30.0)
        preflight = None
        if args.real:  # before the scene or the camera is opened: refuse early
            report = run_preflight(vehicle, mission, config.preflight)
            preflight = report.as_dict()
            report.raise_if_failed()
        else:
            vehicle.wait_ready(timeout=60.0)
        floor = None
        if live:
            from missions.sources.camera import open_live_source

            source = open_live_source(args.camera, vehicle, config.camera, config.realsense)
        else:
            from missions.sources.sim import SimSource

            if status is not None:
                status.write("pathfinder fly: building the scene and its light transport...\n")
                status.flush()
            # the parent's light transport: only the active planner uses it
            source = SimSource(scenario, vehicle, config.source,
                               preload_transport=config.planner.kind == "active")
            floor = FloorPlan.from_scene(source.sim_rig.scene)
        recorder = RecorderSet(make_recorders(out_dir, config, floor))
        run_options = {"scenario": None if scenario is None else scenario.name,
                       "seed": None if scenario is None else scenario.seed,
                       "camera": args.camera, "mission": str(args.mission),
                       "checkpoint": None if ckpt is None else str(ckpt),
                       "nlos_network": "absent" if ckpt is None else "loaded",
                       "url": url, "speed": args.speed if sitl else None,
                       "real": bool(args.real), "preflight": preflight}
        summary = run_flight(vehicle, source, mission, estimator, config, recorder, status,
                             run_options)
        if recorder.failed:  # the flight went on without them: its outputs are incomplete
            summary["recorders_failed"] = recorder.failures()
        return summary
    finally:
        if vehicle is not None:
            vehicle.close()
        if sitl is not None:
            sitl.stop()
        if source is not None:
            source.close()


def json_figures(summary: dict[str, Any]) -> dict[str, Any]:
    """What ``--json`` prints: the issue's keys first, then the summary without its series,
    events and pilot log (``fly`` and ``replay`` alike)."""
    out = {k: summary.get(k) for k in JSON_KEYS}
    out.update({k: v for k, v in summary.items() if k not in ("series", "events", "pilot")})
    return out


def run(args: argparse.Namespace) -> int:
    """``pathfinder fly``."""
    status = None if (args.quiet or args.json) else sys.stderr
    summary = fly(args, status)
    if args.json:
        print(json.dumps(json_figures(summary)))
    else:
        def num(key: str, fmt: str) -> str:
            v = summary.get(key)
            return "-" if v is None else format(v, fmt)

        print(f"pathfinder fly: {summary['planner']} flight of {num('duration_s', '.1f')} s: "
              f"RMSE_x {num('rmse_x_mm', '.0f')} mm (room centre "
              f"{num('centre_rmse_x_mm', '.0f')} mm), RMSE_v {num('rmse_v_mm_s', '.0f')} "
              f"mm/s (standing still {num('still_rmse_v_mm_s', '.0f')} mm/s), real-time factor {num('realtime_factor', '.2f')}"
              + ("" if (summary.get("run") or {}).get("nlos_network") != "absent" else
                 " (no NLOS network: no person estimate)")
              + report_where(summary, Path(args.out)))
    return exit_code(summary, f"pathfinder fly: error: the flight landed, but its recording "
                              f"in {args.out} is incomplete")


def exit_code(summary: dict[str, Any], incomplete: str) -> int:
    """A run's exit status: 130 after Ctrl-C; 1 when a recorder failed on the way (saying
    ``incomplete`` and which); else 0."""
    if summary.get("interrupted"):
        return 130
    failed = summary.get("recorders_failed")
    if failed:
        print(f"{incomplete}: {'; '.join(failed)}", file=sys.stderr)
        return 1
    return 0


def report_where(summary: dict[str, Any], out: Path) -> str:
    """The end of the result line: where the report is, if one was written."""
    outputs = summary.get("outputs") or {}
    name = outputs.get("html") or outputs.get("json")
    return f"; report in {out / name}" if name else "; no report written"
