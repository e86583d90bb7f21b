"""``pathfinder replay FILE``: perception on a recording, writing the same report as a flight.

FILE is a PathFinder recording (``flight.mcap``, or the ``.part`` a killed run left), any MCAP
file with ROS 2 messages, or a ROS 1 ``.bag`` / rosbag2 directory (the ``rosbags`` package:
``pip install -e '.[ros]'``). The camera steps go through the same closed loop as a flight
(``missions.loop.ClosedLoop``) with the recording in place of the vehicle, so report.json has
the same keys (``rmse_x_mm`` ... when the file holds the truth), and the plots and HTML page
are the same.

- ``--topics FILE`` (TOML/YAML: a ``[topics]`` table of ``missions.recording.RecordingTopics``
  names and the other ``missions.sources.replay.ReplayOptions``) or ``--topic KEY=NAME``
  (repeatable) name the topics of a foreign bag;
- the pipeline's options are the recording's own (a PathFinder recording stores them), else
  the defaults; ``--config FILE`` (a ``[pipeline]`` section) and ``--pose``/``--planes``
  override them;
- ``--checkpoint`` defaults to the recording's checkpoint if it exists, else the shipped one,
  else -- as ``pathfinder fly`` -- perception runs without the network (a warning; no person
  estimate);
- ``--record`` also writes the replay's own recording (``replay.mcap``) to ``--out``.
"""

from __future__ import annotations

import argparse
import ast
import json
import sys
from pathlib import Path
from typing import Any


def register(sub: argparse._SubParsersAction) -> None:
    """Add ``replay``."""
    p = sub.add_parser("replay", help="run perception on an MCAP recording or a ROS bag and "
                                      "write the report",
                       description=(__doc__ or "").split("\n\n")[1])
    p.add_argument("file", help="recording: .mcap, a ROS 1 .bag, a rosbag2 directory or .db3")
    p.add_argument("--topics", metavar="FILE", default=None,
                   help="TOML/YAML with a [topics] table (and other replay options)")
    p.add_argument("--topic", metavar="KEY=NAME", action="append", default=[],
                   help="one topic name, e.g. imu=/camera/imu (repeatable)")
    p.add_argument("--checkpoint", default=None, help="NLOS-Patch checkpoint")
    p.add_argument("--config", default=None, metavar="FILE",
                   help="options file with a [pipeline] section")
    p.add_argument("--pose", choices=("vio", "truth"), default=None,
                   help="poses for perception: vio or the recorded true pose (ablation)")
    p.add_argument("--planes", choices=("oracle", "ransac"), default=None,
                   help="relay walls: the recorded simulator planes (oracle) or RANSAC")
    p.add_argument("--start", type=float, default=None, help="first run-clock second")
    p.add_argument("--duration", type=float, default=None, help="seconds to replay")
    p.add_argument("--out", default="out/replay", help="output directory (default out/replay)")
    p.add_argument("--record", action="store_true", help="also write replay.mcap")
    p.add_argument("--json", action="store_true", help="print the figures as one JSON object")
    p.add_argument("--quiet", action="store_true", help="no status line")
    p.set_defaults(func=run)


def replay_options(args: argparse.Namespace) -> Any:
    """The replay options: defaults, then ``--topics``, then ``--topic``/``--start``/..."""
    import pydantic

    from missions.errors import MissionsError
    from missions.recording import RecordingTopics
    from missions.sources.replay import ReplayOptions
    from perception.config import read_mapping
    from perception.errors import ConfigError

    data: dict[str, Any] = {}
    source = "defaults"
    if args.topics:
        data = read_mapping(args.topics)
        source = args.topics
    topics = data.get("topics") or {}
    if not isinstance(topics, dict):
        raise ConfigError(f"{source}: field 'topics': must be a table of topic names "
                          f"(KEY = \"/name\"), got {topics!r}")
    topics = dict(topics)
    # the option that set each field: its errors name the option, not the file
    flags: dict[tuple[str, ...], str] = {}
    for item in args.topic:
        key, sep, name = item.partition("=")
        if not sep or not name:
            raise MissionsError(f"--topic must be KEY=NAME, got {item!r}")
        if key not in RecordingTopics.model_fields:
            raise MissionsError(f"--topic {key}: unknown topic key (one of "
                                f"{', '.join(RecordingTopics.model_fields)})")
        topics[key] = name
        flags[("topics", key)] = f"--topic {item}"
    if topics:
        data["topics"] = topics
    if args.start is not None:
        data["start_s"] = args.start
        flags[("start_s",)] = f"--start {args.start:g}"
    if args.duration is not None:
        data["duration_s"] = args.duration
        flags[("duration_s",)] = f"--duration {args.duration:g}"
    try:
        return ReplayOptions.model_validate(data)
    except pydantic.ValidationError as err:
        lines = []
        for e in err.errors():
            loc = tuple(str(p) for p in e["loc"])
            flag = flags.get(loc[:2]) or flags.get(loc[:1])
            lines.append(f"{flag}: {e['msg']}" if flag else
                         f"{source}: field '{'.'.join(loc) or '(top level)'}': {e['msg']}")
        raise ConfigError("\n".join(lines)) from None


