"""``pathfinder demo --out DIR``: a rendered demo of a hidden person in the default occluded room.

Until the closed loop exists, this is the README's main job. The drone hovers in the hall (the
camera space) and watches one relay wall while the person walks their random path through the
hidden room behind the doorway. Written atomically to DIR:

- ``frames/frame_NNN.png``: the camera's 8-bit colour frames (sensor noise included);
- ``difference/diff_NNN.png``: the person's effect, ``(L_with - L_without) / L_without`` of the
  noise-free linear radiance, colour-mapped on one symmetric scale for all frames (blue: the
  person darkens the surface, red: brightens it), the scale written on each image;
- ``montage.png``: frames next to their difference images;
- ``floorplan.png``: top-down plan: walls (relay walls in red), furniture, lights, the person's
  path and positions at the frame times, the camera and its field of view;
- ``summary.json`` / ``summary.md``: scenario, camera view, per-frame person position and NLOS
  signal, and how the signal compares with the 8-bit noise floor.

The view: unless ``--camera`` is given, each relay wall of the camera space is tried from
``--distance`` m in front of its centre (inside the hall, clear of obstacles), scoring the
noise-free relative signal at a few of the person's positions on a small image; the best wall
that does not see the person directly wins. The relay walls of the default hall see the hidden
room only through its 1 m doorway, so expect a small signal (a few 1e-4 of the background).
"""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path
from typing import Any


def register(sub: argparse._SubParsersAction) -> None:
    """Add the ``demo`` command."""
    p = sub.add_parser("demo", help="render a demo of a hidden person in the default room",
                       description="Render a hidden person walking behind a doorway, as the "
                                   "drone's camera sees it: frames, difference images, a "
                                   "floor plan and a summary.")
    p.add_argument("--out", default="out/demo", help="output folder (replaced atomically)")
    p.add_argument("--scenario", default="default", help="scenario file or shipped name")
    p.add_argument("--seed", type=int, default=None, help="override the scenario's seed")
    p.add_argument("--frames", type=int, default=8, help="frames to write (default 8)")
    p.add_argument("--camera", type=float, nargs=4, metavar=("X", "Y", "Z", "YAW_DEG"),
                   default=None, help="fixed camera pose (world ENU, yaw from +x, CCW)")
    p.add_argument("--distance", type=float, default=3.0,
                   help="distance of the automatic view from its relay wall (m)")
    p.set_defaults(func=run_demo)


