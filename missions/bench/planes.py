"""Relay-wall front-end: mask IoU, ID consistency, rectification alignment and throughput.

On a seeded simulated flight (SimRig, default scenario, colour and stereo at 640x480), every
``--step-s`` seconds (default 0.5 s: the paper's 2 Hz estimation rate) the front-end gets the
colour frame, the stereo pair and a pose, and is scored against the simulator's truth:

- ``mask_iou``: mean over (frame, ground-truth relay wall covering >= 5 % of the image) of the
  IoU of the best-overlapping detected mask (a missed wall scores 0; a split one its best part);
- ``id_consistency``: over the same walls, the fraction of frames (after a wall's first) in
  which its ID -- the ID of the detection that covers it with IoU >= 0.5 -- is the ID it had
  the last time it was seen (a miss counts as a change);
- ``rectify_align_px``: RMS misalignment of successive rectified frames of the same wall, in
  wall pixels: for each valid pixel of a patch, the true wall points that pixel showed at the
  two steps (the colour pixel it was sampled from, cast along the *true* camera ray onto the
  *true* wall) and their distance over the resolution; only pixels that really show that
  wall at both steps count (mask errors are ``mask_iou``'s business);
- ``diff_rms_relative``: RMS of the difference images over their valid pixels, relative to
  the mean rectified intensity: the floor (sensor noise, resampling, misalignment) that the
  hidden person's signal -- a fraction of a percent -- has to stand above;
- ``registered_fraction`` and ``shift_px_rms``: of the rectified wall views, the fraction
  whose registration to the wall's background (``perception/planes/register.py``) moved them,
  and the RMS of that shift over all views (wall pixels); ``--no-registration`` turns it off;
- ``frames_per_s``: front-end steps per second at 640x480 (rendering excluded), wall clock;
  ``cpu_s_per_frame`` is the process CPU time per step (all threads), the figure to read on a
  machine shared with other jobs.

Poses (``pose_source``): ``noisy`` (default) = ground truth plus VIO-like drift -- a random
walk of 0.1 deg and 5 mm + 1 % of the distance flown per step, applied to the body pose --;
``truth``; ``vio`` = the stereo MSCKF (perception/vio) on every camera frame at 20 Hz
(started at the true pose; renders 10x more frames). Depth (``depth_source``): ``depth_image``
= the simulator's exact colour-camera depth with RealSense-D435-like noise added here
(white noise of 0.01 1/m in inverse depth, i.e. 2 % at 2 m, and 1 % holes), ``stereo`` = SGBM on
the rendered grey pair; ``--compare`` also runs the other depth source and the oracle on the
same frames and reports their figures under ``compare``.
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from typing import Any

#: Targets of issue 4 (reported next to the figures).
TARGETS = {"mask_iou": 0.9, "id_consistency": 0.98, "rectify_align_px": 1.0,
           "frames_per_s": 20.0}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``pathfinder bench planes``."""
    parser.add_argument("--scenario", default="default", help="scenario name or file")
    parser.add_argument("--seed", type=int, default=0, help="scenario seed")
    parser.add_argument("--frames", type=int, default=30, help="front-end steps")
    parser.add_argument("--step-s", type=float, default=0.5, help="seconds between steps")
    parser.add_argument("--width", type=int, default=640, help="colour and stereo width")
    parser.add_argument("--height", type=int, default=480, help="colour and stereo height")
    parser.add_argument("--detector", choices=("ransac", "oracle"), default="ransac",
                        help="depth RANSAC or the simulator's ground truth")
    parser.add_argument("--depth-source", choices=("depth_image", "stereo"),
                        default="depth_image",
                        help="RealSense-like depth image (noise added) or SGBM on the pair")
    parser.add_argument("--pose", choices=("noisy", "truth", "vio"), default="noisy",
                        help="truth + VIO-like drift, truth, or the stereo MSCKF (slow)")
    parser.add_argument("--resolution-m", type=float, default=0.03,
                        help="rectified wall pixel size (m)")
    parser.add_argument("--compare", action="store_true",
                        help="also run the other depth source and the oracle on the same frames")
    parser.add_argument("--no-registration", action="store_true",
                        help="rectify with the poses alone (no wall registration)")


