"""Rebuild the simulator rig of a generated episode (for the Cramer-Rao bound of a trial).

A data set's manifest holds the generator's options (``missions.dataset.manifest_config``) and
every episode depends only on ``(seed, index, attempt)`` (the attempt is in its ``meta``), so
the room, the person, the walking path, the camera trajectory and the sensor can be built again
exactly as ``missions.dataset`` built them -- this module follows its ``_render_attempt``, step
for step, calling its helpers. The scenario is the one stored in the manifest
(``scenario_content``, written by ``missions.evaluate.framegen``) or else the scenario file,
whose sha256 may differ from the recorded one when the simulator gained options since
(recorded in ``notes``). Either way the result is checked against the episode's stored ground
truth (the person's position and the camera's pose at every step): a mismatch (the generator,
the simulator or the scenario changed since the data set was written) raises
``EpisodeRebuildError`` instead of bounding another trial.

The camera is the exception: a data set's episode stores the colour camera's pose at every
step, and the Fisher information of a frame needs only that pose, the room and the person. So
when the rebuilt camera trajectory no longer matches the stored poses (the trajectory
generator changed since, as it did between the held-out set's writing and now), the bound is
evaluated at the stored poses (``camera_error`` tells which; the runner records it) instead of
dropping the trial. The person and the room must still match (``check_truth``), and where the
episode stores its frames the rig's frame rendered at a stored pose must reproduce the stored one
(``frame_agreement``; measured on the held-out set: correlation 1.000 at the stored poses, 0.5-0.7
at the rebuilt ones).
The sensor's read noise is the episode's recorded ``meta.read_noise_e`` where present (it is
drawn after the trajectory options, whose draws may change with the generator).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from missions.errors import MissionsError

#: Manifest ``config`` keys that are not generator options.
_NOT_OPTIONS = ("generator", "scenario_name", "scenario_sha256", "frames", "scenario_content")


class EpisodeRebuildError(MissionsError):
    """An episode's simulation cannot be rebuilt as it was generated."""


def generate_options(config: dict[str, Any]) -> Any:
    """The ``GenerateOptions`` a data set was written with (from its manifest's config)."""
    from missions.dataset import GenerateOptions

    if config.get("generator") != "missions.dataset":
        raise EpisodeRebuildError("the data set was not written by missions.dataset: its "
                                  "episodes' simulations cannot be rebuilt")
    import pydantic

    try:
        return GenerateOptions.model_validate(
            {k: v for k, v in config.items() if k not in _NOT_OPTIONS})
    except pydantic.ValidationError as err:  # the generator's options changed
        raise EpisodeRebuildError(f"the data set's generator options no longer validate: "
                                  f"{err}") from None


class RigBuilder:
    """Builds episodes' rigs of one data set, one room (light transport) at a time."""

    def __init__(self, config: dict[str, Any]):
        from missions import dataset as ds

        self.ds = ds
        self.opts = generate_options(config)
        self.notes: list[str] = []
        content = config.get("scenario_content")
        if content is not None:
            import pydantic

            from sim.scenario import Scenario

            try:
                self.base = Scenario.model_validate(content)
            except pydantic.ValidationError as err:
                raise EpisodeRebuildError(f"the data set's stored scenario no longer validates: "
                                          f"{err.errors()[0]['msg']}") from None
        else:
            self.base = ds.load_base_scenario(self.opts)
            want = config.get("scenario_sha256")
            if want is not None and ds.scenario_digest(self.base) != want:
                self.notes.append(f"scenario {self.opts.scenario!r} differs from the one the "
                                  "data set was generated with (sha256); each rebuilt trial is "
                                  "checked against its stored truth")
        self.cache = ds._CACHE  # the generator's own (one-room) cache

    def _flight_scene(self, scene: Any) -> Any:
        """The scene as the generator's trajectory sees it (older generators: the scene)."""
        f = getattr(self.ds, "flight_scene", None)
        return f(scene) if f is not None else scene

    def rig(self, index: int, meta: dict[str, Any]) -> Any:
        """Episode ``index``'s ``SimRig`` (as ``missions.dataset._render_attempt`` built it)."""
        from sim import world
        from sim.paths import make_path
        from sim.person import Person
        from sim.rig import SimRig
        from sim.trajectory import make_trajectory

        ds, opts = self.ds, self.opts
        attempt = int(meta.get("attempt", 0))
        sc, _ = ds._scene_scenario(self.base, opts, index)
        scene, transport, renderer = self.cache.get(sc)
        ep_seed = ds.episode_seed(opts, index, attempt)
        choice = np.random.default_rng([opts.seed, ds.CHOICE_STREAM, 1, index, attempt])
        motion = ds.MOTIONS[int(choice.choice(len(ds.MOTIONS), p=opts.motion.probabilities()))]
        traj_opts = ds._trajectory_options(self.base, motion, choice)
        read_noise = float(choice.uniform(*opts.read_noise_e))
        read_noise = float(meta.get("read_noise_e", read_noise))  # as recorded
        sensor = sc.sensor.model_copy(update={"color": sc.sensor.color.model_copy(
            update={"read_noise_e": read_noise})})
        path = make_path(scene, sc.path, world.rng_for(ep_seed, world.STREAM_PATH))
        person = Person(path, sc.person, world.rng_for(ep_seed, world.STREAM_PERSON))
        trajectory = make_trajectory(self._flight_scene(scene), traj_opts, sc.duration,
                                     world.rng_for(ep_seed, world.STREAM_TRAJECTORY))
        if meta.get("episode_seed") not in (None, ep_seed) or \
                meta.get("motion") not in (None, motion):
            raise EpisodeRebuildError(f"episode {index}: seed or motion differ from the stored "
                                      "meta: the generator changed since it was written")
        return SimRig(scene, transport, person, trajectory, sc.camera, sensor, ep_seed,
                      renderer=renderer)