def run_demo(args: argparse.Namespace) -> int:
    """``pathfinder demo``."""
    import numpy as np

    from perception.geometry import se3, yaw_pitch_roll_to_rot
    from sim.errors import SimError
    from sim.export import atomic_output_dir
    from sim.rig import SimRig
    from sim.scenario import load_scenario
    from sim.trajectory import StaticPose

    if not 1 <= args.frames <= 200:
        raise SimError(f"--frames must be in 1..200, got {args.frames}")
    if args.camera is not None and not all(math.isfinite(v) for v in args.camera):
        raise SimError(f"--camera X Y Z YAW_DEG must be finite numbers, got "
                       f"{' '.join(f'{v:g}' for v in args.camera)}")
    if not (math.isfinite(args.distance) and args.distance > 0):
        raise SimError(f"--distance must be a finite number > 0 (m), got {args.distance}")
    start = time.perf_counter()
    scenario = load_scenario(args.scenario)
    rig = SimRig.from_scenario(scenario, seed=args.seed, pose_source=StaticPose(np.eye(4)))
    duration = float(scenario.duration)
    # the frames: evenly over the walk, on the camera clock
    last = math.floor(duration * rig.camera_options.rate_hz)
    indices = np.unique(np.linspace(0, last, args.frames).round().astype(int))
    times = [rig.frame_time(int(k)) for k in indices]

    if args.camera is not None:
        x, y, z, yaw = args.camera
        pose = se3(yaw_pitch_roll_to_rot(math.radians(yaw)), [x, y, z])
        if not rig.scene.camera_space.contains(np.array([[x, y, z]]))[0]:
            raise SimError(f"--camera ({x:g}, {y:g}, {z:g}) is outside the camera space")
        wall, scores = "(given)", {}
    else:
        pose, wall, scores = choose_view(rig, times, args.distance)
    rig.pose_source = StaticPose(pose)

    rig.reset()
    relay = np.array([r.relay for r in rig.scene.rects] + [False, False])
    records, frames, diffs = [], [], []
    for k, t in zip(indices, times):
        packet, truth = rig.packet(int(k), stereo=False)
        with_p = rig.view(t, "color", with_person=True)
        without = rig.view(t, "color", with_person=False)
        rel = (with_p.radiance - without.radiance) / np.maximum(without.radiance, 1e-9)
        m = relay[with_p.visibility.ids]
        signal = (float(np.abs(with_p.radiance - without.radiance)[m].mean()
                        / without.radiance[m].mean()) if m.any() else 0.0)
        frames.append(packet.color.image)
        diffs.append(rel.mean(axis=-1))
        records.append({"index": int(k), "t": t,
                        "person_position": [float(v) for v in truth.person_position],
                        "person_velocity": [float(v) for v in truth.person_velocity],
                        "person_pixels": int(np.sum(with_p.visibility.ids
                                                    == rig.renderer.person_id)),
                        "nlos_signal_relative": signal})
    best = int(np.argmax([r["nlos_signal_relative"] for r in records]))
    noise = noise_floor(rig, times[best], relay)
    path = np.array([rig.person.pose(t).position for t in np.linspace(0, duration, 200)])
    summary = {
        "scenario": scenario.name, "seed": rig.seed, "duration_s": duration,
        "camera": {"world_from_camera": rig.camera_poses(0.0)["color"].tolist(),
                   "intrinsics": rig.color_camera.as_dict(), "relay_wall": wall,
                   "candidates": scores},
        "frames": records,
        "nlos_signal_relative_max": max(r["nlos_signal_relative"] for r in records),
        "nlos_signal_relative_mean": float(np.mean([r["nlos_signal_relative"]
                                                    for r in records])),
        "noise_floor": noise,
        "exposure_s": rig.color_sensor.exposure_s,
    }
    scale = float(np.percentile(np.abs(np.stack(diffs)), 99.5)) or 1e-6
    with atomic_output_dir(args.out) as tmp:
        write_images(tmp, frames, diffs, scale, records)
        write_floorplan(tmp / "floorplan.png", rig, path, records, wall)
        summary["difference_scale"] = scale
        summary["elapsed_s"] = time.perf_counter() - start
        (tmp / "summary.json").write_text(json.dumps(summary, indent=1) + "\n",
                                          encoding="utf-8")
        (tmp / "summary.md").write_text(summary_markdown(summary), encoding="utf-8")
    print(f"wrote the demo to {args.out}: {len(records)} frames, NLOS signal up to "
          f"{summary['nlos_signal_relative_max']:.2e} of the relay wall's radiance "
          f"(view: {wall})")
    return 0