def parse_echo(text: str) -> dict[str, Any]:
    """The nested options of ``perception.pipeline.echo_options`` text (``a.b = repr``)."""
    out: dict[str, Any] = {}
    for line in text.splitlines():
        key, sep, value = line.partition(" = ")
        if not sep:
            continue
        node = out
        *parents, leaf = key.strip().split(".")
        for p in parents:
            node = node.setdefault(p, {})
        node[leaf] = ast.literal_eval(value.strip())
    return out


def _config_file_model() -> Any:
    import pydantic

    from perception.config import Options

    class ReplayConfig(Options):
        """A ``pathfinder replay --config`` file: one ``[pipeline]`` section
        (``perception.pipeline.PipelineOptions``, checked once merged with the recording's)."""

        pipeline: dict[str, Any] = pydantic.Field(default_factory=dict)

    return ReplayConfig


def pipeline_options(args: argparse.Namespace, recorded: dict[str, Any]) -> Any:
    """The pipeline's options: the recording's, then ``--config``, then the flags."""
    import logging

    from perception.config import read_mapping, validate
    from perception.errors import ConfigError
    from perception.pipeline import PipelineOptions

    ReplayConfig = _config_file_model()
    data: dict[str, Any] = {}
    text = (recorded.get("options") or {}).get("pipeline")
    if isinstance(text, str):
        try:
            data = parse_echo(text)
            validate(data, PipelineOptions, "the recording's pipeline options")
        except (ValueError, SyntaxError, ConfigError) as err:
            logging.getLogger(__name__).warning("the recording's pipeline options are not "
                                                "usable (%s); using the defaults", err)
            data = {}
    source = "the recording's pipeline options"
    if args.config:
        # only [pipeline]: any other section (a typo, or one of fly's) would do nothing here
        try:
            over = validate(read_mapping(args.config), ReplayConfig, args.config).pipeline
        except ConfigError as err:
            raise ConfigError(f"{err} (a replay --config file has one section: [pipeline])"
                              ) from None
        data = _merge(data, over)
        source = args.config
    if args.pose is not None:
        data["pose_source"] = args.pose
    if args.planes is not None:
        data.setdefault("planes", {}).setdefault("detector", {})["kind"] = args.planes
    return validate(data, PipelineOptions, source)


def _merge(base: dict, over: dict) -> dict:
    out = dict(base)
    for k, v in over.items():
        out[k] = _merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def checkpoint_path(args: argparse.Namespace, recorded: dict[str, Any]) -> Path | None:
    """The checkpoint: the flag, else the recording's (if it exists), else the shipped one,
    else None (no network)."""
    from missions.cli.fly import DEFAULT_CHECKPOINT
    from missions.errors import MissionsError

    if args.checkpoint:
        path = Path(args.checkpoint)
        if not path.is_file():
            raise MissionsError(f"NLOS checkpoint {path}: no such file")
        return path
    rec = (recorded.get("options") or {}).get("checkpoint")
    if rec and Path(rec).is_file():
        return Path(rec)
    if DEFAULT_CHECKPOINT.is_file():
        return DEFAULT_CHECKPOINT
    return None


