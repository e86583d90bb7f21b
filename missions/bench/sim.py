"""Simulator speed and NLOS signal: full colour frames per second and the person's effect.

``frames_per_s``: full frames (light transport + RGB + depth + plane masks + sensor noise) of
the colour camera at ``width`` x ``height`` (default 256 x 256) along the scenario's camera
trajectory, after a warm-up (JIT compilation, first exposure); the stereo pair is off, as in
the paper's data sets. ``cpu_s_per_frame`` is the process CPU time per frame (all threads), so
a contended machine can be told apart, split into the light transport's per-frame call and the
rest (visibility, radiance gathering, sensor). The one-off cost of the light transport's
precomputation is reported as ``setup_s``.

``nlos_signal_relative``: over the same frames, ``mean |L_with - L_without| / mean L_without``
of the noise-free linear radiance over the visible relay-wall pixels (pooled over frames).
Relay walls are the vertical surfaces seen from the flight space (sim/world.py), so in a
scene with one they include the hidden room's walls seen through the opening, where the
person's effect is large, besides the hall's walls, which see the person only through the
opening; the same figure per group is ``nlos_signal_relative_hidden`` (relay rects of the
hidden space) and ``nlos_signal_relative_camera`` (the others), each with its pixel count.
``person_pixels`` counts pixels showing the person (0 when they stay hidden).

``--camera X Y Z YAW`` holds the body at one pose (yaw in degrees from +x, counter-clockwise)
instead of the trajectory, and ``--person-at X Y [HEADING]`` makes the person stand at one
floor position (heading in degrees), e.g. mid-room or just behind the opening.
"""

from __future__ import annotations

