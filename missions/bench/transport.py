"""NLOS light transport: set-up time, per-frame time and the fast model's error, default scene.

Builds the default scenario's scene and its light transport (``setup_s``), walks the
scenario's person along their path and times ``LightTransport.radiance_flat`` per frame with
every relay wall treated finely (``frame_ms``, ``frame_ms_p99``: wall clock, p50 / p99;
``frame_cpu_ms``: this process's CPU time per frame, the figure to trust on a machine shared
with other jobs) and with only the door wall's relay pieces (``frame_ms_door_wall``: the
default mission's view). ``approx_rel_error``: the fast model's relay-texel perturbation
against the reference model (the same physics by ray casting at every relay sample),
``|fast - ref| / |ref|`` over the relay texels, mean over poses (and the max).
``nlos_signal_relative``: mean |with - without| / mean background over every relay texel,
for a person (mid-grey, standing) mid-room and 0.6 m behind the opening; ``positions`` adds
the wall facing the hidden space and the three strongest relay walls, fast and reference. ``--cold-compile`` also measures the numba
compile time from an empty cache (a subprocess with its own cache folder).
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``pathfinder bench transport``."""
    parser.add_argument("--scenario", default="default", help="scenario name or file")
    parser.add_argument("--frames", type=int, default=60, help="timed frames")
    parser.add_argument("--reference-frames", type=int, default=5,
                        help="poses compared with the reference model")
    parser.add_argument("--cold-compile", action="store_true",
                        help="also time numba's compilation from an empty cache")


def _standing(scene, xy, yaw: float, seed: int = 11):
    """A walking person of sim/person.py held at ``xy`` mid-stride."""
    import numpy as np

    from sim.person import Person, PersonOptions

    class _Still:
        speed = 1.0

        def kinematics(self, t):
            t = np.atleast_1d(np.asarray(t, float))
            n = t.shape[0]
            return (np.broadcast_to(np.asarray(xy, float), (n, 2)).copy(), np.zeros((n, 2)),
                    np.full(n, 0.35), np.full(n, 1.0), np.full(n, yaw))

    person = Person(_Still(), PersonOptions(), np.random.default_rng(seed))
    person.albedo = np.array([0.5, 0.5, 0.5])
    return person.pose(0.0)


def _cold_compile_s() -> float:
    """Seconds to build and run a small transport in a fresh process with an empty numba
    cache, minus the same with the cache filled."""
    code = ("from sim.reference import corridor_and_room, standing_person, COARSE as FAST;"
            "from sim.transport import LightTransport, TransportOptions;"
            "lt = LightTransport(corridor_and_room(), TransportOptions(**FAST));"
            "lt.radiance_flat(standing_person(2.0, 6.0));"
            "lt.radiance_flat(standing_person(2.0, 6.0), reference=True)")
    root = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    with tempfile.TemporaryDirectory() as cache:
        env = dict(os.environ, NUMBA_CACHE_DIR=cache)
        out = []
        for _ in range(2):
            t0 = time.perf_counter()
            subprocess.run([sys.executable, "-c", code], cwd=root, env=env, check=True)
            out.append(time.perf_counter() - t0)
    return out[0] - out[1]