def choose_view(rig: Any, times: list[float], distance: float
                ) -> tuple[Any, str, dict[str, float]]:
    """The hover pose facing the relay wall that shows the largest person effect."""
    import numpy as np

    from sim.errors import SimError
    from sim.trajectory import StaticPose

    probe = times[:: max(1, len(times) // 3)][:3]
    scene = rig.scene
    names = [x.name for x in scene.rects]
    scores: dict[str, float] = {}
    best: tuple[float, Any, str] | None = None
    for r in scene.relay_walls():
        if r.area < 1.0:
            continue
        k = names.index(r.name)
        pose = _best_standpoint(rig, r, k, distance)
        if pose is None:
            continue
        rig.pose_source = StaticPose(pose)
        score, seen = 0.0, False
        for t in probe:
            w = rig.view(t, "color", with_person=True, resolution=(64, 64))
            wo = rig.view(t, "color", with_person=False, resolution=(64, 64))
            seen |= bool(np.any(w.visibility.ids == rig.renderer.person_id))
            m = w.visibility.ids == k
            if m.any():
                score += float(np.abs(w.radiance - wo.radiance)[m].mean()
                               / wo.radiance[m].mean()) / len(probe)
        if seen:
            continue  # a demo of a *hidden* person
        scores[r.name] = score
        if best is None or score > best[0]:
            best = (score, pose, r.name)
    if best is None:
        raise SimError("no relay wall can be watched from the flight space without seeing "
                       "the person; give a view with --camera")
    return best[1], best[2], scores


def _standpoints(scene: Any, wall: Any, distance: float) -> list[Any]:
    """Candidate camera positions: in front of the wall, and a grid over the flight space.

    Walls of the hidden room are seen through the opening, so their own "in front" lies in the
    hidden room; the grid over the flight space (where the drone may fly) covers those.
    """
    import numpy as np

    space = scene.flight_space or scene.camera_space
    z = min(max(1.4, space.lo[2] + 0.5), space.hi[2] - 0.5)
    front = wall.centre + distance * wall.normal
    front[2] = z
    xs = np.linspace(space.lo[0] + 0.3, space.hi[0] - 0.3, 4)
    ys = np.linspace(space.lo[1] + 0.3, space.hi[1] - 0.3, 4)
    grid = [np.array([x, y, z]) for x in xs for y in ys]
    return [p for p in [front, *grid]
            if space.contains(p[None], 0.3)[0]
            and not any(b.contains(p[None], -0.3)[0] for b in scene.obstacles)]


def _best_standpoint(rig: Any, wall: Any, index: int, distance: float) -> Any:
    """The pose facing ``wall`` from the standpoint where it fills most of a small image."""
    import numpy as np

    from perception.geometry import se3, yaw_pitch_roll_to_rot
    from sim.trajectory import StaticPose

    best, best_cover = None, 0.02  # at least 2 % of the image
    for p in _standpoints(rig.scene, wall, distance):
        d = wall.centre - p
        pose = se3(yaw_pitch_roll_to_rot(math.atan2(d[1], d[0])), p)
        rig.pose_source = StaticPose(pose)
        cover = float(np.mean(rig.view(0.0, "color", with_person=False, resolution=(48, 48),
                                       ).visibility.ids == index))
        if cover > best_cover:
            best, best_cover = pose, cover
    return best


def noise_floor(rig: Any, t: float, relay: Any, frames: int = 4) -> dict[str, float]:
    """The person's effect in the 8-bit frames against the sensor noise, at time ``t``.

    Means of ``frames`` noisy frames with and without the person (independent noise), over
    the relay-wall pixels: the signal in DN and the per-pixel noise of such a mean.
    """
    import numpy as np

    with_p = rig.view(t, "color", with_person=True)
    without = rig.view(t, "color", with_person=False)
    m = relay[with_p.visibility.ids]
    sensor = rig.color_sensor

    def mean_of(rad: Any, first: int) -> Any:
        return np.mean([sensor.capture(rad, rig.rng(10_000 + first + i, "color"))
                        .astype(float) for i in range(frames)], axis=0)

    a, b, c = mean_of(with_p.radiance, 0), mean_of(without.radiance, 100), \
        mean_of(without.radiance, 200)
    if not m.any():
        return {"signal_dn": 0.0, "noise_dn": 0.0, "frames_averaged": frames}
    return {"signal_dn": float(np.abs((a - b)[m].mean())),
            "noise_dn": float(((c - b)[m] / math.sqrt(2)).std()),
            "frames_averaged": frames}


def write_images(out: Path, frames: list[Any], diffs: list[Any], scale: float,
                 records: list[dict[str, Any]]) -> None:
    """Frames, colour-mapped difference images and a montage."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    (out / "frames").mkdir()
    (out / "difference").mkdir()
    for k, (img, d) in enumerate(zip(frames, diffs)):
        plt.imsave(out / "frames" / f"frame_{k:03d}.png", img)
        fig, ax = plt.subplots(figsize=(4.2, 3.6), dpi=100)
        im = ax.imshow(d, cmap="RdBu_r", vmin=-scale, vmax=scale)
        ax.set_title(f"t = {records[k]['t']:.1f} s: (with - without) / without", fontsize=8)
        ax.axis("off")
        fig.colorbar(im, ax=ax, fraction=0.046, format="%.1e")
        fig.savefig(out / "difference" / f"diff_{k:03d}.png", bbox_inches="tight")
        plt.close(fig)
    rows = len(frames)
    fig, axes = plt.subplots(rows, 2, figsize=(6, 3 * rows), dpi=80, squeeze=False)
    for k in range(rows):
        axes[k, 0].imshow(frames[k])
        axes[k, 0].set_title(f"frame, t = {records[k]['t']:.1f} s", fontsize=8)
        axes[k, 1].imshow(diffs[k], cmap="RdBu_r", vmin=-scale, vmax=scale)
        axes[k, 1].set_title(f"person's effect (scale +-{scale:.1e})", fontsize=8)
        for ax in axes[k]:
            ax.axis("off")
    fig.tight_layout()
    fig.savefig(out / "montage.png")
    plt.close(fig)


def write_floorplan(path: Path, rig: Any, person_path: Any, records: list[dict[str, Any]],
                    wall: str) -> None:
    """Top-down plan of the scene with the person's path and the camera."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    scene = rig.scene
    fig, ax = plt.subplots(figsize=(7, 8), dpi=100)
    for b, colour in ((scene.camera_space, "#e8f0ff"), (scene.hidden_space, "#fff0e0")):
        ax.add_patch(plt.Rectangle(b.lo[:2], *b.size[:2], color=colour, zorder=0))
    for b in scene.obstacles:
        ax.add_patch(plt.Rectangle(b.lo[:2], *b.size[:2], color="#b08060", alpha=0.5))
    for r in scene.rects:
        c = r.corners
        if r.is_emitter:
            lo = c[:, :2].min(0)
            ax.add_patch(plt.Rectangle(lo, *(c[:, :2].max(0) - lo), color="gold", alpha=0.6))
        elif abs(r.normal[2]) < 0.5:
            seg = c[[0, 1], :2]
            ax.plot(seg[:, 0], seg[:, 1], color="red" if r.relay else "black",
                    lw=3 if r.name == wall else (1.6 if r.relay else 1.0))
    ax.plot(person_path[:, 0], person_path[:, 1], color="tab:green", lw=1.2,
            label="person's path")
    pts = np.array([r["person_position"] for r in records])
    ax.scatter(pts[:, 0], pts[:, 1], color="tab:green", s=18, zorder=5,
               label="person at the frames")
    T = rig.camera_poses(0.0)["color"]
    eye, fwd = T[:3, 3], T[:3, 2]
    half = math.radians(rig.color_camera.hfov_deg / 2)
    yaw = math.atan2(fwd[1], fwd[0])
    reach = 2.0
    wedge = np.array([eye[:2], eye[:2] + reach * np.array([math.cos(yaw + half),
                                                          math.sin(yaw + half)]),
                      eye[:2] + reach * np.array([math.cos(yaw - half),
                                                  math.sin(yaw - half)])])
    ax.add_patch(plt.Polygon(wedge, color="tab:blue", alpha=0.25))
    ax.scatter([eye[0]], [eye[1]], color="tab:blue", marker="^", s=60, zorder=6,
               label="camera")
    ax.set_aspect("equal")
    ax.set_xlabel("x east (m)")
    ax.set_ylabel("y north (m)")
    ax.set_title(f"{scene.name}: hall (blue), hidden room (orange); relay walls red")
    ax.legend(loc="lower right", fontsize=7)
    fig.savefig(path, bbox_inches="tight")
    plt.close(fig)


def summary_markdown(s: dict[str, Any]) -> str:
    """A short human-readable summary of the demo."""
    n = s["noise_floor"]
    cam = s["camera"]["relay_wall"]
    lines = [
        f"# PathFinder demo: scenario `{s['scenario']}` (seed {s['seed']})",
        "",
        (f"The drone hovers in the hall watching relay wall `{cam}` while the hidden person "
         f"walks for {s['duration_s']:g} s behind the doorway."),
        "",
        ("- NLOS signal (noise-free, mean |with - without| / background over the relay wall): "
         f"max {s['nlos_signal_relative_max']:.2e}, mean {s['nlos_signal_relative_mean']:.2e}"),
        (f"- In the 8-bit frames (mean of {n['frames_averaged']} frames): signal "
         f"{n['signal_dn']:.3f} DN against a per-pixel noise of {n['noise_dn']:.3f} DN"),
        f"- Difference images share the colour scale +-{s['difference_scale']:.1e}",
        (f"- Exposure {s['exposure_s'] * 1e3:.2f} ms (metered once), "
         f"{s['elapsed_s']:.0f} s to make"),
        "",
        "| t (s) | person x, y (m) | person pixels | NLOS signal |",
        "| ---: | --- | ---: | ---: |",
    ]
    for r in s["frames"]:
        x, y = r["person_position"]
        lines.append(f"| {r['t']:.2f} | {x:.2f}, {y:.2f} | {r['person_pixels']} | "
                     f"{r['nlos_signal_relative']:.2e} |")
    lines += ["", ("Files: `frames/`, `difference/`, `montage.png`, `floorplan.png`, "
                   "`summary.json`."), ""]
    return "\n".join(lines)