import argparse
import math
import os
import time
from typing import Any


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``pathfinder bench sim``."""
    parser.add_argument("--scenario", default="default",
                        help="scenario file or shipped name (default: default)")
    parser.add_argument("--frames", type=int, default=40, help="timed frames (default 40)")
    parser.add_argument("--warmup", type=int, default=3, help="untimed frames first")
    parser.add_argument("--width", type=int, default=256, help="colour image width")
    parser.add_argument("--height", type=int, default=256, help="colour image height")
    parser.add_argument("--seed", type=int, default=None, help="override the scenario's seed")
    parser.add_argument("--camera", type=float, nargs=4, metavar=("X", "Y", "Z", "YAW"),
                        default=None, help="hold the body at this pose (world m, yaw in deg "
                        "from +x) instead of the scenario's trajectory")
    parser.add_argument("--person-at", type=float, nargs="+", metavar="X_Y_HEADING",
                        default=None, help="the person stands at floor position X Y "
                        "(optional heading in deg) instead of walking")


def _signal(diff: float, base: float) -> float:
    return diff / base if base > 0 else 0.0


def run(args: argparse.Namespace) -> dict[str, Any]:
    """Measure; return the figures as one JSON-able dict."""
    import numpy as np

    from perception.geometry import se3, yaw_pitch_roll_to_rot
    from sim import world
    from sim.errors import SimError
    from sim.paths import standing_path
    from sim.person import Person
    from sim.rig import SimRig
    from sim.scenario import load_scenario
    from sim.trajectory import StaticPose

    if args.frames <= 0 or args.warmup < 0:
        raise SimError("--frames must be positive and --warmup not negative")
    for name in ("width", "height"):
        value = getattr(args, name)
        if not 0 < value <= 8192:  # the camera's limits; model_copy would not check them
            raise SimError(f"--{name} must be in 1..8192, got {value}")
    if args.person_at is not None and len(args.person_at) not in (2, 3):
        raise SimError("--person-at takes X Y and an optional heading (deg)")
    scenario = load_scenario(args.scenario)
    camera = scenario.camera.model_copy(update={
        "color": scenario.camera.color.model_copy(update={"width": args.width,
                                                          "height": args.height})})
    scenario = scenario.model_copy(update={"camera": camera})
    pose_source = None
    if args.camera is not None:
        x, y, z, yaw = args.camera
        if not scenario.world.camera_space.box().contains(np.array([[x, y, z]]))[0]:
            raise SimError(f"--camera {args.camera[:3]} is outside the camera space")
        pose_source = StaticPose(se3(yaw_pitch_roll_to_rot(math.radians(yaw)), [x, y, z]))
    if args.person_at is not None:
        xy = args.person_at[:2]
        if not scenario.world.hidden_space.box().contains(np.array([xy]), 0.2)[0]:
            raise SimError(f"--person-at {xy} is not inside the hidden space (0.2 m margin)")
    start = time.perf_counter()
    rig = SimRig.from_scenario(scenario, seed=args.seed, pose_source=pose_source)
    setup = time.perf_counter() - start
    if args.person_at is not None:
        xy = args.person_at[:2]
        heading = math.radians(args.person_at[2]) if len(args.person_at) == 3 else 0.0
        rig.person = Person(standing_path(xy, heading), scenario.person,
                            world.rng_for(rig.seed, world.STREAM_PERSON))
    span = rig.frame_time(args.warmup + args.frames - 1)
    if span > scenario.duration:
        raise SimError(f"{args.warmup + args.frames} frames need {span:g} s of trajectory; "
                       f"the scenario lasts {scenario.duration:g} s")

    rig.reset()
    for k in range(args.warmup):
        rig.packet(k, stereo=False)
    # CPU time spent in the light transport's per-frame call, to split the frame's cost
    transport_cpu = [0.0]
    textures, flat_textures = rig.textures, rig.flat_textures

    def timed(call: Any) -> Any:
        def wrapped(*a: Any, **kw: Any) -> Any:
            c = time.process_time()
            out = call(*a, **kw)
            transport_cpu[0] += time.process_time() - c
            return out
        return wrapped

    rig.textures = timed(textures)  # type: ignore[method-assign]
    rig.flat_textures = timed(flat_textures)  # type: ignore[method-assign]
    wall, cpu = time.perf_counter(), time.process_time()
    for k in range(args.warmup, args.warmup + args.frames):
        rig.packet(k, stereo=False)
    wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
    rig.textures, rig.flat_textures = textures, flat_textures  # type: ignore[method-assign]

    rects = rig.scene.rects
    relay = np.array([r.relay for r in rects] + [False, False])
    hidden = np.array([r.relay and r.region == "hidden" for r in rects] + [False, False])
    diff = np.zeros(2)  # [hidden relays, the others]
    base = np.zeros(2)
    pixels = np.zeros(2, np.int64)
    person_pixels = 0
    for k in range(args.warmup, args.warmup + args.frames):
        t = rig.frame_time(k)
        with_p = rig.view(t, "color", with_person=True)
        without = rig.view(t, "color", with_person=False)
        both = relay[with_p.visibility.ids] & relay[without.visibility.ids]
        in_hidden = hidden[without.visibility.ids]
        d = np.abs(with_p.radiance - without.radiance)
        for g, m in enumerate((both & in_hidden, both & ~in_hidden)):
            diff[g] += float(d[m].sum())
            base[g] += float(without.radiance[m].sum())
            pixels[g] += int(m.sum())
        person_pixels += int(np.sum(with_p.visibility.ids == rig.renderer.person_id))
    n = args.frames
    return {
        "frames_per_s": n / wall,
        "cpu_s_per_frame": cpu / n,
        "transport_cpu_s_per_frame": transport_cpu[0] / n,
        "render_cpu_s_per_frame": (cpu - transport_cpu[0]) / n,
        "width": args.width,
        "height": args.height,
        "nlos_signal_relative": _signal(diff.sum(), base.sum()),
        "nlos_signal_relative_hidden": _signal(diff[0], base[0]),
        "nlos_signal_relative_camera": _signal(diff[1], base[1]),
        "relay_pixels_per_frame": float(pixels.sum()) / n,
        "hidden_relay_pixels_per_frame": float(pixels[0]) / n,
        "camera_relay_pixels_per_frame": float(pixels[1]) / n,
        "person_pixels": person_pixels,
        "frames": n,
        "scenario": scenario.name,
        "seed": rig.seed,
        "setup_s": setup,
        "cores": len(os.sched_getaffinity(0)),
    }
