"""The simulated sensor rig: scene + light transport + person + pose source -> SensorPackets.

One camera step ``index`` at ``t = t0 + index / rate`` (s, the run's clock):

1. the person's pose ``X(t), V(t)`` (capsules) and the body pose from the pose source (a
   random trajectory for data sets, or the vehicle's reported pose in the closed loop),
   composed with each camera's mounting on the body;
2. per camera, one visibility pass (rect IDs, exact depth, wall coordinates; see
   :mod:`sim.render`); the person's mesh is built and drawn only if it may be in view;
3. the light transport's radiance textures with the person, computed for the rects in view
   only (the fine direct term for the relay walls among them, where the NLOS signal is),
   read in place from the transport's flat texel array and gathered per pixel in one pass
   (:func:`sim.render.compose_radiance`) -- the colour camera's linear RGB,
   the stereo pair's luminance -- with the fine albedo texture as a static multiplicative
   detail over the transport's coarser texels (the empty room's stereo luminance from
   textures baked once, :func:`sim.render.compose_luminance`);
4. the sensor model (:mod:`sim.sensor`) turns radiance into 8-bit frames, with noise drawn from
   ``default_rng([seed, SENSOR_STREAM, index, camera])``, so a frame depends only on
   (seed, index) -- not on which frames were rendered before it -- except that the exposure of
   an episode is metered on its first frame after :meth:`SimRig.reset` (``episode`` mode);
5. the IMU samples with ``t_{index-1} < t_k <= t``, from the IMU model on the same clock.

The noise-free linear radiance (with and without the person) is available per view for the
NLOS-signal benchmark and the export, and ``packet(..., with_person=False)`` renders the empty
room. Rolling shutter (``sensor.*.rolling_shutter_row_s > 0``) renders the frame in
horizontal bands, each with the camera pose at its mid-row time; the person and the radiance
textures are taken at the frame time (they change little within a readout of ~30 ms, while
the camera's rotation is what makes rolling-shutter skew). There is no motion blur: the
exposure is treated as instantaneous.
"""

from __future__ import annotations

import functools
import inspect
import itertools
import threading
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol, cast, runtime_checkable

import numpy as np
from numpy.typing import NDArray

from perception.camera import PinholeCamera, StereoRig
from perception.types import ColorFrame, ImuSample, PlaneTruth, SensorPacket, StereoFrame
from sim.render import (
    CameraOptions,
    DetailTextures,
    PersonGeometry,
    RadianceAtlas,
    SceneRenderer,
    TextureLayout,
    Visibility,
    compose_luminance,
    compose_radiance,
    detail_textures,
)
from sim.scene import PersonPose, Scene
from sim.sensor import SensorModel, SensorOptions

F32 = NDArray[np.float32]
F64 = NDArray[np.float64]

#: The seed-sequence stream of sensor noise (distinct from the world generator's streams).
SENSOR_STREAM = 101
CAMERA_INDEX = {"color": 0, "left": 1, "right": 2}


@runtime_checkable
class Transport(Protocol):
    """What the rig needs of the light transport (sim/transport.py)."""

    background: dict[str, NDArray]

    def radiance(self, person: PersonPose) -> dict[str, NDArray]: ...

    def person_radiance(self, person: PersonPose) -> NDArray: ...


class Person(Protocol):
    """What the rig needs of the hidden person (sim/person.py)."""

    def pose(self, t: float) -> PersonPose: ...

    def mesh(self, t: float) -> Any: ...


class PoseSource(Protocol):
    """Anything that gives the body (IMU) pose at a time (sim/trajectory.py, the vehicle)."""

    def state(self, t: float) -> Any: ...


def body_pose(state: Any) -> F64:
    """``world_from_body`` (4x4) of a pose-source state (an object with ``world_from_body``,
    a 4x4 array, or a tuple whose first item is one)."""
    if hasattr(state, "world_from_body"):
        return np.asarray(state.world_from_body, dtype=float)
    if isinstance(state, tuple):
        return np.asarray(state[0], dtype=float)
    return np.asarray(state, dtype=float)


