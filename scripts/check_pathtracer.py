#!/usr/bin/env python3
"""Dev-only cross-check of the NLOS light transport against Mitsuba 3 (full global illumination).

Reads an export folder (``pathfinder sim export`` / sim/export.py: ``scene.json``,
``meshes/*.ply``, ``radiance_with_person.npy``, ``radiance_without_person.npy``), renders the
same camera view with Mitsuba's path tracer with and without the person's meshes on common
random numbers (the same seed per pass for both, scenes loaded with ``optimize=False``, passes
of ``--pass-spp`` accumulated up to ``--spp``), and compares the two difference images
``with - without``: Pearson correlation and norm ratio (simulator over path tracer) over the
NLOS pixels (every pixel that sees neither the person nor a light), and over the relay-wall
pixels where the relay walls are known. Target (issue 2): correlation >= 0.9, norm ratio
within 0.8-1.25. The path tracer's per-pass differences also give the standard error of its
difference image, so the report says how much of any miss is the reference's own noise
(``pt_noise_over_signal``).

``--make corridor|default`` first writes the export itself (into ``--work``): the
corridor-and-room scene of sim/reference.py (walls albedo 0.6, a ceiling panel in
each space) or the default scenario's scene, a walking person of sim/person.py held still
mid-stride mid-room and just behind the doorway, and a fixed camera on the hall's wall that
faces the doorway (the relay wall that sees the person; the doorway itself is out of view).
Path-traced images are cached per scene, camera and sample count (``--work``/pt-cache), so
re-checking a changed transport renders only the simulator's side.

Use the LLVM variant (vectorised over both cores, far faster than scalar_rgb): Debian's
libllvm19 unpacked anywhere (``apt-get download libllvm19 && dpkg -x libllvm19_*.deb DIR``)
and ``DRJIT_LIBLLVM_PATH=DIR/usr/lib/x86_64-linux-gnu/libLLVM.so.19.1``.

    .venv/bin/pip install -e ".[check]"
    DRJIT_LIBLLVM_PATH=... .venv/bin/python scripts/check_pathtracer.py --make corridor \
        --spp 262144 --work /tmp/pt
    .venv/bin/python scripts/check_pathtracer.py --export DIR --spp 65536

Measured (LLVM variant on this 2-core machine, 43 x 24 px, path max_depth 16 without
Russian roulette, seed 7; the simulator at its default TransportOptions, fast model; figures
over the pixels that see neither the person nor a light; "ceiling": the correlation the path
tracer's own noise allows; see ``MEASURED`` below for the rest):

    scene / position             spp    corr (ceiling)  3x3 blocks  norm ratio  mean change PT / sim
    corridor, mid-room           49152  0.957 (0.961)   0.991       0.90        -0.218 % / -0.199 %
    corridor, behind the doorway 49152  0.979 (0.984)   0.994       1.07        -0.711 % / -0.757 %
    default, mid-room            16384  0.973 (0.986)   0.994       1.00        -0.102 % / -0.099 %
    default, behind the doorway  16384  0.887 (0.995)   0.945       0.99        -0.295 % / -0.300 %
      same, relay-wall pixels    16384  0.955 (0.992)   0.981       1.05        -0.233 % / -0.238 %
      perturbation_patch_size=0.5       0.931 (0.995)   0.968       0.98        -0.295 % / -0.291 %

With perturbation_patch_size = 0.5, the default since 2026-12-15 (same cached path-traced
images; `--transport perturbation_patch_size=0.5`): corridor mid-room 0.960 / norm ratio 0.95,
behind the doorway 0.981 / 1.04; default mid-room 0.974 / 1.01, behind the doorway 0.931 /
0.98 (relay pixels 0.959 / 1.03): every case within the issue's targets.

The corridor is sim/reference.py's corridor_and_room (the camera on the hall's
south wall, which sees the room through the doorway); the default scene is the working
tree's default scenario of 2026-12-14 23:06 (opening at the door wall's east end, the camera
in the flight space looking through it at the hidden room's east wall; relay pixels: that
wall and the door wall). The one miss, default behind the doorway over all NLOS pixels, is
in the non-relay pixels beside the opening (its jamb, the floor in front of it), which show
the room's perturbation at the 1 m patches of ``perturbation_patch_size``; 0.5 m patches
bring it to 0.931 at about twice the per-frame cost. The relative-change metrics
(difference over background per pixel, insensitive to the albedo texture that the export
averages) give the same figures within 0.02.

Round 1's model gave correlation 0.74 and norm ratio 0.61 mid-room (16384 spp; mean change
-0.132 % against the path tracer's -0.219 %): a sphere model of the limbs (bright sides under
an overhead panel), the lights point-sampled in 16 x 16 maps (their shadows lost or doubled on
1 m patches) and body parts that overlap counted twice.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

#: Figures of the last full runs (by hand from the script's report; see the docstring).
MEASURED: dict = {
    "corridor": {"mid-room": {"spp": 49152, "correlation": 0.957, "ceiling": 0.961,
                              "correlation_3x3": 0.991, "norm_ratio": 0.899,
                              "mean_change_pt": -0.002184, "mean_change_sim": -0.001990},
                 "behind the doorway": {"spp": 49152, "correlation": 0.979, "ceiling": 0.984,
                                        "correlation_3x3": 0.994, "norm_ratio": 1.066,
                                        "mean_change_pt": -0.007105,
                                        "mean_change_sim": -0.007565}},
    "default": {"mid-room": {"spp": 16384, "correlation": 0.973, "ceiling": 0.986,
                             "correlation_3x3": 0.994, "norm_ratio": 1.002,
                             "mean_change_pt": -0.001021, "mean_change_sim": -0.000990},
                "behind the doorway": {"spp": 16384, "correlation": 0.887, "ceiling": 0.995,
                                       "correlation_3x3": 0.945, "norm_ratio": 0.990,
                                       "relay_correlation": 0.955, "relay_norm_ratio": 1.047,
                                       "mean_change_pt": -0.002953,
                                       "mean_change_sim": -0.003003}},
}


# --- making an export ---------------------------------------------------------------------

class StandingPath:
    """A WalkPath stand-in: the person stays at ``xy`` facing ``yaw``, mid-stride."""

    def __init__(self, xy, yaw: float, stride_phase_m: float = 0.35, speed: float = 1.0):
        self.xy, self.yaw, self.d, self.speed = np.asarray(xy, float), yaw, stride_phase_m, speed

    def kinematics(self, t):
        t = np.atleast_1d(np.asarray(t, float))
        n = t.shape[0]
        return (np.broadcast_to(self.xy, (n, 2)).copy(), np.zeros((n, 2)), np.full(n, self.d),
                np.full(n, self.speed), np.full(n, self.yaw))


class StaticPose:
    """A pose source that holds one body pose."""

    def __init__(self, world_from_body):
        self.world_from_body = np.asarray(world_from_body, float)

    def state(self, t):
        return self.world_from_body


def _setups(name: str):
    """(scene, camera eye, camera target, {position name: (x, y, yaw)}) of a check scene."""
    if name == "corridor":
        from sim.reference import corridor_and_room
        scene = corridor_and_room()
        # Hall y in [0, 4], doorway x in [1.5, 2.5] at y = 4; the camera faces the hall's
        # south wall (y = 0), which sees the room through the doorway.
        return scene, [2.0, 3.6, 1.4], [2.0, 0.0, 1.1], {
            "mid-room": (2.0, 6.0, 0.4), "behind the doorway": (2.1, 4.75, 1.2)}
    from sim.scenario import default_scenario_path, load_scenario
    from sim.world import build_scene
    scene = build_scene(load_scenario(default_scenario_path()))
    # Hall y in [-2, 6], hidden room y in [6.15, 11.15] behind the wall at y = 6, whose
    # opening is at the wall's east end (x in [4.5, 6]): from the flight space the camera
    # looks through the opening at the hidden room's east wall; the person stands in the
    # room's west part and just beside the opening's west jamb, out of the camera's sight.
    return scene, [3.0, 2.5, 1.5], [6.0, 9.0, 1.1], {
        "mid-room": (2.0, 8.65, 0.4), "behind the doorway": (3.9, 6.8, 1.2)}


class _Reference:
    """The transport seen through its slow reference model (``radiance(reference=True)``)."""

    def __init__(self, lt):
        self._lt = lt

    def __getattr__(self, name):
        return getattr(self._lt, name)

    def radiance(self, person, relay=None):
        return self._lt.radiance(person, relay, reference=True)


def make_exports(name: str, work: Path, width: int, height: int, reference: bool = False,
                 options: dict | None = None, tag: str = "") -> list[tuple[str, Path]]:
    """Write one export per person position of check scene ``name`` (the simulator's images
    by the reference model if asked); return (label, dir)."""
    os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
    from perception.camera import forward_camera_extrinsics
    from perception.geometry import look_at, se3_inv
    from sim.export import _safe_name, export_view
    from sim.person import Person, PersonOptions
    from sim.render import CameraOptions
    from sim.rig import SimRig
    from sim.transport import LightTransport, TransportOptions

    scene, eye, target, positions = _setups(name)
    t0 = time.perf_counter()
    lt = LightTransport(scene, TransportOptions(**(options or {})))
    print(f"[{name}] transport set-up {time.perf_counter() - t0:.1f} s", file=sys.stderr)
    wfb = look_at(eye, target) @ se3_inv(forward_camera_extrinsics())
    out = []
    for label, (x, y, yaw) in positions.items():
        person = Person(StandingPath([x, y], yaw), PersonOptions(),
                        np.random.default_rng(11))
        person.albedo = np.array([0.5, 0.5, 0.5])  # mid-grey clothing, fixed for the check
        rig = SimRig(scene, _Reference(lt) if reference else lt, person, StaticPose(wfb),
                     CameraOptions())
        d = work / (f"{name}-{label.replace(' ', '_')}" + ("-ref" if reference else "") + tag)
        export_view(rig, 0.0, d, width, height)
        relay = [_safe_name(r.name) for r in scene.rects if r.relay]  # as the meshes are named
        (d / "relay.json").write_text(json.dumps(relay))
        rig.close()
        out.append((label, d))
    return out


# --- the path tracer ------------------------------------------------------------------------

def _key(name: str) -> str:
    """A Mitsuba dictionary key for an object name ('.' is reserved there)."""
    return "o_" + name.replace(".", "_")


def mitsuba_scene(mi, doc: dict, root: Path, with_person: bool, max_depth: int):
    """The Mitsuba scene of an export's scene.json (+ the person's meshes if asked)."""
    cam = doc["camera"]
    W, H, fx, fy = cam["width"], cam["height"], cam["fx"], cam["fy"]
    if abs(fx / fy - 1) > 0.01:
        raise SystemExit(f"non-square pixels (fx={fx}, fy={fy}): export at a size whose "
                         "aspect matches the field of view")
    for c, n in ((cam["cx"], W), (cam["cy"], H)):
        if abs(c - (n - 1) / 2) > 1e-6:
            raise SystemExit("only centred cameras are supported")
    # OpenCV (x right, y down, z forward) -> Mitsuba's camera frame (x left, y up, z forward).
    M = np.asarray(cam["world_from_camera"], float) @ np.diag([-1.0, -1.0, 1.0, 1.0])
    d = {"type": "scene",
         "integrator": {"type": "path", "max_depth": max_depth, "rr_depth": max_depth},
         "sensor": {"type": "perspective", "fov_axis": "x",
                    "fov": math.degrees(2 * math.atan(W / (2 * fx))),
                    "near_clip": 0.01, "far_clip": 1000.0,
                    "to_world": mi.ScalarTransform4f(M.tolist()),
                    "sampler": {"type": "independent"},
                    "film": {"type": "hdrfilm", "width": W, "height": H,
                             "rfilter": {"type": "box"}, "pixel_format": "rgb"}}}
    person = set(doc.get("person", []))
    for obj in doc["objects"]:
        if obj["name"] in person and not with_person:
            continue
        d[_key(obj["name"])] = {"type": "ply", "id": obj["name"], "filename": str(root / obj["mesh"]),
                          "face_normals": obj["name"] not in person,
                          "bsdf": {"type": "diffuse", "reflectance": {
                              "type": "rgb", "value": [float(v) for v in obj["albedo"]]}}}
    for li in doc["lights"]:
        d[_key(li["name"])] = {"type": "ply", "id": li["name"], "filename": str(root / li["mesh"]), "face_normals": True,
                         "bsdf": {"type": "diffuse", "reflectance": {
                             "type": "rgb", "value": [float(v) for v in
                                                      li.get("albedo", [0.0] * 3)]}},
                         "emitter": {"type": "area", "radiance": {
                             "type": "rgb", "value": [float(v) for v in li["radiance"]]}}}
    amb = doc.get("ambient", [0, 0, 0])
    if any(a > 0 for a in amb):
        d["sky"] = {"type": "constant", "radiance": {"type": "rgb", "value": amb}}
    return mi.load_dict(d, optimize=False)


def shape_ids(mi, doc: dict, root: Path) -> tuple[np.ndarray, list[str]]:
    """Per pixel, the name index of the first shape seen through the pixel centre (-1: none)."""
    sc = mitsuba_scene(mi, doc, root, True, 1)
    names = [s.id() for s in sc.shapes()]
    sensor = sc.sensors()[0]
    W, H = doc["camera"]["width"], doc["camera"]["height"]
    jj, ii = np.meshgrid(np.arange(W), np.arange(H))
    uv = mi.Point2f((jj.ravel() + 0.5) / W, (ii.ravel() + 0.5) / H)
    ray, _ = sensor.sample_ray(0.0, 0.5, uv, mi.Point2f(0.5, 0.5))
    si = sc.ray_intersect(ray)
    valid = np.array(si.is_valid())
    ids = np.full(W * H, -1)
    for k, s in enumerate(sc.shapes()):
        ids[np.array(si.shape == mi.ShapePtr(s)) & valid] = k
    return ids.reshape(H, W), names


def pt_key(doc: dict, root: Path, pass_spp: int, seed: int, max_depth: int) -> str:
    """Cache key of a path-traced export: its objects, lights, camera, every mesh's bytes."""
    h = hashlib.sha1(json.dumps({k: doc[k] for k in ("objects", "lights", "camera")},
                                sort_keys=True).encode())
    for obj in doc["objects"] + doc["lights"]:
        h.update((root / obj["mesh"]).read_bytes())
    h.update(f"{pass_spp}-{seed}-{max_depth}".encode())
    return h.hexdigest()[:16]


