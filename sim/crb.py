"""Forward-model Fisher information and the Cramér–Rao bound on the hidden person's position.

The parameter is the person's floor position ``theta = (x, y)`` (world frame, m). A camera
frame is a vector of pixel measurements ``z_i ~ N(mu_i(theta), sigma_i^2)``, independent across
pixels and channels, so its Fisher information is

    F = sum_i  J_i^T J_i / sigma_i^2,      J_i = d mu_i / d theta   (1 x 2 per pixel, channel)

and ``Cov(theta_hat) >= F^-1`` for any unbiased estimator (the Cramér–Rao bound). Here

- ``mu_i`` is the *mean signal in electrons* of the colour camera: the light transport's
  radiance textures with the person (``sim.transport``), composed through the renderer exactly
  as the rig composes a frame (fine albedo detail included), times the sensor's optics and
  photo-conversion (``sim.sensor``: vignetting, f-number, QE, exposure). ``J`` comes from
  central differences of the transport with the person's whole body moved by ``+-step_m`` along
  x and y (the textures are linear in what the renderer does with them, so differencing the
  textures and composing once is the same as composing twice and differencing);
- ``sigma_i^2`` is the sensor's noise at that mean: photon shot noise (variance = mean), dark
  current, read noise, and the 8-bit quantisation of the stored code as a uniform error of one
  code step (``step^2 / 12``, the step taken through the sRGB/gamma encoding at that level, in
  electrons). Saturated pixels carry no information.

Choices (the paper gives no CRB; these are ours, written down):

- The bound is for an observer who knows the empty room (the background) exactly: it bounds
  what the person's change of the walls' brightness can tell, whatever the estimator.
- Only pixels that see relay walls count by default (``relay_only``): the pipeline reads relay
  walls. Pixels that show the person directly (through a doorway) are not modelled: the views
  are rendered without the person's geometry, so this is the bound of the NLOS signal alone.
- Over a trial the person moves: each frame has its own parameter, so the bound on the RMSE
  over the trial's frames is ``sqrt(mean_k trace(F_k^-1))`` (frame-wise, no motion prior; a
  tracker with a motion model can do better, a Bayesian bound would be lower).

Fast evaluation (the relay-wall planner's use): the textures' Jacobian depends on where the
person is, not on the camera, so :func:`texture_jacobian` is computed once per person position
and :func:`view_fisher` then costs one visibility pass per viewpoint. Rendering the view at a
lower ``sample_camera`` resolution and scaling by the pixel-count ratio evaluates the same
per-pixel information density on a coarser grid (the noise model stays the full-resolution
sensor's); the agreement is measured in ``tests/sim/test_crb.py``.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import numpy as np
import pydantic
from numpy.typing import NDArray

from perception.camera import PinholeCamera
from perception.config import Options
from sim.render import RadianceAtlas, SceneRenderer, Visibility, compose_radiance
from sim.scene import Capsule, PersonPose, Scene
from sim.sensor import SensorModel, encode

F32 = NDArray[np.float32]
F64 = NDArray[np.float64]


class CrbOptions(Options):
    """How the Fisher information is evaluated."""

    #: Half step (m) of the central differences of the transport in x and y.
    step_m: float = pydantic.Field(0.05, gt=0.0, le=0.5)
    #: Count the 8-bit quantisation as noise (one code step, uniform).
    quantisation: bool = True
    #: Count only pixels that see relay walls (the pipeline's input); False: every rect pixel.
    relay_only: bool = True


# ----------------------------------------------------------------------------- the person
def shifted_person(person: PersonPose, delta_xy: Sequence[float]) -> PersonPose:
    """The same body moved rigidly by ``delta_xy`` (m) on the floor."""
    d = np.array([float(delta_xy[0]), float(delta_xy[1]), 0.0])
    parts = tuple(Capsule(np.asarray(c.a, float) + d, np.asarray(c.b, float) + d, c.radius)
                  for c in person.parts)
    return PersonPose(parts, np.asarray(person.albedo, float).copy(),
                      np.asarray(person.position, float)[:2] + d[:2],
                      np.asarray(person.velocity, float).copy())


def person_at(person: PersonPose, position_xy: Sequence[float]) -> PersonPose:
    """The same body moved so that its floor position is ``position_xy``."""
    return shifted_person(person, np.asarray(position_xy, float)[:2]
                          - np.asarray(person.position, float)[:2])


# ----------------------------------------------------------------------------- textures
@dataclass(frozen=True)
class TextureJacobian:
    """d(radiance texture)/d(person x, y) of every texel (W m^-2 sr^-1 per m), flat in the
    transport's rect order (``transport.texel_offset``), at one person position."""

    position: F64
    dx: F32
    dy: F32

    def textures(self, transport, axis: int) -> dict[str, F32]:
        """The derivative along ``axis`` (0: x, 1: y) as per-rect (rows, cols, 3) textures."""
        flat = self.dx if axis == 0 else self.dy
        out = {}
        for k, r in enumerate(transport.scene.rects):
            g = transport.grids[r.name]
            lo, hi = int(transport.texel_offset[k]), int(transport.texel_offset[k + 1])
            out[r.name] = flat[lo:hi].reshape(g.rows, g.cols, 3)
        return out


