"""NLOS training data sets from the simulator: render, cut planes, write (``pathfinder dataset``).

``generate(GenerateOptions, episodes=N, out=DIR)`` writes episodes ``0 .. N-1`` into a data set
directory in the format of :mod:`perception.nlos.data` (one HDF5 file per episode plus
``manifest.json`` with scenario, seed, code version and sha256 checksums).

One episode, seeded only from ``(seed, index)`` (so any subset regenerates identically, on
any worker, in any order):

1. the room: the scenario's world generator with a scene seed drawn from
   ``(seed, index // episodes_per_scene)`` -- layout, partitions, furniture, materials and
   textures within the scenario's ranges -- and the ceiling lights' radiance scaled by a
   factor drawn from ``light_scale``;
2. the person (height, clothing albedo within ``[person]``), the walking path and the camera
   trajectory from an episode seed; the motion subset is drawn with ``motion`` weights: the
   paper's ``random`` trajectory (10 random control points joined by a smooth curve), the same
   with fast yaw turns (``fast_yaw``), or a translation along world x / y (``sweep_x``,
   ``sweep_y``); sensor read noise from ``read_noise_e``. All of it is recorded in the
   episode's ``meta``;
3. rendering at the camera rate would be 20 Hz; only every ``K = step_s * rate``-th frame is
   rendered (the paper kept every 15th frame of 30 FPS for its 2 Hz estimation rate), ``steps
   + 1`` frames in all: the first only seeds the difference images;
4. the plane front-end (:mod:`perception.planes`: ``oracle`` = the simulator's ground-truth
   masks and planes, ``extracted`` = RANSAC on a RealSense-like noisy depth image) tracks,
   rectifies (``resolution_m`` per wall pixel) and differences the walls between consecutive
   kept frames; the first ``max_planes`` patches (at least ``min_plane_px`` a side) in the
   network's reading order (perception.nlos.selection: walls facing and nearest the hidden
   space first) are stored per step with the ground truth X(t), V(t) and the camera pose.

Choices the paper leaves open (written down):

- The camera flies in the scene's ``flight_space`` when it has one (the trajectory generator
  sees it as the camera space), where the world generator guarantees the person is hidden.
- VIO is not run: rectification uses the ground-truth body pose, or (``pose_noise =
  "vio_like"``) the truth with a VIO-like drift (a random walk of 0.1 deg and 5 mm + 1 % of the
  distance flown per kept step, the planes benchmark's model), recorded per episode; each
  wall's view is then registered to its background as in flight (``register_walls``).
- Scene reuse: the light transport's per-scene set-up (tens of seconds) dwarfs an episode's
  frames, so ``episodes_per_scene > 1`` shares one room (same layout, materials and lights;
  new person, path, trajectory and noise) between consecutive episode indices -- a documented
  trade-off of room variety for speed. A worker renders whole scene groups.
- ``signal_probes`` steps per episode are also rendered noise-free with and without the
  person: ``meta.signal_relative`` = mean |L_with - L_without| / mean L_without over the
  relay-wall pixels in view, and ``meta.diff_rms_relative`` = RMS of the stored difference
  images over their mean intensity: the signal and the noise floor it must beat.
- Images are stored as float16 by default (11 significant bits: finer than the 8-bit sensor
  codes they come from; a difference image keeps its own relative precision).

Scale-out: ``workers > 1`` runs scene groups on a local Ray cluster bound to 127.0.0.1 (Ray is
the ``[cluster]`` extra), or on a process pool when Ray is not installed; ``ray_address``
connects to an existing cluster (its nodes need this package installed) -- the same code.
Workers return each episode file's bytes and the driver writes them atomically, so no shared
file system is needed. Resuming re-opens the directory with ``DatasetWriter``: finished
episodes (checksums correct) are skipped, the rest regenerated -- identical to an
uninterrupted run, as every episode depends only on ``(seed, index)``.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import tempfile
import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
import pydantic

from missions.errors import MissionsError
from perception.config import Options
from perception.files import atomic_write_bytes

log = logging.getLogger(__name__)

#: Seed-sequence streams of the generator's own draws (distinct from sim.world's STREAM_*).
SCENE_STREAM, EPISODE_STREAM, CHOICE_STREAM, POSE_NOISE_STREAM, DEPTH_NOISE_STREAM = (
    201, 202, 203, 204, 205)

MOTIONS: tuple[str, ...] = ("random", "fast_yaw", "sweep_x", "sweep_y")


class DatasetGenerationError(MissionsError):
    """A data set cannot be generated as asked (bad options, directory in use, no Ray)."""


class MotionWeights(Options):
    """Relative frequency of each camera-motion subset (the paper's ablation subsets)."""

    random: float = pydantic.Field(0.6, ge=0)
    fast_yaw: float = pydantic.Field(0.1, ge=0)
    sweep_x: float = pydantic.Field(0.15, ge=0)
    sweep_y: float = pydantic.Field(0.15, ge=0)

    @pydantic.model_validator(mode="after")
    def _some(self) -> MotionWeights:
        if sum(self.model_dump().values()) <= 0:
            raise ValueError("at least one motion weight must be positive")
        return self

    def probabilities(self) -> np.ndarray:
        """Weights of ``MOTIONS`` normalised to sum to one."""
        w = np.array([getattr(self, m) for m in MOTIONS], float)
        return w / w.sum()


class GenerateOptions(Options):
    """How every episode of a data set is made (stored in the manifest; resuming needs the
    same). The number of episodes is not part of it: a data set can be extended."""

    seed: int = pydantic.Field(0, ge=0, le=2**63 - 1)
    scenario: str = "default"
    steps: int = pydantic.Field(40, ge=1, le=10_000, description="estimation steps per episode")
    step_s: float = pydantic.Field(0.5, gt=0, le=60, description="seconds between steps")
    width: int = pydantic.Field(256, ge=16, le=4096, description="colour image width (px)")
    height: int = pydantic.Field(256, ge=16, le=4096, description="colour image height (px)")
    planes: Literal["oracle", "extracted"] = "oracle"
    max_planes: int = pydantic.Field(3, ge=1, le=64, description="patches kept per step")
    min_plane_px: int = pydantic.Field(32, ge=1, description="smallest patch side kept (px)")
    resolution_m: float = pydantic.Field(0.04, ge=0.005, le=0.2, description="wall pixel (m)")
    #: Samples per wall pixel and axis in the rectification (perception RectifyOptions).
    rectify_supersample: int = pydantic.Field(1, ge=1, le=4)
    #: Each wall's view registered to its background (perception RegistrationOptions).
    register_walls: bool = True
    episodes_per_scene: int = pydantic.Field(1, ge=1, le=100_000)
    pose_noise: Literal["none", "vio_like"] = "none"
    motion: MotionWeights = MotionWeights()
    light_scale: tuple[float, float] = (0.6, 1.4)
    read_noise_e: tuple[float, float] = (1.5, 4.0)
    signal_probes: int = pydantic.Field(1, ge=0, le=1000)
    image_dtype: Literal["float16", "float32"] = "float16"
    compression: int = pydantic.Field(4, ge=0, le=9)

    @pydantic.field_validator("light_scale", "read_noise_e")
    @classmethod
    def _range(cls, v: tuple[float, float]) -> tuple[float, float]:
        if not 0 <= v[0] <= v[1]:
            raise ValueError(f"need 0 <= min <= max, got {list(v)}")
        return v


# ----------------------------------------------------------------------------- seeds
def derived_seed(*words: int) -> int:
    """A 63-bit seed from a tuple of integers (numpy SeedSequence: independent streams)."""
    state = np.random.SeedSequence([int(w) for w in words]).generate_state(2, np.uint32)
    return int((int(state[0]) << 31) ^ int(state[1])) & (2**63 - 1)


def scene_group(opts: GenerateOptions, index: int) -> int:
    """Which scene (room) episode ``index`` is rendered in."""
    return int(index) // opts.episodes_per_scene


def scene_seed(opts: GenerateOptions, index: int) -> int:
    """World-generator seed of episode ``index``'s room."""
    return derived_seed(opts.seed, SCENE_STREAM, scene_group(opts, index))


def episode_seed(opts: GenerateOptions, index: int, attempt: int = 0) -> int:
    """Seed of episode ``index``'s person, path, trajectory and sensor noise (``attempt``:
    the redraw of an episode in which no relay wall was ever usable)."""
    if attempt:
        return derived_seed(opts.seed, EPISODE_STREAM, index, attempt)
    return derived_seed(opts.seed, EPISODE_STREAM, index)


#: Redraws of an episode whose camera never saw a usable relay wall, before giving up.
MAX_ATTEMPTS = 8


# ----------------------------------------------------------------------------- scenario
def load_base_scenario(opts: GenerateOptions) -> Any:
    """The scenario named by the options, sized for the data set (camera, duration)."""
    from sim.errors import SimError
    from sim.scenario import load_scenario

    try:
        sc = load_scenario(opts.scenario)
    except SimError as err:
        raise DatasetGenerationError(str(err)) from None
    cam = sc.camera.model_copy(update={"color": sc.camera.color.model_copy(
        update={"width": opts.width, "height": opts.height})})
    # the trajectory spans the rendered frames plus a margin (the last frame at steps*step_s)
    duration = max(float(sc.duration), (opts.steps + 1) * opts.step_s + 1.0)
    return sc.model_copy(update={"camera": cam, "duration": duration})


def scenario_digest(scenario: Any) -> str:
    """sha256 of a scenario's full (validated) content: resuming with another file fails."""
    text = json.dumps(scenario.model_dump(mode="json"), sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()


def _scene_scenario(base: Any, opts: GenerateOptions, index: int) -> tuple[Any, float]:
    """The scenario of episode ``index``'s room and its light scale."""
    group = scene_group(opts, index)
    rng = np.random.default_rng([opts.seed, CHOICE_STREAM, 0, group])
    scale = float(rng.uniform(*opts.light_scale))
    lights = base.world.lights
    radiance = tuple(float(r) * scale for r in lights.radiance)
    world = base.world.model_copy(update={"lights": lights.model_copy(
        update={"radiance": radiance})})
    return base.model_copy(update={"world": world}).with_seed(scene_seed(opts, index)), scale


@dataclass
class _SceneCache:
    key: tuple | None = None
    scene: Any = None
    transport: Any = None
    renderer: Any = None
    setup_s: float = 0.0

    def get(self, scenario: Any) -> tuple[Any, Any, Any]:
        """Scene, light transport and renderer of ``scenario`` (built once per room)."""
        from sim import world
        from sim.render import SceneRenderer
        from sim.transport import LightTransport

        key = (scenario_digest(scenario),)
        if key != self.key:
            if self.renderer is not None:
                self.renderer.close()
            t0 = time.perf_counter()
            self.scene = world.build_scene(scenario)
            self.transport = LightTransport(self.scene, getattr(scenario, "transport", None))
            self.renderer = SceneRenderer(self.scene, scenario.camera.znear_m,
                                          scenario.camera.zfar_m)
            self.setup_s = time.perf_counter() - t0
            self.key = key
        return self.scene, self.transport, self.renderer


#: One room per process: workers render whole scene groups in index order.
_CACHE = _SceneCache()


# ----------------------------------------------------------------------------- one episode
class VioLikeDrift:
    """Ground-truth body poses with a VIO-like drift (rotation and translation random walks).

    Per kept step: 0.1 deg of rotation and 5 mm + 1 % of the distance flown of translation
    (one sigma), as the planes benchmark's ``noisy`` pose source.
    """

    def __init__(self, rng: np.random.Generator, rot_deg: float = 0.1, trans_m: float = 0.005,
                 fraction: float = 0.01) -> None:
        self.rng, self.rot, self.trans, self.frac = rng, np.deg2rad(rot_deg), trans_m, fraction
        self.err_R, self.err_t, self.last = np.eye(3), np.zeros(3), None

    def __call__(self, world_from_body: np.ndarray) -> np.ndarray:
        """The drifted pose for the next step."""
        from perception.geometry import so3_exp

        step = 0.0 if self.last is None else float(
            np.linalg.norm(world_from_body[:3, 3] - self.last[:3, 3]))
        self.last = world_from_body
        self.err_R = so3_exp(self.rng.normal(0, self.rot, 3)) @ self.err_R
        self.err_t = self.err_t + self.rng.normal(0, self.trans + self.frac * step, 3)
        out = np.array(world_from_body, float)
        out[:3, :3] = self.err_R @ out[:3, :3]
        out[:3, 3] = out[:3, 3] + self.err_t
        return out


def depth_noise(depth: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """RealSense-D435-like noise on an exact z-depth image (0 = none): 0.01 1/m white noise in
    inverse depth (2 % at 2 m) and 1 % holes."""
    z = np.asarray(depth, np.float64)
    ok = z > 0
    rho = np.where(ok, 1.0 / np.where(ok, z, 1.0), 0.0) + rng.normal(0.0, 0.01, z.shape)
    holes = rng.random(z.shape) < 0.01
    return np.where(ok & ~holes & (rho > 1e-3), 1.0 / np.maximum(rho, 1e-3), 0.0).astype(
        np.float32)


def _trajectory_options(base: Any, motion: str, rng: np.random.Generator) -> Any:
    t = base.trajectory
    if motion == "random":
        return t.model_copy(update={"pattern": "random", "fast_yaw_segments": 0})
    if motion == "fast_yaw":
        return t.model_copy(update={"pattern": "random",
                                    "fast_yaw_segments": int(rng.integers(1, 3))})
    return t.model_copy(update={"pattern": motion, "sweep_m": float(rng.uniform(0.6, 2.0)),
                                "sweep_speed_mps": float(rng.uniform(0.4, 1.2))})


def flight_scene(scene: Any) -> Any:
    """The scene as the trajectory generator should see it: with a flight space, the camera
    space shrunk to it, so the camera flies where the person is provably out of sight."""
    import dataclasses

    if getattr(scene, "flight_space", None) is None:
        return scene
    return dataclasses.replace(scene, camera_space=scene.flight_space)


def _select(patches: Iterable[Any], k: int, min_px: int,
            hidden_center: tuple[float, float] | None = None) -> list[Any]:
    """The first ``k`` patches with both sides at least ``min_px``, in the network's reading
    order (perception.nlos.selection: walls facing and nearest the hidden space first)."""
    from perception.nlos.selection import plane_order

    ok = sorted((p for p in patches if min(p.valid.shape) >= min_px and p.valid.any()),
                key=lambda p: p.plane_id)
    if not ok:
        return []
    order = plane_order([p.world_from_plane for p in ok], [p.size_m for p in ok],
                        [int(np.count_nonzero(p.valid)) for p in ok], hidden_center)
    return [ok[i] for i in order[:k]]


def _relay_signal(rig: Any, w: Any, wo: Any, by_plane: dict[int, list[float]]
                  ) -> tuple[float, float]:
    """Sum of |L_with - L_without| and of L_without over the relay pixels in view, from the
    noise-free colour views ``w`` (with the person) and ``wo`` (without); adds each relay
    plane's (sum |dL|, sum L, pixels) to ``by_plane``."""
    relay = np.array([r.relay for r in rig.scene.rects] + [False, False])
    m = relay[w.visibility.ids] & relay[wo.visibility.ids]
    d = np.abs(w.radiance - wo.radiance).sum(-1)
    L = wo.radiance.sum(-1)
    pids = np.where(m, w.visibility.plane_ids, -1)
    for pid in np.unique(pids[pids >= 0]).tolist():
        sel = pids == pid
        acc = by_plane.setdefault(int(pid), [0.0, 0.0, 0])
        acc[0] += float(d[sel].sum())
        acc[1] += float(L[sel].sum())
        acc[2] += int(sel.sum())
    return float(d[m].sum()), float(L[m].sum())


def render_episode(opts: GenerateOptions, index: int, base: Any | None = None,
                   cache: _SceneCache | None = None, budget: Any | None = None) -> Any:
    """Render episode ``index`` of the data set described by ``opts``: an ``EpisodeRecord``.

    An episode in which no step kept a plane, or whose path or trajectory cannot be drawn
    (e.g. a sweep that does not fit the room), is redrawn (new motion, person, path, trajectory
    and noise from ``(seed, index, attempt)``; same room), so it still depends on (seed,
    index) only; ``meta.attempt`` and ``meta.redraws`` record it. ``budget`` (a
    ``missions.signal_budget.CellBudget``) takes the relay walls' error budget at the signal
    probes of the episode's kept draw.
    """
    from sim.errors import SimError

    reasons: list[str] = []
    for attempt in range(MAX_ATTEMPTS):
        try:
            record = _render_attempt(opts, index, attempt, base, cache, budget)
        except SimError as err:  # e.g. a sweep that does not fit this room's flight space
            reasons.append(str(err))
            continue
        if any(s.planes for s in record.steps):
            if budget is not None:
                budget.commit()
            if reasons:  # (absent when none: files of first draws stay as they were)
                record.meta["redraws"] = reasons
            return record
        reasons.append("no usable relay wall in view")
    raise DatasetGenerationError(
        f"episode {index}: no usable draw in {MAX_ATTEMPTS} (scenario {opts.scenario!r}): "
        f"{'; '.join(reasons[-3:])}")


def _render_attempt(opts: GenerateOptions, index: int, attempt: int, base: Any | None,
                    cache: _SceneCache | None, budget: Any | None = None) -> Any:
    from perception.nlos.data import EpisodeRecord, StepRecord
    from perception.planes.frontend import PlanesFrontend
    from perception.planes.options import (
        DetectorOptions,
        PlanesOptions,
        RectifyOptions,
        RegistrationOptions,
    )
    from perception.types import PoseEstimate
    from sim import world
    from sim.paths import make_path
    from sim.person import Person
    from sim.rig import SimRig
    from sim.trajectory import make_trajectory

    base = load_base_scenario(opts) if base is None else base
    cache = _CACHE if cache is None else cache
    sc, light_scale = _scene_scenario(base, opts, index)
    scene, transport, renderer = cache.get(sc)
    ep_seed = episode_seed(opts, index, attempt)
    choice = np.random.default_rng([opts.seed, CHOICE_STREAM, 1, index, attempt])
    motion = MOTIONS[int(choice.choice(len(MOTIONS), p=opts.motion.probabilities()))]
    traj_opts = _trajectory_options(base, motion, choice)
    read_noise = float(choice.uniform(*opts.read_noise_e))
    sensor = sc.sensor.model_copy(update={"color": sc.sensor.color.model_copy(
        update={"read_noise_e": read_noise})})

    path = make_path(scene, sc.path, world.rng_for(ep_seed, world.STREAM_PATH))
    person = Person(path, sc.person, world.rng_for(ep_seed, world.STREAM_PERSON))
    trajectory = make_trajectory(flight_scene(scene), traj_opts, sc.duration,
                                 world.rng_for(ep_seed, world.STREAM_TRAJECTORY))
    rig = SimRig(scene, transport, person, trajectory, sc.camera, sensor, ep_seed,
                 renderer=renderer)
    every = max(1, round(opts.step_s * rig.camera_options.rate_hz))
    step_s = every / rig.camera_options.rate_hz  # the kept frames' real spacing

    col = sensor.color
    fe_opts = PlanesOptions(
        detector=DetectorOptions(kind="oracle" if opts.planes == "oracle" else "ransac",
                                 depth_source="depth_image"),
        rectify=RectifyOptions(resolution_m=opts.resolution_m,
                               supersample=opts.rectify_supersample),
        registration=RegistrationOptions(enabled=opts.register_walls),
        input_encoding=col.encoding, gamma=col.gamma,
        vignetting_exponent=col.vignetting_exponent)
    frontend = PlanesFrontend(rig.rig, fe_opts)
    if budget is not None:
        budget.begin(frontend)
    drift = (VioLikeDrift(np.random.default_rng([opts.seed, POSE_NOISE_STREAM, index,
                                                  attempt]))
             if opts.pose_noise == "vio_like" else None)
    depth_rng = np.random.default_rng([opts.seed, DEPTH_NOISE_STREAM, index, attempt])
    probes = set(np.linspace(1, opts.steps, opts.signal_probes + 2)[1:-1].round().astype(int)
                 .tolist()) if opts.signal_probes else set()

    rig.reset()
    hidden_xy = tuple(float(v) for v in ((np.asarray(scene.hidden_space.hi, float)
                                          + np.asarray(scene.hidden_space.lo, float)) / 2)[:2])
    steps: list[StepRecord] = []
    sig = base_sum = diff2 = level = 0.0
    diff_n = patches_seen = 0
    by_plane: dict[int, list[float]] = {}
    import dataclasses

    for k in range(opts.steps + 1):
        packet, truth = rig.packet(k * every, stereo=False)
        color = packet.color
        if opts.planes == "extracted":
            color = dataclasses.replace(color, depth=depth_noise(color.depth, depth_rng))
        T = truth.world_from_body if drift is None else drift(truth.world_from_body)
        pose = PoseEstimate(packet.t, T, np.zeros(3), np.eye(6) * 1e-6)
        result = frontend.process(color, None, pose)
        if k == 0:
            continue  # seeds the difference images
        patches_seen += len(result.patches)
        chosen = _select(result.patches, opts.max_planes, opts.min_plane_px, hidden_xy)
        for p in chosen:
            v = p.valid
            diff2 += float(np.sum(p.diff[v].astype(np.float64) ** 2))
            level += float(np.sum(p.image[v], dtype=np.float64))
            diff_n += int(v.sum()) * p.diff.shape[-1]
        if k in probes:
            w = rig.view(packet.t, "color", with_person=True)
            wo = rig.view(packet.t, "color", with_person=False)
            a, b = _relay_signal(rig, w, wo, by_plane)
            sig, base_sum = sig + a, base_sum + b
            if budget is not None:
                budget.add(rig.color_sensor, frontend, result, pose, w, wo)
        X = np.zeros(3)
        X[:2] = np.asarray(truth.person_position, float)[:2]
        V = np.zeros(3)
        V[:2] = np.asarray(truth.person_velocity, float)[:2]
        steps.append(StepRecord(float(packet.t), chosen, X, V,
                                np.asarray(truth.world_from_color, float)))
    hidden = scene.hidden_space
    size = np.asarray(hidden.hi, float) - np.asarray(hidden.lo, float)
    centre = (np.asarray(hidden.hi, float) + np.asarray(hidden.lo, float)) / 2
    meta = {
        "episode_seed": ep_seed, "attempt": attempt, "scene_seed": scene_seed(opts, index),
        "scene_group": scene_group(opts, index), "motion": motion,
        "trajectory_pattern": traj_opts.pattern,
        "fast_yaw_segments": int(traj_opts.fast_yaw_segments),
        "person_height_m": float(person.height),
        "person_albedo": [float(a) for a in person.albedo],
        "light_scale": light_scale, "read_noise_e": read_noise,
        "pose_noise": opts.pose_noise, "plane_source": opts.planes,
        "frame_every": every, "step_s": step_s, "camera_rate_hz": rig.camera_options.rate_hz,
        "resolution_m": opts.resolution_m, "patches_seen": patches_seen,
        "patches_kept": sum(len(s.planes) for s in steps),
        "signal_relative": sig / base_sum if base_sum > 0 else None,
        # per relay plane in view at the probes: mean |dL| / mean L and its pixel count
        "signal_relative_by_plane": {str(k): [v[0] / v[1] if v[1] > 0 else 0.0, v[2]]
                                     for k, v in sorted(by_plane.items())},
        "diff_rms_relative": (float(np.sqrt(diff2 / diff_n) / (level / diff_n))
                              if diff_n and level > 0 else None),
    }
    return EpisodeRecord(index=int(index), seed=int(opts.seed), scenario=base.name,
                         steps=steps, room_size_m=float(max(size[0], size[1])),
                         room_center=(float(centre[0]), float(centre[1])),
                         plane_source=opts.planes, meta=meta)


# ----------------------------------------------------------------------------- files
def episode_bytes(opts: GenerateOptions, index: int, base: Any | None = None
                  ) -> tuple[dict[str, Any], bytes]:
    """Render episode ``index`` and return its manifest entry and its HDF5 file's bytes."""
    from perception.nlos.data import episode_file_name, write_episode_file

    record = render_episode(opts, index, base)
    with tempfile.TemporaryDirectory(prefix="pf-episode-") as tmp:
        path = Path(tmp) / "episode.h5"
        entry = write_episode_file(path, record, compression=opts.compression,
                                   image_dtype=opts.image_dtype)
        data = path.read_bytes()
    entry["file"] = episode_file_name(index)
    entry["meta"] = record.meta
    return entry, data


def render_group(options: dict[str, Any], indices: list[int]) -> list[tuple[dict, bytes]]:
    """A worker's job: the episodes ``indices`` (one scene group), as (entry, bytes)."""
    opts = GenerateOptions.model_validate(options)
    base = load_base_scenario(opts)
    return [episode_bytes(opts, i, base) for i in indices]


def groups_of(opts: GenerateOptions, indices: Iterable[int]) -> list[list[int]]:
    """Pending episode indices bunched by scene group, in index order."""
    out: dict[int, list[int]] = {}
    for i in sorted(indices):
        out.setdefault(scene_group(opts, i), []).append(int(i))
    return list(out.values())


# ----------------------------------------------------------------------------- executors
def _serial(options: dict, groups: list[list[int]]) -> Iterator[tuple[dict, bytes]]:
    opts = GenerateOptions.model_validate(options)
    base = load_base_scenario(opts)
    for g in groups:
        for i in g:
            yield episode_bytes(opts, i, base)


def _ray_available() -> bool:
    try:
        import ray  # noqa: F401
    except ImportError:
        return False
    return True


def _is_loopback(address: str) -> bool:
    """Whether a Ray address ``HOST:PORT`` (or ``ray://HOST:PORT``) names this machine's
    loopback interface."""
    import ipaddress

    host = address.split("://", 1)[-1].rsplit(":", 1)[0].strip("[]")
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def _ray(options: dict, groups: list[list[int]], workers: int, address: str | None
         ) -> Iterator[tuple[dict, bytes]]:
    """Scene groups as Ray tasks: a local cluster on 127.0.0.1, or the one at ``address``."""
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")  # no telemetry: loopback only
    if address is None or _is_loopback(address):
        # Ray replaces a loopback address by this machine's network address (the one that
        # routes to public DNS servers) for all its services, unless multi-node clusters are
        # off; a cluster on this machine stays on 127.0.0.1 so. (Read when Ray is imported.)
        os.environ.setdefault("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")
    import ray

    started = False
    if not ray.is_initialized():
        try:
            if address:
                ray.init(address=address, log_to_driver=False, include_dashboard=False)
            else:
                # Ray's token authentication: a fresh token for this private cluster, known
                # to this process and the workers it starts only.
                import secrets

                os.environ.setdefault("RAY_AUTH_TOKEN", secrets.token_hex(32))
                ray.init(num_cpus=workers, include_dashboard=False, log_to_driver=False,
                         _node_ip_address="127.0.0.1")
        except (ConnectionError, RuntimeError, ValueError) as err:
            what = f"connect to the Ray cluster at {address}" if address else \
                "start a local Ray cluster"
            raise DatasetGenerationError(f"cannot {what}: {err}") from None
        started = True
    try:
        task = ray.remote(num_cpus=1, max_retries=2)(render_group)
        pending = [task.remote(options, g) for g in groups]
        while pending:
            # short waits: the driver stays responsive to Ctrl-C between them
            done, pending = ray.wait(pending, num_returns=1, timeout=1.0)
            for ref in done:
                yield from ray.get(ref)
    finally:
        if started:
            ray.shutdown()


def _pool(options: dict, groups: list[list[int]], workers: int
          ) -> Iterator[tuple[dict, bytes]]:
    """Scene groups on a local process pool (spawned: no forked GL or thread state). The
    workers die with the generator's process (even SIGKILLed), and a generator closed early
    (an error, Ctrl-C) cancels the groups not started instead of rendering them first."""
    import concurrent.futures
    import multiprocessing

    from missions.lifetime import die_with_parent

    ctx = multiprocessing.get_context("spawn")
    ex = concurrent.futures.ProcessPoolExecutor(workers, mp_context=ctx,
                                                initializer=die_with_parent,
                                                initargs=(os.getpid(),))
    try:
        futures = [ex.submit(render_group, options, g) for g in groups]
        for f in concurrent.futures.as_completed(futures):
            yield from f.result()
    finally:
        ex.shutdown(wait=True, cancel_futures=True)


BACKENDS: tuple[str, ...] = ("auto", "ray", "pool", "serial")


def backend_for(workers: int, ray_address: str | None, backend: str = "auto") -> str:
    """Which executor runs the groups: ``serial``, ``ray`` or ``pool`` (``auto``: Ray for
    ``--ray`` or several workers when Ray is installed, else a process pool)."""
    if backend not in BACKENDS:
        raise DatasetGenerationError(f"unknown backend {backend!r} ({', '.join(BACKENDS)})")
    if backend == "ray" or (backend == "auto" and ray_address):
        if not _ray_available():
            raise DatasetGenerationError("Ray is not installed: pip install "
                                         "'pathfinder-nlos[cluster]'")
        return "ray"
    if ray_address:
        raise DatasetGenerationError(f"--ray {ray_address} needs the ray backend, not {backend}")
    if workers <= 1 or backend == "serial":
        return "serial"
    if backend == "pool":
        return "pool"
    return "ray" if _ray_available() else "pool"


# ----------------------------------------------------------------------------- driver
def manifest_config(opts: GenerateOptions, base: Any) -> dict[str, Any]:
    """What the manifest records of the generator (resuming must match it)."""
    return {"generator": "missions.dataset", **opts.model_dump(mode="json"),
            "scenario_name": base.name, "scenario_sha256": scenario_digest(base)}


#: Options added with a default other than what data sets written before them did.
_BEFORE_ADDED: dict[str, Any] = {"register_walls": False}


def _check_existing(out: Path, config: dict[str, Any]) -> dict[str, Any]:
    """Refuse to resume a data set made with other options, naming the options that differ;
    returns the config to keep in its manifest (the one it was written with: options added to
    the generator since then read as their defaults)."""
    from perception.nlos.data import MANIFEST, DatasetError, read_manifest

    if not (out / MANIFEST).is_file():
        return config
    try:
        written = read_manifest(out).get("config") or {}
    except DatasetError as err:
        raise DatasetGenerationError(str(err)) from None
    old = {**GenerateOptions().model_dump(mode="json"), **_BEFORE_ADDED, **written}
    differ = sorted(k for k in set(old) | set(config) if old.get(k) != config.get(k))
    if differ:
        shown = ", ".join(f"{k} ({old.get(k)!r} there, {config.get(k)!r} now)"
                          for k in differ[:4])
        raise DatasetGenerationError(
            f"{out}: was written with another generator config ({shown}); use the same "
            "options to resume, or another directory")
    return written


def _check_out(out: Path) -> None:
    """Refuse an output that is not a data set directory to be: a file, a path under a file,
    or a non-empty directory without a manifest. (An interrupted run always has its
    manifest: ``DatasetWriter`` writes it before the first episode.)"""
    from missions.outputs import check_out_dir
    from perception.nlos.data import MANIFEST

    check_out_dir(out, error=DatasetGenerationError)
    if out.is_dir() and not (out / MANIFEST).is_file() and any(out.iterdir()):
        raise DatasetGenerationError(
            f"--out {out}: is not empty and holds no data set (no {MANIFEST}); give a new or "
            "empty directory, or the directory of the data set to resume")


def _remove_if_empty(out: Path, created: bool) -> None:
    """Undo a new data set's directory when its run wrote no episode: its manifest (of no
    episodes, it would pass ``dataset info``), ``episodes/`` and, if this run made it, the
    directory. Anything else found there is left."""
    from perception.nlos.data import MANIFEST

    if any(out.glob("episodes/ep-*.h5")):
        return  # a complete file the manifest may not list yet: resuming adopts it
    (out / MANIFEST).unlink(missing_ok=True)
    for d in [out / "episodes", *([out] if created else [])]:
        try:
            d.rmdir()
        except OSError:  # absent, or not empty: not ours to remove
            pass


def generate(opts: GenerateOptions, episodes: int, out: str | Path, *, workers: int = 1,
             ray_address: str | None = None, backend: str = "auto", progress: bool = True,
             on_episode: Callable[[dict[str, Any]], None] | None = None) -> dict[str, Any]:
    """Generate (or resume) episodes ``0 .. episodes-1`` into ``out``; returns a summary. A
    new data set whose run fails before its first episode (no Ray cluster there, Ctrl-C)
    leaves no directory behind."""
    from perception.nlos.data import MANIFEST, DatasetError, DatasetWriter

    if episodes < 1:
        raise DatasetGenerationError(f"--episodes must be at least 1, got {episodes}")
    if workers < 1:
        raise DatasetGenerationError(f"--workers must be at least 1, got {workers}")
    out = Path(out)
    _check_out(out)
    base = load_base_scenario(opts)
    config = _check_existing(out, manifest_config(opts, base))
    fresh, created = not (out / MANIFEST).is_file(), not out.exists()
    try:
        writer = DatasetWriter(out, scenario=base.name, seed=opts.seed, config=config,
                               compression=opts.compression, image_dtype=opts.image_dtype)
    except DatasetError as err:
        raise DatasetGenerationError(str(err)) from None
    except OSError as err:
        raise DatasetGenerationError(f"--out {out}: cannot write the data set there: "
                                     f"{err}") from None
    try:
        return _generate(writer, opts, episodes, workers, ray_address, backend, progress,
                         on_episode)
    except BaseException:
        if fresh and not writer.done:
            _remove_if_empty(out, created)
        raise


def _generate(writer: Any, opts: GenerateOptions, episodes: int, workers: int,
              ray_address: str | None, backend: str, progress: bool,
              on_episode: Callable[[dict[str, Any]], None] | None) -> dict[str, Any]:
    """``generate`` once the writer is open."""
    from perception.nlos.data import sha256_file

    out = writer.root
    todo = writer.pending(range(episodes))
    backend = backend_for(workers, ray_address, backend) if todo else "none"
    groups = groups_of(opts, todo)
    options = opts.model_dump(mode="json")
    if backend == "ray":
        results = _ray(options, groups, workers, ray_address)
    elif backend == "pool":
        results = _pool(options, groups, workers)
    else:
        results = _serial(options, groups)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=episodes, initial=episodes - len(todo), unit="ep", desc="dataset",
                   dynamic_ncols=True)
    t0 = time.perf_counter()
    done_steps = 0
    try:
        with writer:
            for entry, data in results:
                meta = entry.pop("meta", {})
                path = writer.path_of(int(entry["index"]))
                atomic_write_bytes(path, data)
                if sha256_file(path) != entry["sha256"]:
                    raise DatasetGenerationError(f"{path}: the written file does not match the "
                                                 "worker's checksum")
                writer.add(entry)
                done_steps += int(entry["steps"])
                if bar is not None:
                    bar.update(1)
                    el = time.perf_counter() - t0
                    bar.set_postfix(steps_per_s=f"{done_steps / el:.2f}")
                if on_episode is not None:
                    on_episode({**entry, "meta": meta})
    finally:
        if bar is not None:
            bar.close()
        close = getattr(results, "close", None)
        if close is not None:
            close()  # stops a Ray/pool generator early on an error
    elapsed = time.perf_counter() - t0
    made = len(todo)
    return {"out": str(out), "episodes": episodes, "generated": made,
            "skipped": episodes - made, "backend": backend, "workers": workers,
            "steps": done_steps, "seconds": elapsed,
            "episodes_per_s": made / elapsed if made and elapsed > 0 else None,
            "steps_per_s": done_steps / elapsed if done_steps and elapsed > 0 else None}


def summarise(root: str | Path, verify: bool = True) -> dict[str, Any]:
    """Statistics of a data set from its manifest and episode files (``dataset info``);
    ``verify``: check every episode's checksum first (statistics of a damaged file would
    pass for the data set's)."""
    import h5py

    from perception.nlos.data import DatasetError, read_manifest, verify_dataset

    root = Path(root)
    try:
        m = read_manifest(root)
        if verify:
            verify_dataset(root, m["episodes"])
    except DatasetError as err:
        raise DatasetGenerationError(str(err)) from None
    steps = planes = 0
    motions: dict[str, int] = {}
    sig, noise, sizes = [], [], []
    for e in m["episodes"]:
        steps += int(e.get("steps", 0))
        planes += int(e.get("planes", 0))
        path = root / e["file"]
        try:
            with h5py.File(path, "r") as f:
                meta = json.loads(f.attrs.get("meta", "{}"))
                shape = f["planes/shape"][:]
        except (OSError, KeyError, ValueError) as err:  # missing, truncated, not HDF5
            raise DatasetGenerationError(f"{path}: not a readable episode file ({err}); "
                                         f"regenerate episode {e['index']}") from None
        sizes.extend(shape.tolist())
        motions[meta.get("motion", "?")] = motions.get(meta.get("motion", "?"), 0) + 1
        if meta.get("signal_relative") is not None:
            sig.append(meta["signal_relative"])
        if meta.get("diff_rms_relative") is not None:
            noise.append(meta["diff_rms_relative"])
    sz = np.array(sizes, float).reshape(-1, 2)
    return {"root": str(root), "scenario": m.get("scenario"), "seed": m.get("seed"),
            "code_version": m.get("code_version"), "episodes": len(m["episodes"]),
            "steps": steps, "planes": planes,
            "planes_per_step": planes / steps if steps else 0.0, "motions": motions,
            "plane_rows_median": float(np.median(sz[:, 0])) if len(sz) else None,
            "plane_cols_median": float(np.median(sz[:, 1])) if len(sz) else None,
            "signal_relative_mean": float(np.mean(sig)) if sig else None,
            "diff_rms_relative_mean": float(np.mean(noise)) if noise else None,
            "bytes": int(sum(int(e.get("bytes", 0)) for e in m["episodes"]))}