def replay(args: argparse.Namespace, status: Any = None) -> dict[str, Any]:
    """Replay one file as the flags say; returns the summary (report.json)."""
    from missions.cli.fly import DEFAULT_CHECKPOINT
    from missions.loop import ClosedLoop, LoopOptions, NoNetwork
    from missions.outputs import check_out_dir
    from missions.recording import McapRecorder, RecordingOptions
    from missions.recording_api import RecorderSet
    from missions.report import FloorPlan, ReportRecorder
    from missions.sources.replay import ReplayClock, ReplayPilot, ReplaySource
    from perception.pipeline import PerceptionPipeline

    out_dir = Path(args.out)
    check_out_dir(out_dir)  # before any work: the report could not be written at the end
    options = replay_options(args)
    source = ReplaySource(args.file, options)
    try:
        recorded = source.recorded
        popts = pipeline_options(args, recorded)
        ckpt = checkpoint_path(args, recorded)
        if ckpt is None:
            say = status if status is not None else sys.stderr
            say.write("pathfinder replay: warning: no NLOS checkpoint (neither --checkpoint, "
                      f"the recording's, nor the shipped {DEFAULT_CHECKPOINT}): replaying "
                      "without the network (VIO, relay walls and report; no person "
                      "estimate)\n")
            say.flush()
        if status is not None:
            status.write(f"pathfinder replay: {args.file}: {source.steps} camera steps "
                         f"({source.time_of(0):.2f}-{source.time_of(source.steps - 1):.2f} s)"
                         f", checkpoint {ckpt}\n")
            status.flush()
        if ckpt is None:
            pipeline = PerceptionPipeline(source.rig, NoNetwork(), popts,
                                          initial_pose=source.initial_pose)
        else:
            pipeline = PerceptionPipeline.from_checkpoint(source.rig, str(ckpt), popts,
                                                          initial_pose=source.initial_pose)
        pipeline.warm_up()
        fp = recorded.get("floor_plan")
        floor = FloorPlan.from_dict(fp) if fp else None
        recorders: list[Any] = []
        if args.record:
            recorders.append(McapRecorder(out_dir, RecordingOptions(file_name="replay.mcap"),
                                          fp))
        recorders.append(ReportRecorder(out_dir, floor_plan=floor))
        run_options = {"replay": str(args.file), "checkpoint": None if ckpt is None else str(ckpt),
                       "nlos_network": "absent" if ckpt is None else "loaded",
                       "recorded": {k: (recorded.get("options") or {}).get(k)
                                    for k in ("scenario", "seed", "mission")}}
        recorder = RecorderSet(recorders)
        loop = ClosedLoop(ReplayClock(source), source, pipeline, ReplayPilot(source),
                          recorder,
                          # every recorded step, none dropped or decimated: a replay is
                          # never behind, it only runs as fast as perception does
                          LoopOptions(ground_s=0.0, vision_odometry=False, decimate=False,
                                      flight_timeout_s=1e12, max_lag_frames=1_000_000),
                          status, run_options, source.initial_pose)
        summary = loop.run()
        summary["replay"] = {"file": str(args.file), "steps": source.steps,
                             "recorded_planner": recorded.get("planner")}
        if recorder.failed:  # the replay went on without them: its outputs are incomplete
            summary["recorders_failed"] = recorder.failures()
        # report.json again: the loop's summary has the replay's keys only now
        from missions.report import write_report_json

        write_report_json(out_dir, summary)
        return summary
    finally:
        source.close()


def run(args: argparse.Namespace) -> int:
    """``pathfinder replay``."""
    from missions.cli.fly import exit_code, json_figures

    status = None if (args.quiet or args.json) else sys.stderr
    summary = replay(args, status)
    if args.json:
        print(json.dumps(json_figures(summary)))
    else:
        print(f"pathfinder replay: {summary['estimation_steps']} estimation steps over "
              f"{summary['duration_s']:.1f} s: RMSE {summary['rmse_x_mm']} mm (room centre "
              f"{summary['centre_rmse_x_mm']} mm); report in "
              f"{Path(args.out) / 'report.json'}")
    return exit_code(summary, f"pathfinder replay: error: the outputs in {args.out} are "
                              "incomplete")