def texture_jacobian(transport, person: PersonPose, step_m: float = 0.05,
                     relay: Iterable[str] | None = None) -> TextureJacobian:
    """Central-difference Jacobian of the transport's radiance textures with respect to the
    person's floor position (four transport evaluations)."""
    h = float(step_m)
    if not h > 0:
        raise ValueError(f"step_m must be positive, got {step_m}")
    relay = None if relay is None else list(relay)
    d = []
    for axis in (0, 1):
        e = np.zeros(2)
        e[axis] = h
        plus = transport.radiance_flat(shifted_person(person, e), relay)
        minus = transport.radiance_flat(shifted_person(person, -e), relay)
        d.append(((np.asarray(plus, np.float64) - minus) / (2 * h)).astype(np.float32))
    return TextureJacobian(np.asarray(person.position, float)[:2].copy(), d[0], d[1])


# ----------------------------------------------------------------------------- the sensor
def falloff(camera: PinholeCamera, exponent: float) -> F32:
    """Vignetting ``cos(theta)^p`` (H, W, 1) of a camera's pixels, as ``sim.sensor`` applies it
    (a function of the off-axis angle only, so any resolution of the same camera agrees)."""
    cos_theta = 1.0 / np.linalg.norm(camera.rays(), axis=-1)
    return (cos_theta ** exponent).astype(np.float32)[..., None]


def metered_exposure(sensor: SensorModel, radiance: NDArray, camera: PinholeCamera) -> float:
    """The exposure (s) ``sensor`` would meter on ``radiance`` (H, W, 3) seen by ``camera``, a
    camera of any resolution with the sensor's field of view (``SensorModel.metered_exposure``
    needs the sensor's own image size; this is its rule on another pixel grid)."""
    o = sensor.options
    per_s = float(np.mean(np.asarray(radiance, np.float32) * falloff(camera, o.vignetting_exponent)
                          * sensor.electrons_per_radiance_s))
    if per_s <= 0:
        return o.max_exposure_s
    t = o.ae_target * sensor.full_well / (o.gain * per_s)
    return float(min(max(t, o.min_exposure_s), o.max_exposure_s))


def noise_variance(sensor: SensorModel, electrons: NDArray, quantisation: bool = True) -> F64:
    """Per-pixel noise variance (e^2) at mean signal ``electrons`` (dark current included):
    shot noise, read noise and, optionally, the 8-bit code step as a uniform error."""
    o = sensor.options
    e = np.asarray(electrons, dtype=np.float64)
    var = np.full(e.shape, sensor.read_sigma ** 2)
    if o.shot_noise != "off":
        var += np.maximum(e, 0.0)
    if quantisation:
        scale = sensor.full_well / o.gain  # electrons per unit of linear full scale
        x = np.clip(e / scale, 0.0, 1.0)
        dx = 1e-4
        slope = (encode(np.minimum(x + dx, 1.0), o.encoding, o.gamma)
                 - encode(np.maximum(x - dx, 0.0), o.encoding, o.gamma)) / (
                     np.minimum(x + dx, 1.0) - np.maximum(x - dx, 0.0))
        step_e = scale / (255.0 * np.maximum(slope, 1e-9))  # electrons per 8-bit code
        var += step_e ** 2 / 12.0
    return var