# ----------------------------------------------------------------------------- metrics
def best_matches(plane_ids, masks, min_fraction: float, relay: dict[int, bool]
                 ) -> dict[int, tuple[float, int]]:
    """Per ground-truth relay wall covering >= ``min_fraction`` of the image: (best IoU over
    ``masks``, index of that mask or -1)."""
    import numpy as np

    out: dict[int, tuple[float, int]] = {}
    ids, counts = np.unique(plane_ids[plane_ids >= 0], return_counts=True)
    for pid, count in zip(ids.tolist(), counts.tolist()):
        if not relay.get(pid, False) or count < min_fraction * plane_ids.size:
            continue
        g = plane_ids == pid
        best, arg = 0.0, -1
        for k, m in enumerate(masks):
            inter = np.count_nonzero(g & m)
            if inter == 0:
                continue
            iou = inter / np.count_nonzero(g | m)
            if iou > best:
                best, arg = iou, k
        out[pid] = (best, arg)
    return out


def id_consistency(assigned: list[dict[int, int | None]]) -> tuple[float, int]:
    """Fraction of (wall, frame) pairs after a wall's first frame whose ID equals the wall's
    last ID (None = missed: a change), and the number of such pairs."""
    last: dict[int, int | None] = {}
    same = total = 0
    for frame in assigned:
        for wall, tid in frame.items():
            if wall in last:
                total += 1
                same += int(tid is not None and tid == last[wall])
            if tid is not None or wall not in last:
                last[wall] = tid
    return (same / total if total else float("nan")), total


def alignment_errors(prev_plane, cur_plane, cur_patch, prev_truth_pose, cur_truth_pose,
                     wall, color_cam, prev_ids, cur_ids, stride: int = 3):
    """Misalignments (wall pixels) of one patch against the previous step (see module doc)."""
    import numpy as np

    from perception.planes.homography import ray_plane_points

    _rows, _cols = cur_patch.valid.shape
    dr, dc = prev_plane.grid.offset_in(cur_plane.grid)
    ii, jj = np.nonzero(cur_patch.valid[::stride, ::stride])
    ii, jj = ii * stride, jj * stride
    if len(ii) == 0:
        return np.empty(0)
    pts = []
    for H, (pi, pj), pose, ids in ((cur_plane.image_from_rect, (ii, jj), cur_truth_pose,
                                    cur_ids),
                                   (prev_plane.image_from_rect, (ii - dr, jj - dc),
                                    prev_truth_pose, prev_ids)):
        x = np.stack([pj, pi, np.ones_like(pi)], 0).astype(float)
        p = H @ x
        uv = (p[:2] / p[2]).T
        inside = (uv[:, 0] >= 0) & (uv[:, 1] >= 0) & (uv[:, 0] <= color_cam.width - 1) & \
            (uv[:, 1] <= color_cam.height - 1)
        ui = np.clip(np.round(uv).astype(int), 0, [color_cam.width - 1, color_cam.height - 1])
        on_wall = inside & (ids[ui[:, 1], ui[:, 0]] == wall.plane_id)
        X, z = ray_plane_points(color_cam, pose, np.asarray(wall.normal, float),
                                float(wall.offset), uv)
        pts.append((X, on_wall & (z > 0)))
    (X1, ok1), (X0, ok0) = pts
    ok = ok1 & ok0
    return np.linalg.norm(X1[ok] - X0[ok], axis=1) / cur_patch.size_m[0] * cur_patch.size_px[0]


# ----------------------------------------------------------------------------- poses
class VioLikeNoise:
    """Ground-truth body poses with a VIO-like drift: rotation and translation random walks."""

    def __init__(self, seed: int, rot_deg_per_step: float = 0.1, trans_m_per_step: float = 0.005,
                 trans_fraction: float = 0.01) -> None:
        import numpy as np

        self.rng = np.random.default_rng(seed)
        self.rot = np.deg2rad(rot_deg_per_step)
        self.trans = trans_m_per_step
        self.frac = trans_fraction
        self.err_R = np.eye(3)
        self.err_t = np.zeros(3)
        self.last = None

    def __call__(self, world_from_body):
        """The noisy pose for the next step."""
        import numpy as np

        from perception.geometry import se3, so3_exp

        step = 0.0 if self.last is None else float(
            np.linalg.norm(world_from_body[:3, 3] - self.last[:3, 3]))
        self.last = world_from_body
        self.err_R = so3_exp(self.rng.normal(0, self.rot, 3)) @ self.err_R
        self.err_t = self.err_t + self.rng.normal(0, self.trans + self.frac * step, 3)
        T = world_from_body.copy()
        T[:3, :3] = self.err_R @ T[:3, :3]
        T[:3, 3] = T[:3, 3] + self.err_t
        return se3(T[:3, :3], T[:3, 3])