@dataclass(frozen=True)
class BodyMesh:
    """A triangle soup (world frame): the renderer needs only vertices and faces."""

    vertices: F64
    faces: NDArray[np.int64]


def part_boxes(person: PersonPose) -> F64:
    """Axis-aligned bounds (P, 2, 3) = (lo, hi) of each of the person's capsules."""
    ends = np.array([[c.a, c.b] for c in person.parts]).reshape(-1, 2, 3)
    r = np.array([c.radius for c in person.parts])[:, None]
    return np.stack([ends.min(1) - r, ends.max(1) + r], 1)


@dataclass(frozen=True)
class FrameTruth:
    """The simulator's ground truth of one camera step (JSON-able through :meth:`as_dict`)."""

    index: int
    t: float
    world_from_body: F64
    world_from_color: F64
    world_from_left: F64
    world_from_right: F64
    person_position: F64
    person_velocity: F64
    visible_planes: tuple[int, ...]
    exposure_s: dict[str, float] = field(default_factory=dict)

    def as_dict(self) -> dict[str, Any]:
        """Plain lists and numbers (poses as 4x4 row-major nested lists)."""
        return {"index": self.index, "t": self.t,
                "world_from_body": self.world_from_body.tolist(),
                "world_from_color": self.world_from_color.tolist(),
                "world_from_left": self.world_from_left.tolist(),
                "world_from_right": self.world_from_right.tolist(),
                "person_position": [float(x) for x in self.person_position],
                "person_velocity": [float(x) for x in self.person_velocity],
                "visible_planes": list(self.visible_planes),
                "exposure_s": dict(self.exposure_s)}


def plane_truth_dict(plane: PlaneTruth) -> dict[str, Any]:
    """A plane's ground truth as plain JSON-able data."""
    return {"plane_id": plane.plane_id, "normal": [float(x) for x in plane.normal],
            "offset": float(plane.offset), "world_from_plane": plane.world_from_plane.tolist(),
            "size_m": list(plane.size_m), "relay": bool(plane.relay)}


@dataclass(frozen=True)
class View:
    """One camera's rendered view: visibility and noise-free linear radiance."""

    camera: PinholeCamera
    world_from_camera: F64
    visibility: Visibility
    radiance: F32