def fisher_from_images(radiance: NDArray, d_dx: NDArray, d_dy: NDArray, mask: NDArray,
                       sensor: SensorModel, exposure_s: float, camera: PinholeCamera,
                       quantisation: bool = True) -> F64:
    """The 2x2 Fisher information (1/m^2) of one view from its radiance (H, W, C), the
    radiance's derivatives along x and y and a mask of the pixels that count; ``camera`` is
    the (possibly coarser) camera the images were rendered with."""
    o = sensor.options
    k = sensor.electrons_per_radiance_s * np.float32(exposure_s)
    f = falloff(camera, o.vignetting_exponent)
    m = np.asarray(mask, bool)
    e = (np.asarray(radiance, np.float32) * f * k)[m].astype(np.float64) + \
        o.dark_current_e_s * exposure_s
    jx = (np.asarray(d_dx, np.float32) * f * k)[m].astype(np.float64)
    jy = (np.asarray(d_dy, np.float32) * f * k)[m].astype(np.float64)
    w = 1.0 / noise_variance(sensor, e, quantisation)
    w[e >= sensor.full_well] = 0.0  # a saturated well reads the same whatever the person does
    return np.array([[np.sum(w * jx * jx), np.sum(w * jx * jy)],
                     [np.sum(w * jx * jy), np.sum(w * jy * jy)]])


# ----------------------------------------------------------------------------- views
@dataclass(frozen=True)
class FrameFisher:
    """The Fisher information of one frame about the person's floor position."""

    t: float
    position: F64
    fim: F64
    pixels: int
    exposure_s: float

    @property
    def crb_m(self) -> float:
        """``sqrt(trace(F^-1))``: the bound on the RMS 2D position error (m); inf if singular."""
        return crb_of(self.fim)

    @property
    def crb_mm(self) -> float:
        """The bound in millimetres."""
        return 1000.0 * self.crb_m


def crb_of(fim: NDArray) -> float:
    """``sqrt(trace(F^-1))`` of a 2x2 Fisher information (inf where it is singular)."""
    F = np.asarray(fim, dtype=float)
    det = F[0, 0] * F[1, 1] - F[0, 1] * F[1, 0]
    if not (np.all(np.isfinite(F)) and det > 1e-12 * max(np.trace(F) ** 2, 1e-300)):
        return math.inf
    return math.sqrt((F[0, 0] + F[1, 1]) / det)


def pair_information(fim_now: NDArray, fim_prev: NDArray, dt: float) -> F64:
    """Fisher information (4x4) of two frames ``dt`` apart about ``(X, V)``: the person's floor
    position at the later frame and its velocity over the step, with ``X_prev = X - V dt`` (what
    a difference image of the two frames measures: DPP-T's input)."""
    if not dt > 0:
        raise ValueError(f"dt must be positive, got {dt}")
    eye = np.eye(2)
    a_now = np.hstack([eye, np.zeros((2, 2))])
    a_prev = np.hstack([eye, -dt * eye])
    return (a_now.T @ np.asarray(fim_now, float) @ a_now
            + a_prev.T @ np.asarray(fim_prev, float) @ a_prev)


def velocity_bound_sq(fim_now: NDArray, fim_prev: NDArray, dt: float,
                      prior_position: NDArray | None = None,
                      prior_velocity: NDArray | None = None) -> float:
    """``trace`` of the velocity block of the (Bayesian) information's inverse, (m/s)^2.

    Without priors it is ``(trace(F_now^-1) + trace(F_prev^-1)) / dt^2``: the velocity from two
    frames is no better than the difference of two position estimates (inf where either frame's
    information is singular). With Gaussian priors of the position and the velocity (their
    inverse covariances) it is the van Trees bound of that pair."""
    J = pair_information(fim_now, fim_prev, dt)
    if prior_position is not None:
        J[:2, :2] += np.asarray(prior_position, float)
    if prior_velocity is not None:
        J[2:, 2:] += np.asarray(prior_velocity, float)
    if not np.all(np.isfinite(J)):
        return math.inf
    w = np.linalg.eigvalsh(J)
    if not w[0] > 1e-12 * max(w[-1], 1e-300):
        return math.inf
    return float(np.trace(np.linalg.inv(J)[2:, 2:]))


def relay_mask(scene: Scene, vis: Visibility, relay_only: bool = True) -> NDArray[np.bool_]:
    """Pixels that see relay walls (or any rect when ``relay_only`` is False)."""
    ids = vis.ids
    if not relay_only:
        return (ids >= 0) & (ids < len(scene.rects))
    relay = np.array([r.relay for r in scene.rects] + [False, False])
    return relay[ids]  # -1 (nothing) and len(rects) (person) index the False tail