def run(args: argparse.Namespace) -> dict:
    """Measure the transport on the scenario's scene."""
    import numpy as np

    from sim import world
    from sim.errors import SimError
    from sim.paths import make_path
    from sim.person import Person
    from sim.scenario import load_scenario
    from sim.transport import LightTransport

    for flag, value in (("--frames", args.frames), ("--reference-frames", args.reference_frames)):
        if value < 1:  # medians and maxima of no frames
            raise SimError(f"{flag} must be at least 1, got {value}")
    sc = load_scenario(args.scenario)
    scene = world.build_scene(sc)
    path = make_path(scene, sc.path, world.rng_for(sc.seed, world.STREAM_PATH))
    person = Person(path, sc.person, world.rng_for(sc.seed, world.STREAM_PERSON))
    t0, c0 = time.perf_counter(), time.process_time()
    lt = LightTransport(scene, sc.transport)
    setup_s, setup_cpu = time.perf_counter() - t0, time.process_time() - c0
    times = np.linspace(0.0, sc.duration, args.frames, endpoint=False)
    poses = [person.pose(float(t)) for t in times]
    lt.radiance_flat(poses[0])                                   # compile / warm up
    lt.radiance_flat(poses[0], reference=True)
    wall, cpu = [], []
    for p in poses:
        t0, c0 = time.perf_counter(), time.process_time()
        lt.radiance_flat(p)
        wall.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    hs, cs = scene.hidden_space, scene.camera_space
    gap = hs.centre - cs.centre
    towards = np.where(np.abs(gap) == np.abs(gap).max(), np.sign(gap), 0.0)
    door_box = scene.openings[0] if scene.openings else hs
    # The door wall's relay pieces (the default mission's view): facing the camera space,
    # in the plane of the opening.
    door = [r.name for r in scene.rects if r.relay and r.normal @ towards < -0.9
            and abs((r.origin - door_box.centre) @ towards) < 0.3]
    wall_door = []
    for p in poses:
        t0 = time.perf_counter()
        lt.radiance_flat(p, door)
        wall_door.append(time.perf_counter() - t0)
    bg = lt.background_flat
    relay = np.concatenate([np.arange(lt.texel_offset[k], lt.texel_offset[k + 1])
                            for k in lt.relay_rects])
    errors, ref_ms = [], []
    for p in poses[:: max(1, len(poses) // max(args.reference_frames, 1))][
            :args.reference_frames]:
        fast = lt.radiance_flat(p)[relay] - bg[relay]
        t0 = time.perf_counter()
        ref = lt.radiance_flat(p, reference=True)[relay] - bg[relay]
        ref_ms.append(1e3 * (time.perf_counter() - t0))
        errors.append(float(np.linalg.norm(fast - ref) / max(np.linalg.norm(ref), 1e-30)))
    # The relay wall that faces the doorway (the largest relay rect whose normal points at
    # the hidden space).
    facing = max((k for k in lt.relay_rects if scene.rects[k].normal @ towards > 0.9),
                 key=lambda k: scene.rects[k].area, default=lt.relay_rects[0])
    axis = int(np.argmax(np.abs(towards)))
    positions = {}
    walls = {k: np.arange(lt.texel_offset[k], lt.texel_offset[k + 1]) for k in lt.relay_rects}
    for label, xy in (("mid-room", hs.centre[:2].copy()), ("behind the doorway", None)):
        if xy is None:  # 0.6 m behind the opening's centre
            xy = door_box.centre[:2].copy()
            xy[axis] = hs.lo[axis] + 0.6 if towards[axis] > 0 else hs.hi[axis] - 0.6
        pose = _standing(scene, xy, float(np.arctan2(towards[1], towards[0])))
        out = {}
        for name, reference in (("fast", False), ("reference", True)):
            d = lt.radiance_flat(pose, reference=reference) - bg
            per = {scene.rects[k].name: float(np.abs(d[t]).mean() / bg[t].mean())
                   for k, t in walls.items()}
            out[name] = {"all_relay": float(np.abs(d[relay]).mean() / bg[relay].mean()),
                         "facing_wall": per[scene.rects[facing].name],
                         "strongest_walls": dict(sorted(per.items(), key=lambda kv: -kv[1])[:3])}
        positions[label] = {"xy": [float(v) for v in xy], **out}
    result = {
        "scenario": sc.name,
        "setup_s": round(setup_s, 2),
        "setup_cpu_s": round(setup_cpu, 2),
        "setup_parts_s": {k: round(v, 2) for k, v in lt.timings.items()},
        "frame_ms": round(1e3 * float(np.median(wall)), 2),
        "frame_ms_p99": round(1e3 * float(np.percentile(wall, 99)), 2),
        "frame_cpu_ms": round(1e3 * float(np.median(cpu)), 2),
        "frame_ms_door_wall": round(1e3 * float(np.median(wall_door)), 2),
        "reference_frame_ms": round(float(np.median(ref_ms)), 1),
        "approx_rel_error": round(float(np.mean(errors)), 4),
        "approx_rel_error_max": round(float(np.max(errors)), 4),
        "texels": int(lt.n_texels),
        "relay_walls": len(lt.relay_rects),
        "relay_texels": len(relay),
        "patches": len(lt.patches),
        "perturbation_patches": len(lt.coarse),
        "elements": len(lt._frame(poses[0]).el),
        "facing_wall": scene.rects[facing].name,
        "nlos_signal_relative": {k: v["fast"]["all_relay"] for k, v in positions.items()},
        "positions": positions,
        "threads_note": "per-frame kernels are serial; timings on a shared machine vary",
    }
    if args.cold_compile:
        result["numba_cold_compile_s"] = round(_cold_compile_s(), 1)
    return result
