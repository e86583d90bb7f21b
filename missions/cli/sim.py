"""``pathfinder sim``: render simulated frames with ground truth, or export a view.

``sim render --scenario FILE --frames N --out DIR`` writes, atomically (a temporary folder
renamed into place, so a failure leaves nothing half-written)::

    DIR/color/NNNNNN.png   RGB, 8-bit, encoded as truth.json's static.color.sensor.encoding
    DIR/depth/NNNNNN.png   uint16 z-depth in millimetres (OpenCV camera frame), 0 = no hit
    DIR/planes/NNNNNN.png  uint16 ground-truth plane ID + 1 (0 = no plane)
    DIR/left|right/NNNNNN.png  the grey stereo pair (unless --no-stereo)
    DIR/imu.csv            t, accel xyz (m/s^2), gyro xyz (rad/s), body FLU frame
    DIR/truth.json         {"static": intrinsics, mountings, sensors, planes (normal, offset,
                            frame, size, relay)}, "frames": [{t, poses, person X and V,
                            visible plane IDs, exposures, file names}]

``sim export --scenario FILE --time T [--width W --height H] --out DIR`` writes the scene for a
path tracer (see sim/export.py). Further ``sim`` sub-commands live in modules
``missions/cli/sim_<name>.py`` listed in ``EXTENSIONS``, each exposing ``register(subparsers)``.
"""

from __future__ import annotations

import argparse
import importlib
import json
import logging
import math
import time
from pathlib import Path
from typing import Any

#: Extra ``sim`` sub-command modules ``missions.cli.sim_<name>`` (e.g. "crb").
EXTENSIONS: tuple[str, ...] = ("crb",)

log = logging.getLogger(__name__)


def register(sub: argparse._SubParsersAction) -> None:
    """Add ``sim`` with its ``render`` and ``export`` sub-commands (and any extensions)."""
    parser = sub.add_parser("sim", help="render simulated frames or export a scene",
                            description="Render simulated frames with their ground truth, or "
                                        "export one view for a path tracer.")
    cmds = parser.add_subparsers(dest="sim_command", metavar="SUBCOMMAND", required=True)

    r = cmds.add_parser("render", help="render frames (PNG) with their ground truth (JSON)")
    _scenario_args(r)
    r.add_argument("--frames", type=int, required=True, help="number of camera frames")
    r.add_argument("--out", required=True, help="output folder (replaced atomically)")
    r.add_argument("--t0", type=float, default=0.0, help="time of the first frame (s)")
    r.add_argument("--no-stereo", action="store_true", help="skip the stereo pair")
    r.set_defaults(func=run_render)

    e = cmds.add_parser("export", help="export meshes, lights, camera and the simulator's "
                                       "radiance of one view, for a path tracer")
    _scenario_args(e)
    e.add_argument("--time", type=float, required=True, help="time of the view (s)")
    e.add_argument("--width", type=int, default=None, help="image width (default: the camera's)")
    e.add_argument("--height", type=int, default=None, help="image height")
    e.add_argument("--out", required=True, help="output folder (replaced atomically)")
    e.set_defaults(func=run_export)

    for name in EXTENSIONS:
        importlib.import_module(f"missions.cli.sim_{name}").register(cmds)


def _scenario_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scenario", default="default",
                   help="scenario file (TOML/YAML) or a shipped scenario's name (default: default)")
    p.add_argument("--seed", type=int, default=None, help="override the scenario's seed")


def load(args: argparse.Namespace) -> Any:
    """The validated scenario named by ``args`` (nothing is built yet)."""
    from sim.scenario import load_scenario

    return load_scenario(args.scenario)


def build_rig(scenario: Any, args: argparse.Namespace) -> Any:
    """The scenario's SimRig (scene, light transport, person, trajectory, IMU)."""
    from sim.rig import SimRig

    return SimRig.from_scenario(scenario, seed=args.seed)