def view_fisher(scene: Scene, transport, renderer: SceneRenderer, sensor: SensorModel,
                world_from_camera: NDArray, jacobian: TextureJacobian,
                sample_camera: PinholeCamera | None = None, exposure_s: float | None = None,
                detail=None, options: CrbOptions | None = None, t: float = math.nan
                ) -> FrameFisher:
    """The Fisher information of the colour camera at ``world_from_camera`` (OpenCV) about a
    person at ``jacobian.position``.

    ``sample_camera`` (default: the sensor's camera) is where the images are rendered; a
    coarser one with the same field of view evaluates the same information density on fewer
    pixels, scaled by the pixel-count ratio. ``exposure_s`` None meters on this view's empty
    room, as the sensor's auto-exposure would on a first frame (its fixed exposure when the
    auto-exposure is off). ``detail`` is the rig's fine
    albedo detail (``SimRig.detail``), None renders without it.
    """
    o = options or CrbOptions()
    cam = sample_camera or sensor.camera
    vis = renderer.visibility(cam, np.asarray(world_from_camera, float), None)
    zero = np.zeros(3)
    background = compose_radiance(vis, RadianceAtlas(scene.rects, transport.background, detail),
                                  zero, scene.ambient)
    dx = compose_radiance(vis, RadianceAtlas(scene.rects, jacobian.textures(transport, 0),
                                             detail), zero, zero)
    dy = compose_radiance(vis, RadianceAtlas(scene.rects, jacobian.textures(transport, 1),
                                             detail), zero, zero)
    mask = relay_mask(scene, vis, o.relay_only)
    if exposure_s is not None:
        exposure = float(exposure_s)
    elif sensor.options.auto_exposure == "off":
        exposure = float(sensor.options.exposure_s)
    else:
        exposure = metered_exposure(sensor, background, cam)
    fim = fisher_from_images(background, dx, dy, mask, sensor, exposure, cam, o.quantisation)
    ratio = (sensor.camera.width * sensor.camera.height) / (cam.width * cam.height)
    return FrameFisher(float(t), jacobian.position.copy(), fim * ratio,
                       round(float(mask.sum()) * ratio), float(exposure))


def frame_fisher(rig, t: float, options: CrbOptions | None = None,
                 sample_camera: PinholeCamera | None = None,
                 exposure_s: float | None = None) -> FrameFisher:
    """The Fisher information of a ``SimRig``'s colour frame at time ``t`` about the person's
    floor position (the person and the camera where the rig has them at ``t``)."""
    o = options or CrbOptions()
    person = rig.person.pose(t)
    jac = texture_jacobian(rig.transport, person, o.step_m)
    return view_fisher(rig.scene, rig.transport, rig.renderer, rig.color_sensor,
                       rig.camera_poses(t)["color"], jac, sample_camera, exposure_s,
                       rig.detail, o, t)


@dataclass(frozen=True)
class TrialFisher:
    """The frames of one trial and the bound over it."""

    frames: tuple[FrameFisher, ...]

    @property
    def crb_m(self) -> float:
        """``sqrt(mean_k trace(F_k^-1))``: the bound on the trial's RMS position error (m)."""
        if not self.frames:
            return math.inf
        return math.sqrt(float(np.mean([f.crb_m ** 2 for f in self.frames])))

    @property
    def crb_mm(self) -> float:
        """The trial bound in millimetres."""
        return 1000.0 * self.crb_m

    @property
    def static_crb_m(self) -> float:
        """The bound if the person stood still over the trial (information summed)."""
        return crb_of(sum((f.fim for f in self.frames), np.zeros((2, 2))))

    @property
    def velocity_crb_m_s(self) -> float:
        """RMS over consecutive frame pairs of the two-frame velocity bound (m/s; inf with
        fewer than two frames or a singular frame): see :func:`velocity_bound_sq`."""
        pairs = list(zip(self.frames[:-1], self.frames[1:], strict=True))
        if not pairs:
            return math.inf
        return math.sqrt(float(np.mean([velocity_bound_sq(b.fim, a.fim, b.t - a.t)
                                        for a, b in pairs])))


def trial_fisher(rig, times: Iterable[float], options: CrbOptions | None = None,
                 sample_camera: PinholeCamera | None = None) -> TrialFisher:
    """Frame-wise Fisher information over a trial; the exposure is metered once, on the first
    frame, as the rig's ``episode`` auto-exposure does."""
    frames: list[FrameFisher] = []
    exposure = None
    for t in times:
        f = frame_fisher(rig, float(t), options, sample_camera, exposure)
        exposure = f.exposure_s
        frames.append(f)
    return TrialFisher(tuple(frames))