# ----------------------------------------------------------------------------- run
def _scenario(args: argparse.Namespace):
    from sim.scenario import load_scenario

    sc = load_scenario(args.scenario).with_seed(args.seed)
    cam = sc.camera.model_dump()
    cam["color"]["width"], cam["color"]["height"] = args.width, args.height
    cam["stereo"]["width"], cam["stereo"]["height"] = args.width, args.height
    duration = max(sc.duration, args.frames * args.step_s + 1.0)
    return sc.model_validate({**sc.model_dump(), "camera": cam, "duration": duration})


def _render(args: argparse.Namespace, sc) -> tuple[Any, list, list]:
    """The SimRig and the packets/truths of every step (and every camera frame for VIO)."""

    from sim import world
    from sim.rig import SimRig
    from sim.transport import LightTransport

    scene = world.build_scene(sc)
    transport_options = getattr(sc, "transport", None)
    transport = LightTransport(scene, transport_options)
    rig = SimRig.from_scenario(sc, transport=transport)
    every = max(1, round(args.step_s * rig.camera_options.rate_hz))
    rig.reset()
    packets, truths, poses = [], [], []
    vio = None
    if args.pose == "vio":
        from perception.vio import StereoMsckf

        vio = None
    for k in range(args.frames * every if args.pose == "vio" else args.frames):
        index = k if args.pose == "vio" else k * every
        pkt, truth = rig.packet(index)
        if vio is None and args.pose == "vio":
            vio = StereoMsckf(rig.rig, initial_pose=truth.world_from_body)
        est = vio.process(pkt) if vio is not None else None
        if index % every:
            continue
        packets.append(pkt)
        truths.append(truth)
        poses.append(est)
    rig.close()
    if args.pose != "vio":
        poses = []
        noise = VioLikeNoise(args.seed + 7) if args.pose == "noisy" else None
        for truth in truths:
            T = truth.world_from_body if noise is None else noise(truth.world_from_body)
            poses.append(T)
    return rig, packets, list(zip(truths, poses, strict=True))


def _depth_noise(depth, rng):
    """RealSense-D435-like noise on an exact z-depth image (0 = none): see module doc."""
    import numpy as np

    z = np.asarray(depth, np.float64)
    ok = z > 0
    rho = np.where(ok, 1.0 / np.where(ok, z, 1.0), 0.0) + rng.normal(0.0, 0.01, z.shape)
    holes = rng.random(z.shape) < 0.01
    out = np.where(ok & ~holes & (rho > 1e-3), 1.0 / np.maximum(rho, 1e-3), 0.0)
    return out.astype(np.float32)