class SimRig:
    """Renders SensorPackets and their ground truth from a scene, a person and a pose source."""

    def __init__(self, scene: Scene, transport: Transport | Callable[[], Transport],
                 person: Person, pose_source: PoseSource, camera: CameraOptions | None = None,
                 sensor: SensorOptions | None = None, seed: int = 0,
                 imu: Callable[[float, float], Sequence[ImuSample]] | None = None,
                 renderer: SceneRenderer | None = None) -> None:
        """``transport`` is the light transport, or a function that builds it on first use
        (:attr:`transport`; ``SimRig.from_scenario(lazy_transport=True)``): a rig that
        renders no frames -- the parent's of a render process, with the fixed planner --
        then never loads it (~3.5 s of CPU and ~220 MB for the default scenario)."""
        self.scene, self.person, self.pose_source = scene, person, pose_source
        self._transport: Transport | None = None
        self._build_transport: Callable[[], Transport] | None = None
        if callable(transport) and not isinstance(transport, Transport):
            self._build_transport = transport
        else:  # a transport (none is callable)
            self._transport = cast(Transport, transport)
        self._transport_lock = threading.Lock()
        self.camera_options = camera or CameraOptions()
        self.sensor_options = sensor or SensorOptions()
        self.seed = int(seed)
        self.imu = imu
        self.renderer = renderer or SceneRenderer(scene, self.camera_options.znear_m,
                                                  self.camera_options.zfar_m)
        self.rig: StereoRig = self.camera_options.rig()
        color = self.rig.color
        assert color is not None
        self.color_camera: PinholeCamera = color
        self.stereo_camera: PinholeCamera = self.rig.left
        self.color_sensor = SensorModel(self.sensor_options.color, color, channels=3)
        self.stereo_sensor = SensorModel(self.sensor_options.stereo, self.rig.left, channels=1)
        self.planes: dict[int, PlaneTruth] = scene.planes()
        self._background_atlas: dict[bool, RadianceAtlas] = {}
        self._parts: list[tuple[F64, NDArray[np.int64]]] | None = None
        if hasattr(person, "part_meshes") and hasattr(person, "part_transforms"):
            # Rigid parts placed per frame: far cheaper than re-meshing the union every frame,
            # and overlapping parts do not matter for visibility and depth.
            self._parts = [(np.asarray(m.vertices, dtype=float), np.asarray(m.faces))
                           for m in person.part_meshes()]

    # -- the light transport (and what the rig derives from it: on first use, see __init__)
    @property
    def transport(self) -> Transport:
        """The light transport (built now if the rig was given a builder and this is its
        first use)."""
        if self._transport is None:
            with self._transport_lock:  # the planner's threads and the render thread
                if self._transport is None:
                    assert self._build_transport is not None
                    self._transport = self._build_transport()
                    self._build_transport = None
        return self._transport

    @property
    def transport_loaded(self) -> bool:
        """Whether the light transport has been built (always, unless given a builder)."""
        return self._transport is not None

    @functools.cached_property
    def detail(self) -> DetailTextures | dict[int, Any]:
        """Fine albedo-texture detail over the transport's texel grid (static per scene)."""
        grids = getattr(self.transport, "grids", None)
        return detail_textures(self.scene.rects, grids) if grids else {}

    @functools.cached_property
    def layout(self) -> TextureLayout | None:
        """The layout of the light transport's flat textures (sim/transport.py), if it has
        them: frames then read them in place and the transport fills only the rects in
        view."""
        tr = self.transport
        grids = getattr(tr, "grids", None)
        if not grids or not hasattr(tr, "radiance_flat") or not hasattr(tr, "background_flat"):
            return None
        return TextureLayout.of(self.scene.rects, [(grids[r.name].rows, grids[r.name].cols)
                                                   for r in self.scene.rects])

    @functools.cached_property
    def _relay_kw(self) -> bool:
        """Whether the transport's ``radiance`` takes the relay walls in view."""
        try:
            return "relay" in inspect.signature(self.transport.radiance).parameters
        except (TypeError, ValueError):
            return False

    @classmethod
    def from_scenario(cls, scenario: Any, seed: int | None = None,
                      pose_source: PoseSource | None = None,
                      transport: Transport | None = None,
                      lazy_transport: bool = False) -> SimRig:
        """Build everything a scenario describes: scene, light transport, person and path,
        camera trajectory (unless ``pose_source`` is given, e.g. the vehicle's) and IMU.
        ``lazy_transport`` builds the light transport on first use instead (see
        ``__init__``)."""
        # Imported here: the scenario machinery pulls in the whole generator.
        from sim import world
        from sim.imu import Imu
        from sim.paths import make_path
        from sim.person import Person
        from sim.trajectory import make_trajectory
        from sim.transport import LightTransport

        if seed is not None:
            scenario = scenario.with_seed(seed)
        seed = int(scenario.seed)
        scene = world.build_scene(scenario)
        path = make_path(scene, scenario.path, world.rng_for(seed, world.STREAM_PATH))
        person = Person(path, scenario.person, world.rng_for(seed, world.STREAM_PERSON))
        if pose_source is None:
            pose_source = make_trajectory(scene, scenario.trajectory, scenario.duration,
                                          world.rng_for(seed, world.STREAM_TRAJECTORY))
        # the IMU draws from [its seed, block]: derive its seed so it shares no stream with the
        # generator's rng_for(seed, stream) draws
        imu = Imu(pose_source, scenario.imu,
                  int(world.rng_for(seed, world.STREAM_IMU).integers(2**63 - 1)))
        options = getattr(scenario, "transport", None)
        built: Transport | Callable[[], Transport] = transport if transport is not None else (
            functools.partial(LightTransport, scene, options) if lazy_transport
            else LightTransport(scene, options))
        return cls(scene, built, person, pose_source, scenario.camera, scenario.sensor,
                   seed, imu=imu.read)

    # -- timing
    @property
    def period_s(self) -> float:
        """Seconds between camera frames."""
        return 1.0 / self.camera_options.rate_hz

    def frame_time(self, index: int, t0: float = 0.0) -> float:
        """Time (s) of frame ``index`` of an episode starting at ``t0``."""
        return t0 + index * self.period_s

    def reset(self) -> None:
        """Start a new episode: exposures are metered again on its first frame."""
        self.color_sensor.start_episode()
        self.stereo_sensor.start_episode()

    # -- poses
    def world_from_body(self, t: float) -> F64:
        """The body pose at ``t`` from the pose source."""
        return body_pose(self.pose_source.state(t))

    def camera_poses(self, t: float) -> dict[str, F64]:
        """``world_from_camera`` of the colour, left and right cameras at ``t``."""
        T = self.world_from_body(t)
        return {"color": T @ self.rig.body_from_color, "left": T @ self.rig.body_from_left,
                "right": T @ self.rig.body_from_right}

    # -- the person's geometry
    def body_mesh(self, t: float) -> Any:
        """The person's body mesh at ``t`` (world frame)."""
        if self._parts is None:
            return self.person.mesh(t)
        T = self.person.part_transforms(t)  # type: ignore[attr-defined]
        verts, faces, base = [], [], 0
        for (v, f), Tk in zip(self._parts, T):
            verts.append(v @ Tk[:3, :3].T + Tk[:3, 3])
            faces.append(f + base)
            base += len(v)
        return BodyMesh(np.concatenate(verts), np.concatenate(faces))

    def person_geometry(self, t: float, pose: PersonPose) -> PersonGeometry:
        """The person for the renderer: bounds now, the mesh only if it may be seen."""
        return PersonGeometry(part_boxes(pose), lambda: self.body_mesh(t))

    # -- radiance
    def textures(self, person: PersonPose | None, relay: Sequence[str] | None = None
                 ) -> dict[str, NDArray]:
        """The transport's radiance textures (None: the empty room); ``relay`` names the relay
        walls in view, so the transport can skip the person's direct effect on the others."""
        if person is None:
            return self.transport.background
        if self._relay_kw:
            return self.transport.radiance(person, relay=relay)  # type: ignore[call-arg]
        return self.transport.radiance(person)

    def flat_textures(self, person: PersonPose, relay: Sequence[str] | None,
                      rects: Sequence[int]) -> F32:
        """The transport's flat radiance textures with the person, filled for ``rects``
        (indices, the rects in view) only; ``relay`` as :meth:`textures`."""
        return self.transport.radiance_flat(person, relay=relay,  # type: ignore[attr-defined]
                                            rects=rects)

    def _atlas(self, person: PersonPose | None, views: Sequence[Visibility] = (),
               detail: bool = True) -> RadianceAtlas:
        """The radiance of the rects seen in ``views`` (all of them for the empty room)."""
        d = self.detail if detail else None
        if person is None:
            return self.background_atlas(detail)
        seen = self.visible_rects(*views)
        relay = [self.scene.rects[k].name for k in seen if self.scene.rects[k].relay]
        if self.layout is not None:
            return RadianceAtlas(self.scene.rects, None, d,
                                 (self.flat_textures(person, relay, seen), self.layout))
        return RadianceAtlas(self.scene.rects, self.textures(person, relay), d)

    def background_atlas(self, detail: bool = True) -> RadianceAtlas:
        """The empty room's radiance (static: built once per ``detail``)."""
        if detail not in self._background_atlas:
            flat = ((self.transport.background_flat, self.layout)  # type: ignore[attr-defined]
                    if self.layout is not None else None)
            self._background_atlas[detail] = RadianceAtlas(
                self.scene.rects, None if flat else self.transport.background,
                self.detail if detail else None, flat)
        return self._background_atlas[detail]

    def visible_rects(self, *views: Visibility) -> list[int]:
        """Indices of the rects seen in any of ``views``."""
        n = len(self.scene.rects)
        counts = sum(np.bincount(v.ids.reshape(-1) + 1, minlength=n + 2) for v in views)
        return [int(k) for k in np.flatnonzero(counts[1:n + 1])]

    def relay_names(self, *views: Visibility) -> list[str]:
        """Names of the relay rects seen in any of ``views``."""
        return [self.scene.rects[k].name for k in self.visible_rects(*views)
                if self.scene.rects[k].relay]

    def view(self, t: float, camera: str = "color", with_person: bool = True,
             resolution: tuple[int, int] | None = None, detail: bool = True) -> View:
        """One camera's noise-free view at ``t`` (``resolution`` = (width, height) rescales
        the same camera, as the export does; ``detail`` adds the fine albedo texture)."""
        cam = self.color_camera if camera == "color" else self.stereo_camera
        if resolution is not None:
            cam = cam.scaled(*resolution)
        pose = self.camera_poses(t)[camera]
        person = self.person.pose(t) if with_person else None
        geometry = self.person_geometry(t, person) if person is not None else None
        vis = self.renderer.visibility(cam, pose, geometry)
        atlas = self._atlas(person, [vis], detail)
        return View(cam, pose, vis, self._radiance(vis, atlas, person))

    def _radiance(self, vis: Visibility, atlas: RadianceAtlas,
                  person: PersonPose | None, grey: bool = False) -> F32:
        if person is None and grey:  # the empty room's stereo: baked luminance, 3x faster
            return compose_luminance(vis, atlas, self.scene.ambient)
        person_rad = None
        if person is not None and np.any(vis.ids == self.renderer.person_id):
            person_rad = self.transport.person_radiance(person)
        return compose_radiance(vis, atlas, person_rad, self.scene.ambient, grey)

    def _visibility(self, camera: PinholeCamera, mount: F64, t: float, T: F64,
                    row_s: float, bands: int, geometry: PersonGeometry | None) -> Visibility:
        """One camera's visibility; a rolling shutter renders bands of rows, each with the
        body pose at its mid-row time."""
        if row_s <= 0 or bands <= 1:
            return self.renderer.visibility(camera, T @ mount, geometry)
        edges = np.linspace(0, camera.height, bands + 1).round().astype(int)
        parts = []
        for r0, r1 in itertools.pairwise(edges):
            if r1 > r0:
                tm = t + 0.5 * (r0 + r1 - 1) * row_s
                vis = self.renderer.visibility(camera, self.world_from_body(tm) @ mount,
                                               geometry)
                parts.append((r0, r1, vis))
        return Visibility(**{name: np.concatenate([getattr(v, name)[r0:r1]
                                                   for r0, r1, v in parts])
                             for name in ("ids", "depth", "a", "b", "plane_ids")})

    # -- packets
    def rng(self, index: int, camera: str) -> np.random.Generator:
        """The noise generator of one frame of one camera."""
        return np.random.default_rng([self.seed, SENSOR_STREAM, int(index), CAMERA_INDEX[camera]])

    def packet(self, index: int, t0: float = 0.0, stereo: bool | None = None,
               with_person: bool = True) -> tuple[SensorPacket, FrameTruth]:
        """Render camera step ``index`` (time ``t0 + index / rate``): packet and ground truth.

        ``with_person=False`` renders the empty room (the background frames of an NLOS
        difference; the ground truth still reports where the person would be)."""
        t = self.frame_time(index, t0)
        pose = self.person.pose(t)
        person = pose if with_person else None
        geometry = self.person_geometry(t, pose) if with_person else None
        T = self.world_from_body(t)
        so, co = self.sensor_options, self.camera_options
        do_stereo = co.stereo.enabled if stereo is None else stereo

        # visibility first: the transport then only works on the relay walls in view
        vis = self._visibility(self.color_camera, self.rig.body_from_color, t, T,
                               so.color.rolling_shutter_row_s, so.color.rolling_shutter_bands,
                               geometry)
        svis = self._stereo_visibility(t, T, geometry) if do_stereo else []
        atlas = self._atlas(person, [vis, *svis], co.texture_detail)

        rad = self._radiance(vis, atlas, person)
        self.color_sensor.expose(rad)
        image = self.color_sensor.capture(rad, self.rng(index, "color"))
        plane_counts = np.bincount(vis.plane_ids.reshape(-1) + 1)  # index 0: no plane
        visible = tuple(int(k) - 1 for k in np.flatnonzero(plane_counts) if k > 0)
        color = ColorFrame(t, image, vis.depth, vis.plane_ids,
                           {p: self.planes[p] for p in visible})
        exposures = {"color": self.color_sensor.exposure_s}

        stereo_frame = None
        if do_stereo:
            stereo_frame = self._stereo(index, t, svis, atlas, person)
            exposures["stereo"] = self.stereo_sensor.exposure_s

        # IMU samples with t_prev < t_k <= t: the previous frame's time, so packet k's samples
        # depend only on k (frame 0 gets the samples of one period before it, from t0 - T)
        imu = (tuple(self.imu(self.frame_time(index - 1, t0), t)) if self.imu is not None
               else ())
        truth = FrameTruth(index, t, T, T @ self.rig.body_from_color,
                           T @ self.rig.body_from_left, T @ self.rig.body_from_right,
                           np.asarray(pose.position, dtype=float),
                           np.asarray(pose.velocity, dtype=float), visible, exposures)
        return SensorPacket(t, stereo_frame, color, imu), truth

    def stereo_frame(self, index: int, t0: float = 0.0) -> StereoFrame:
        """The empty room's stereo pair of step ``index`` alone: the pair that
        ``packet(index, t0, stereo=True, with_person=False)`` renders (the same noise streams
        and exposure), without its colour camera, which costs ~40 % of such a frame (15 of
        41 ms CPU at 320 x 240 stereo, 256 x 256 colour): the closed loop's VIO-only steps."""
        t = self.frame_time(index, t0)
        svis = self._stereo_visibility(t, self.world_from_body(t), None)
        return self._stereo(index, t, svis, self.background_atlas(
            self.camera_options.texture_detail), None)

    def _stereo_visibility(self, t: float, T: F64, geometry: PersonGeometry | None
                           ) -> list[Visibility]:
        so = self.sensor_options.stereo
        return [self._visibility(self.stereo_camera, mount, t, T, so.rolling_shutter_row_s,
                                 so.rolling_shutter_bands, geometry)
                for mount in (self.rig.body_from_left, self.rig.body_from_right)]

    def _stereo(self, index: int, t: float, svis: list[Visibility], atlas: RadianceAtlas,
                person: PersonPose | None) -> StereoFrame:
        grey = []
        for side, v in zip(("left", "right"), svis, strict=True):
            lum = self._radiance(v, atlas, person, grey=True)
            if side == "left":  # one exposure for the pair, metered on the left image
                self.stereo_sensor.expose(lum)
            grey.append(self.stereo_sensor.capture(lum, self.rng(index, side))[..., 0])
        return StereoFrame(t, grey[0], grey[1])

    def run(self, frames: int, t0: float = 0.0, stereo: bool | None = None,
            with_person: bool = True) -> Iterator[tuple[SensorPacket, FrameTruth]]:
        """Render ``frames`` consecutive camera steps of a new episode."""
        self.reset()
        for k in range(frames):
            yield self.packet(k, t0, stereo, with_person)

    def static_truth(self) -> dict[str, Any]:
        """Ground truth that does not change over an episode (intrinsics, mounting, planes)."""
        rig = self.rig
        return {"seed": self.seed, "scene": self.scene.name,
                "rate_hz": self.camera_options.rate_hz,
                "color": {"intrinsics": self.color_camera.as_dict(),
                          "body_from_camera": rig.body_from_color.tolist(),
                          "sensor": self.color_sensor.truth()},
                "stereo": {"intrinsics": self.stereo_camera.as_dict(),
                           "baseline_m": rig.baseline_m,
                           "body_from_left": rig.body_from_left.tolist(),
                           "body_from_right": rig.body_from_right.tolist(),
                           "sensor": self.stereo_sensor.truth()},
                "planes": {str(k): plane_truth_dict(p) for k, p in sorted(self.planes.items())},
                "depth": {"units": "m", "kind": "z-depth in the OpenCV camera frame",
                          "invalid": 0.0},
                "plane_ids": {"invalid": -1}}

    def close(self) -> None:
        """Release the renderer's views."""
        self.renderer.close()