def render_pt(mi, doc: dict, root: Path, spp: int, pass_spp: int, seed: int, max_depth: int,
              cache: Path) -> dict:
    """Path-traced images with and without the person on common random numbers, cached:
    means and the per-pass standard error of the difference."""
    key = pt_key(doc, root, pass_spp, seed, max_depth)
    f = cache / f"pt-{key}.npz"
    acc = {"sum0": 0.0, "sum1": 0.0, "sumd2": 0.0, "passes": 0}
    if f.exists():
        z = np.load(f)
        acc = {k: z[k] for k in ("sum0", "sum1", "sumd2")} | {"passes": int(z["passes"])}
    need = max(0, -(-spp // pass_spp) - acc["passes"])
    if need:
        empty = mitsuba_scene(mi, doc, root, False, max_depth)
        full = mitsuba_scene(mi, doc, root, True, max_depth)
        t0 = time.perf_counter()
        for _ in range(need):
            s = seed + acc["passes"]
            a = np.array(mi.render(empty, seed=s, spp=pass_spp), dtype=np.float64)[..., :3]
            b = np.array(mi.render(full, seed=s, spp=pass_spp), dtype=np.float64)[..., :3]
            acc["sum0"] = acc["sum0"] + a
            acc["sum1"] = acc["sum1"] + b
            acc["sumd2"] = acc["sumd2"] + (b - a) ** 2
            acc["passes"] += 1
            cache.mkdir(parents=True, exist_ok=True)
            tmp = f.with_suffix(".tmp.npz")
            np.savez(tmp, **acc)
            os.replace(tmp, f)
            print(f"  pass {acc['passes']} ({acc['passes'] * pass_spp} spp) "
                  f"{time.perf_counter() - t0:.0f} s", file=sys.stderr, flush=True)
    n = acc["passes"]
    m0, m1 = acc["sum0"] / n, acc["sum1"] / n
    d = m1 - m0
    var = np.maximum(acc["sumd2"] / n - d * d, 0) / max(n - 1, 1)
    return {"without": m0, "with": m1, "diff": d, "diff_se": np.sqrt(var), "spp": n * pass_spp}


# --- comparison -----------------------------------------------------------------------------

def blocks(x: np.ndarray, mask: np.ndarray, b: int) -> tuple[np.ndarray, np.ndarray]:
    """Means of the b x b pixel blocks (per channel) lying wholly inside ``mask``: values
    (n, 3) and the block mask."""
    H, W = (x.shape[0] // b) * b, (x.shape[1] // b) * b
    m = mask[:H, :W, 0].reshape(H // b, b, W // b, b).all(axis=(1, 3))
    v = x[:H, :W].reshape(H // b, b, W // b, b, 3).mean(axis=(1, 3))
    return v[m], m


def metrics(dpt: np.ndarray, dsim: np.ndarray, se: np.ndarray, bg_pt: np.ndarray,
            bg_sim: np.ndarray, mask: np.ndarray, block: int = 3) -> dict:
    """Correlation, norm ratio and signal levels over the pixels of ``mask``; the same over
    ``block`` x ``block`` pixel blocks (the reference's noise averaged down), and the
    correlation the reference's own noise allows (``pt_noise_ceiling``)."""
    a, b, s = dpt[mask].ravel(), dsim[mask].ravel(), se[mask].ravel()
    noise = float(np.sqrt(np.sum(s * s)))
    ba, _ = blocks(dpt, mask, block)
    bb, _ = blocks(dsim, mask, block)
    bs, _ = blocks(se ** 2, mask, block)
    bs = np.sqrt(bs / block ** 2)
    ceiling = float(np.sqrt(max(a.var() - np.mean(s * s), 0.0) / a.var()))
    bceiling = float(np.sqrt(max(ba.var() - np.mean(bs * bs), 0.0) / ba.var()))
    return {"pixels": int(mask.sum()),
            "correlation": float(np.corrcoef(a, b)[0, 1]),
            "pt_noise_ceiling": ceiling,
            f"correlation_{block}x{block}_blocks": float(np.corrcoef(ba.ravel(),
                                                                    bb.ravel())[0, 1]),
            f"pt_noise_ceiling_{block}x{block}_blocks": bceiling,
            f"norm_ratio_{block}x{block}_blocks": float(np.linalg.norm(bb) /
                                                       np.linalg.norm(ba)),
            "norm_ratio_sim_over_pt": float(np.linalg.norm(b) / np.linalg.norm(a)),
            "pt_noise_over_signal": noise / float(np.linalg.norm(a)),
            "signal_pt": float(np.abs(a).mean() / bg_pt[mask].mean()),
            "signal_sim": float(np.abs(b).mean() / bg_sim[mask].mean()),
            "mean_change_pt": float(a.mean() / bg_pt[mask].mean()),
            "mean_change_sim": float(b.mean() / bg_sim[mask].mean())}


def check(mi, root: Path, spp: int, pass_spp: int, seed: int, max_depth: int,
          cache: Path) -> dict:
    """Compare one export with the path tracer."""
    doc = json.loads((root / "scene.json").read_text())
    sim1 = np.load(root / "radiance_with_person.npy").astype(np.float64)
    sim0 = np.load(root / "radiance_without_person.npy").astype(np.float64)
    pt = render_pt(mi, doc, root, spp, pass_spp, seed, max_depth, cache)
    ids, names = shape_ids(mi, doc, root)
    person = {n for n in doc.get("person", [])}
    lights = {li["name"] for li in doc["lights"]}
    bad = np.array([n in person or n in lights for n in names] + [True])  # -1 -> last
    nlos = ~bad[ids]
    # The person's own pixels in either image (the simulator's person may differ by a pixel).
    nlos &= np.all(np.abs(sim1 - sim0) < 0.5 * sim0 + 1e-9, axis=-1)
    out = {"export": str(root), "spp": pt["spp"],
           "background_ratio_sim_over_pt": float(sim0[nlos].mean() / pt["without"][nlos].mean()),
           "background_correlation": float(np.corrcoef(sim0[nlos].ravel(),
                                                       pt["without"][nlos].ravel())[0, 1])}
    mask = nlos[..., None].repeat(3, axis=-1)
    out["nlos_pixels"] = metrics(pt["diff"], sim1 - sim0, pt["diff_se"], pt["without"], sim0,
                                 mask)
    # The same on the relative change (difference over background, per pixel and channel):
    # insensitive to albedo texture, which the simulator renders and the export averages.
    eps = 1e-12
    rel_pt = pt["diff"] / np.maximum(pt["without"], eps)
    rel_sim = (sim1 - sim0) / np.maximum(sim0, eps)
    out["nlos_pixels_relative"] = metrics(rel_pt, rel_sim, pt["diff_se"] / np.maximum(
        pt["without"], eps), np.ones_like(sim0), np.ones_like(sim0), mask)
    rf = root / "relay.json"
    if rf.exists():
        relay = set(json.loads(rf.read_text()))
        is_relay = np.array([n in relay for n in names] + [False])
        m = (nlos & is_relay[ids])[..., None].repeat(3, axis=-1)
        if m.any():
            out["relay_pixels"] = metrics(pt["diff"], sim1 - sim0, pt["diff_se"],
                                          pt["without"], sim0, m)
    np.savez(cache / f"images-{root.name}.npz", pt_diff=pt["diff"], pt_se=pt["diff_se"],
             pt0=pt["without"], sim0=sim0, sim_diff=sim1 - sim0, ids=ids)
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    src = ap.add_mutually_exclusive_group(required=True)
    src.add_argument("--export", type=Path, nargs="+", help="export folder(s) to check")
    src.add_argument("--make", choices=("corridor", "default"),
                     help="write the exports of a check scene first (into --work)")
    ap.add_argument("--work", type=Path, default=Path("out/pathtracer"))
    ap.add_argument("--width", type=int, default=43)
    ap.add_argument("--height", type=int, default=24)
    ap.add_argument("--spp", type=int, default=49152)
    ap.add_argument("--pass-spp", type=int, default=2048)
    ap.add_argument("--max-depth", type=int, default=16,
                    help="path length (no Russian roulette below it)")
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--variant", default="llvm_ad_rgb")
    ap.add_argument("--reference", action="store_true",
                    help="--make: the simulator's images by its slow reference model")
    ap.add_argument("--transport", nargs="*", default=[], metavar="KEY=JSON",
                    help="--make: TransportOptions fields (experiments)")
    ap.add_argument("--tag", default="", help="--make: suffix of the export folders")
    ap.add_argument("--no-render", action="store_true",
                    help="only (re)write the exports of --make")
    args = ap.parse_args()
    if args.make:
        opts = {k: json.loads(v) for k, v in (o.split("=", 1) for o in args.transport)}
        exports = make_exports(args.make, args.work, args.width, args.height, args.reference,
                               opts, args.tag)
        if args.no_render:
            return 0
    else:
        exports = [(p.name, p) for p in args.export]
    import mitsuba as mi
    mi.set_variant(args.variant)
    report = {}
    for label, d in exports:
        report[label] = check(mi, d, args.spp, args.pass_spp, args.seed, args.max_depth,
                              args.work / "pt-cache")
        print(json.dumps({label: report[label]}, indent=1), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