def evaluate(rig, packets, steps, detector: str, depth_source: str, resolution_m: float,
             seed: int, registration: bool = True) -> dict[str, Any]:
    """Run one front-end configuration over rendered steps and score it."""
    import numpy as np

    from perception.planes.frontend import PlanesFrontend
    from perception.planes.options import (
        DetectorOptions,
        PlanesOptions,
        RectifyOptions,
        RegistrationOptions,
    )
    from perception.planes.register import shift_stats
    from perception.types import PoseEstimate

    opts = PlanesOptions(detector=DetectorOptions(kind=detector, depth_source=depth_source),
                         rectify=RectifyOptions(resolution_m=resolution_m),
                         registration=RegistrationOptions(enabled=registration),
                         input_encoding=rig.sensor_options.color.encoding,
                         gamma=rig.sensor_options.color.gamma,
                         vignetting_exponent=rig.sensor_options.color.vignetting_exponent)
    fe = PlanesFrontend(rig.rig, opts)
    rng = np.random.default_rng(seed)
    ious: list[float] = []
    assigned: list[dict[int, int | None]] = []
    align: list[np.ndarray] = []
    diff2 = level = 0.0
    diff_n = 0
    prev: dict[int, Any] = {}
    prev_truth = None
    prev_ids = None
    elapsed = cpu = 0.0
    flags: dict[str, int] = {}
    shifts: list[float] = []  # per rectified wall view: the registration's shift (px)
    for pkt, (truth, pose) in zip(packets, steps, strict=True):
        color = pkt.color
        if depth_source == "depth_image":
            color = dataclasses.replace(color, depth=_depth_noise(color.depth, rng))
        else:
            color = dataclasses.replace(color, depth=None)
        if isinstance(pose, PoseEstimate) or pose is None:
            est = pose
        else:
            est = PoseEstimate(pkt.t, pose, np.zeros(3), np.eye(6) * 1e-4)
        t0, c0 = time.perf_counter(), time.process_time()
        res = fe.process(color, pkt.stereo, est)
        elapsed += time.perf_counter() - t0
        cpu += time.process_time() - c0
        for f in res.flags:
            flags[f] = flags.get(f, 0) + 1
        gt = color.plane_ids
        relay = {pid: bool(p.relay) for pid, p in color.planes.items()}
        masks = [p.detection.mask for p in res.planes]
        matches = best_matches(gt, masks, 0.05, relay)
        frame_ids: dict[int, int | None] = {}
        for wall, (iou, k) in matches.items():
            ious.append(iou)
            frame_ids[wall] = res.planes[k].plane_id if k >= 0 and iou >= 0.5 else None
        assigned.append(frame_ids)
        by_id = {p.plane_id: p for p in res.planes}
        shifts.extend(float(np.hypot(*p.shift_px)) for p in res.planes if p.grid is not None)
        for patch in res.patches:
            diff2 += float(np.sum(patch.diff[patch.valid] ** 2))
            level += float(np.sum(patch.image[patch.valid]))
            diff_n += int(patch.valid.sum()) * patch.diff.shape[-1]
            cur, old = by_id.get(patch.plane_id), prev.get(patch.plane_id)
            if cur is None or old is None or cur.grid is None or old.grid is None:
                continue
            vals, cnt = np.unique(gt[cur.detection.mask], return_counts=True)
            wall = int(vals[np.argmax(cnt)])
            if wall < 0 or wall not in color.planes:
                continue
            align.append(alignment_errors(old, cur, patch, prev_truth, truth.world_from_color,
                                          color.planes[wall], rig.color_camera, prev_ids, gt))
        prev = by_id
        prev_truth = truth.world_from_color
        prev_ids = gt
    errs = np.concatenate(align) if align else np.empty(0)
    cons, pairs = id_consistency(assigned)
    moved = shift_stats(shifts) or (float("nan"), float("nan"))
    return {
        "mask_iou": float(np.mean(ious)) if ious else float("nan"),
        "id_consistency": cons,
        "rectify_align_px": float(np.sqrt(np.mean(errs ** 2))) if len(errs) else float("nan"),
        "frames_per_s": len(packets) / elapsed if elapsed > 0 else float("nan"),
        "cpu_s_per_frame": cpu / len(packets) if packets else float("nan"),
        "walls_scored": len(ious),
        "id_pairs": pairs,
        "align_pixels": len(errs),
        "align_p95_px": float(np.percentile(errs, 95)) if len(errs) else float("nan"),
        "diff_rms_relative": (float(np.sqrt(diff2 / diff_n) / (level / diff_n))
                              if diff_n and level > 0 else float("nan")),
        "registered_fraction": moved[0],
        "shift_px_rms": moved[1],
        "flags": flags,
    }


def run(args: argparse.Namespace) -> dict[str, Any]:
    """Render the flight, run the front-end, return the figures."""
    from missions.errors import MissionsError

    if args.frames < 2:
        raise MissionsError(f"--frames must be at least 2 (patches need two steps), got "
                            f"{args.frames}")
    if not args.step_s > 0 or args.width < 16 or args.height < 16:
        raise MissionsError("--step-s must be positive and --width/--height at least 16")
    if not 0.005 <= args.resolution_m <= 0.2:
        raise MissionsError(f"--resolution-m must lie in [0.005, 0.2], got {args.resolution_m}")
    sc = _scenario(args)
    t0 = time.perf_counter()
    rig, packets, steps = _render(args, sc)
    render_s = time.perf_counter() - t0
    detector = args.detector
    depth = args.depth_source
    out: dict[str, Any] = {
        "detector": detector, "depth_source": depth, "pose_source": args.pose,
        "scenario": sc.name, "seed": args.seed, "frames": len(packets),
        "step_s": args.step_s, "width": args.width, "height": args.height,
        "resolution_m": args.resolution_m,
    }
    reg = not args.no_registration
    out["registration"] = reg
    out.update(evaluate(rig, packets, steps, detector, depth, args.resolution_m, args.seed,
                        reg))
    out["targets"] = TARGETS
    if args.compare:
        other = "stereo" if depth == "depth_image" else "depth_image"
        cmp = {}
        for name, det, src in ((f"ransac_{other}", "ransac", other),
                               ("oracle", "oracle", depth)):
            if det == detector and src == depth:
                continue
            cmp[name] = evaluate(rig, packets, steps, det, src, args.resolution_m, args.seed,
                                 reg)
        out["compare"] = cmp
    out["render_s"] = render_s
    return out