def check_truth(rig: Any, t: np.ndarray, position: np.ndarray, index: int,
                world_from_camera: np.ndarray | None = None, tol_m: float = 1e-3) -> None:
    """Raise ``EpisodeRebuildError`` unless the rig's person walks the stored trajectory (and
    its colour camera flies the stored poses, when given)."""
    got = np.array([np.asarray(rig.person.pose(float(x)).position, float)[:2] for x in t])
    err = float(np.max(np.linalg.norm(got - np.asarray(position)[:, :2], axis=1)))
    if not err <= tol_m:
        raise EpisodeRebuildError(f"episode {index}: the rebuilt person is {err:.3f} m off the "
                                  "stored trajectory (the generator changed since)")
    if world_from_camera is not None:
        err = camera_error(rig, t, world_from_camera)
        if not err <= tol_m:
            raise EpisodeRebuildError(f"episode {index}: the rebuilt camera is {err:.3f} off "
                                      "the stored poses (the generator changed since)")


def camera_error(rig: Any, t: np.ndarray, world_from_camera: np.ndarray) -> float:
    """Largest element-wise difference between the rig's colour-camera poses at ``t`` and the
    stored ``world_from_camera`` (S, 4, 4)."""
    cams = np.array([rig.camera_poses(float(x))["color"] for x in t])
    return float(np.max(np.abs(cams - np.asarray(world_from_camera))))


#: Least correlation between a frame rendered at a stored pose and the stored frame.
MIN_FRAME_AGREEMENT = 0.98


def frame_agreement(rig: Any, t: float, world_from_camera: np.ndarray, frame: np.ndarray,
                    seed: int = 0) -> float:
    """Correlation between the rig's colour frame at ``t`` rendered with the camera at
    ``world_from_camera`` (exposure metered on it, one noise draw, area-averaged to the stored
    size) and the stored ``frame`` (rows, cols, C) in [0, 1]: ~1 when the room, the person, the
    sensor and the pose are those the episode was generated with (the exposure, metered at
    t = 0 by the generator, only scales it)."""
    from missions.evaluate.framegen import downsample

    pose = np.asarray(world_from_camera, np.float64)
    rig.camera_poses = lambda _t: {"color": pose}  # SimRig.view renders where this says
    try:
        view = rig.view(float(t))
    finally:
        del rig.camera_poses
    sensor = rig.color_sensor
    sensor.start_episode()
    sensor.expose(view.radiance)
    image = sensor.capture(view.radiance, np.random.default_rng(seed))
    sensor.start_episode()
    stored = np.asarray(frame, np.float32)
    mine = downsample(image, stored.shape[:2]).astype(np.float32).reshape(stored.shape)
    return float(np.corrcoef(mine.ravel(), stored.ravel())[0, 1])