def run_render(args: argparse.Namespace) -> int:
    """``pathfinder sim render``."""
    import cv2
    import numpy as np

    from sim.errors import SimError
    from sim.export import atomic_output_dir

    if args.frames <= 0:
        raise SimError(f"--frames must be positive, got {args.frames}")
    if not math.isfinite(args.t0):
        raise SimError(f"--t0 must be a finite number of seconds, got {args.t0}")
    scenario = load(args)
    rate = scenario.camera.rate_hz
    t_end = args.t0 + (args.frames - 1) / rate
    if args.t0 < 0 or t_end > scenario.duration + 1e-9:
        raise SimError(f"{args.frames} frames from t0 = {args.t0:g} s at {rate:g} Hz end at "
                       f"{t_end:g} s, beyond the scenario's duration of "
                       f"{scenario.duration:g} s ({args.scenario}: field 'duration')")
    rig = build_rig(scenario, args)
    stereo = False if args.no_stereo else None
    start = time.perf_counter()
    with atomic_output_dir(args.out) as tmp:
        folders = ["color", "depth", "planes"] + ([] if args.no_stereo else ["left", "right"])
        for f in folders:
            (tmp / f).mkdir()
        frames, imu_rows = [], []
        for packet, truth in rig.run(args.frames, args.t0, stereo):
            name = f"{truth.index:06d}.png"
            c = packet.color
            _write_png(cv2, tmp / "color" / name, c.image[..., ::-1])
            depth_mm = np.clip(np.round(c.depth * 1000.0), 0, 65535).astype(np.uint16)
            _write_png(cv2, tmp / "depth" / name, depth_mm)
            _write_png(cv2, tmp / "planes" / name, (c.plane_ids + 1).astype(np.uint16))
            files = {"color": f"color/{name}", "depth": f"depth/{name}",
                     "planes": f"planes/{name}"}
            if packet.stereo is not None:
                _write_png(cv2, tmp / "left" / name, packet.stereo.left)
                _write_png(cv2, tmp / "right" / name, packet.stereo.right)
                files.update(left=f"left/{name}", right=f"right/{name}")
            imu_rows += [(s.t, *s.accel, *s.gyro) for s in packet.imu]
            frames.append({**truth.as_dict(), "files": files})
        doc = {"scenario": scenario.name, "scenario_file": str(args.scenario),
               "static": rig.static_truth(), "frames": frames,
               "imu_file": "imu.csv", "depth_png": "uint16 millimetres, 0 = no hit",
               "planes_png": "uint16 plane ID + 1, 0 = no plane"}
        (tmp / "truth.json").write_text(json.dumps(doc, indent=1) + "\n", encoding="utf-8")
        with open(tmp / "imu.csv", "w", encoding="utf-8") as fh:
            fh.write("t,ax,ay,az,gx,gy,gz\n")
            fh.writelines(",".join(f"{x:.9g}" for x in row) + "\n" for row in imu_rows)
    dt = time.perf_counter() - start
    print(f"wrote {args.frames} frames to {args.out} ({args.frames / dt:.1f} frames/s)")
    return 0


def _write_png(cv2: Any, path: Path, image: Any) -> None:
    if not cv2.imwrite(str(path), image):
        from sim.errors import SimError

        raise SimError(f"{path}: cannot write PNG")


def run_export(args: argparse.Namespace) -> int:
    """``pathfinder sim export``."""
    from sim.errors import SimError
    from sim.export import export_view

    scenario = load(args)
    if not 0.0 <= args.time <= scenario.duration:
        raise SimError(f"--time {args.time:g} s lies outside the scenario's duration "
                       f"[0, {scenario.duration:g}] s")
    for name in ("width", "height"):
        value = getattr(args, name)
        if value is not None and not 0 < value <= 8192:
            raise SimError(f"--{name} must be in 1..8192, got {value}")
    rig = build_rig(scenario, args)
    out = export_view(rig, args.time, args.out, args.width, args.height)
    print(f"exported the view at t = {args.time:g} s to {out}")
    return 0
