"""The relay-wall front-end: detect -> track -> rectify -> register -> difference, per frame.

``PlanesFrontend.process(color, stereo, pose)`` returns a :class:`PlanesResult`: the walls in
view with their persistent IDs and, for every wall seen in this step and the previous one,
a ``PlanePatch`` (rectified linear image, difference image, valid mask, ``world_from_plane``,
size in metres and pixels).

Choices where the paper is silent:
- a patch needs the previous step: ``diff`` spans exactly one call; a wall not seen in the
  previous call restarts (no patch this step) rather than differencing across a gap;
- each view is registered to its wall's running background before anything is compared
  (``perception.planes.register``; ``PlanesOptions.registration``): the shift found is folded
  into the rectifying homography and the wall sampled once more, so ``image``, ``diff`` and
  ``relative`` all see the corrected alignment (``TrackedPlane.shift_px`` records it);
- intensities are linear (the sensor's sRGB/gamma curve undone) and, with
  ``vignetting_exponent``, flat-fielded;
- ``image`` is masked by the current visibility; ``valid`` marks pixels seen in both steps
  (where ``diff`` is meaningful);
- ``size_px`` is (width, height) of the rectified image, in the order of ``size_m`` (u, v);
- bad input raises ``InputError`` (wrong sizes or types, time going backwards, stereo and
  colour out of sync, no depth source); a degraded but well-formed step is *flagged*
  (``PlanesResult.flags``): 'no_pose' (nothing detected), 'pose_unhealthy' (IDs kept by SIFT,
  no patches: rectifying with a bad pose would be silently wrong), 'insufficient_depth',
  'no_planes'.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from perception.camera import StereoRig
from perception.errors import InputError
from perception.planes.background import WallBackgrounds
from perception.planes.base import DetectedPlane, PlaneDetector
from perception.planes.detect import DepthPlaneDetector, color_camera
from perception.planes.difference import decode_lut, difference, place, to_linear
from perception.planes.options import PlanesOptions
from perception.planes.oracle import OraclePlaneDetector
from perception.planes.rectify import ImagePyramid, WallGrid, WallRectifier, world_from_plane
from perception.planes.register import register, trusted_shift
from perception.planes.track import PlaneTracker
from perception.planes.validate import check_color, check_detections, check_pose, check_stereo
from perception.types import ColorFrame, PlanePatch, PoseEstimate, SensorPacket, StereoFrame

F32 = NDArray[np.float32]
F64 = NDArray[np.float64]


@dataclass(frozen=True)
class TrackedPlane:
    """A wall in view this step: its ID, how it was associated ('new', 'plane', 'reacquire',
    'sift'), its detection, and -- when the pose allowed rectification -- its wall frame and
    the homography ``image_from_rect`` (3x3) from rectified pixels (col, row) to colour-image
    pixels used this step."""

    plane_id: int
    detection: DetectedPlane
    how: str
    world_from_plane: F64 | None = None
    image_from_rect: F64 | None = None
    grid: WallGrid | None = None
    #: The registration's shift (rectified pixels, col and row) the wall was sampled with.
    shift_px: tuple[float, float] = (0.0, 0.0)


@dataclass(frozen=True)
class PlanesResult:
    """One step's walls and patches; ``flags`` empty when the step was clean."""

    t: float
    planes: tuple[TrackedPlane, ...]
    patches: tuple[PlanePatch, ...]
    flags: tuple[str, ...] = ()

    @property
    def ok(self) -> bool:
        """True when nothing was flagged."""
        return not self.flags


@dataclass
class _Previous:
    image: F32
    valid: NDArray[np.bool_]
    grid: WallGrid
    step: int


def make_detector(rig: StereoRig, options: PlanesOptions) -> PlaneDetector:
    """The detector the options name."""
    if options.detector.kind == "oracle":
        return OraclePlaneDetector(rig, options.detector)
    return DepthPlaneDetector(rig, options.detector)


class PlanesFrontend:
    """Relay walls with persistent IDs, rectified, with difference images."""

    def __init__(self, rig: StereoRig, options: PlanesOptions | None = None,
                 detector: PlaneDetector | None = None) -> None:
        self.rig = rig
        self.options = options = options or PlanesOptions()
        self.color = color_camera(rig)
        self.detector = detector if detector is not None else make_detector(rig, options)
        m = options.detector.masks
        self.tracker = PlaneTracker(self.color, options.tracker,
                                    options.rectify.max_incidence_deg, m.max_range_m)
        self.rectifier = WallRectifier(self.color, options.rectify)
        self._lut = decode_lut(options.input_encoding, options.gamma)
        self._flat = None
        if options.vignetting_exponent > 0:
            gain = np.linalg.norm(self.color.rays(), axis=-1) ** options.vignetting_exponent
            self._flat = np.repeat((gain / gain.max()).astype(np.float32)[..., None], 3, -1)
        self._prev: dict[int, _Previous] = {}
        self.backgrounds = WallBackgrounds(options.background)
        self._shifts: dict[int, tuple[float, float]] = {}  # each wall's last registration
        self._last_t: float | None = None
        self._step = -1

    def process_packet(self, packet: SensorPacket, pose: PoseEstimate | None) -> PlanesResult:
        """``process`` on a sensor packet (which must carry a colour frame)."""
        if packet.color is None:
            raise InputError("packet.color: the plane front-end needs the colour frame")
        return self.process(packet.color, packet.stereo, pose)

    def process(self, color: ColorFrame, stereo: StereoFrame | None,
                pose: PoseEstimate | None) -> PlanesResult:
        """One step: walls in view, their IDs, and their patches."""
        check_color(color, self.color)
        t = float(color.t)
        if self._last_t is not None and not t > self._last_t:
            raise InputError(f"color.t: frames must arrive in time order; got t={t} after "
                             f"t={self._last_t}")
        if stereo is not None:
            # Checked whenever given (not only when the detector uses it): a pair that does
            # not fit the rig means the rig or the stream is wrong.
            check_stereo(stereo, self.rig.left)
        if stereo is not None and abs(stereo.t - t) > self.options.max_sync_s:
            raise InputError(f"stereo.t: {stereo.t} is {abs(stereo.t - t):.3f} s from the "
                             f"colour frame's t={t} (max_sync_s={self.options.max_sync_s})")
        if pose is not None:
            check_pose(pose)
            if abs(pose.t - t) > self.options.max_sync_s:
                raise InputError(f"pose.t: {pose.t} is {abs(pose.t - t):.3f} s from the "
                                 f"colour frame's t={t}")
        self._last_t = t
        self._step += 1
        step = self._step
        grey = cv2.cvtColor(color.image, cv2.COLOR_RGB2GRAY)
        if pose is None:
            self.tracker.update(t, step, [], None, grey)
            return PlanesResult(t, (), (), ("no_pose",))
        flags: list[str] = []
        set_priors = getattr(self.detector, "set_priors", None)
        if set_priors is not None:
            set_priors([(tr.normal, tr.offset) for tr in self.tracker.live(t)])
        detections = self.detector.detect(color, stereo, pose)
        check_detections(detections, self.color)
        flags.extend(self.detector.last_flags)
        world_from_color = np.asarray(pose.world_from_body, float) @ self.rig.body_from_color
        healthy = bool(pose.healthy)
        if not healthy:
            flags.append("pose_unhealthy")
        assoc = self.tracker.update(t, step, detections, world_from_color if healthy else None,
                                    grey)
        planes: list[TrackedPlane] = []
        patches: list[PlanePatch] = []
        pyramid = None
        for a in assoc:
            if not healthy:
                planes.append(TrackedPlane(a.plane_id, a.detection, a.how))
                continue
            if pyramid is None:
                pyramid = ImagePyramid(self.linearise(color.image))
            track = self.tracker.tracks[a.plane_id]
            grid = self.rectifier.update_grid(track)
            image, valid = self.rectifier.rectify(track, grid, a.detection.mask, pyramid,
                                                  world_from_color)
            shift = self._registration(a.plane_id, image, valid, grid)
            if shift is not None:  # sampled again, once, with the pose's error corrected
                image, valid = self.rectifier.rectify(track, grid, a.detection.mask, pyramid,
                                                      world_from_color, shift)
            shift = shift or (0.0, 0.0)
            frame = world_from_plane(track, grid)
            H = self.rectifier.homography(track, grid, world_from_color, shift)
            planes.append(TrackedPlane(a.plane_id, a.detection, a.how, frame, H, grid, shift))
            relative = self.backgrounds.relative(a.plane_id, t, image, valid, grid)
            patch = self._patch(a.plane_id, t, step, image, valid, grid, frame, relative)
            if patch is not None:
                patches.append(patch)
        # Rectified history is kept only for walls seen now; others restart when seen again.
        seen = {p.plane_id for p in planes} if healthy else set()
        self._prev = {k: v for k, v in self._prev.items() if k in seen}
        self.backgrounds.prune(t)
        self._shifts = {k: v for k, v in self._shifts.items() if k in self.backgrounds}
        return PlanesResult(t, tuple(planes), tuple(patches), tuple(flags))

    def linearise(self, image: NDArray[np.uint8]) -> F32:
        """A colour frame's 8-bit codes as the linear, flat-fielded intensities the walls are
        rectified from."""
        return self.flat_field(to_linear(image, self._lut))

    def flat_field(self, linear: F32) -> F32:
        """Undo the colour camera's vignetting on a linear image, in place (when configured)."""
        if self._flat is not None:
            np.multiply(linear, self._flat, out=linear)
        return linear

    def rectify_onto(self, result: PlanesResult, linear: F32, pose: PoseEstimate
                     ) -> dict[int, tuple[F32, NDArray[np.bool_]]]:
        """Another linear image of the step ``result`` came from (e.g. a simulator's noise-free
        render), rectified onto the same walls exactly as that step's patches were: plane ID
        -> (image, valid). Call it before the next ``process``: it reads the live tracks."""
        world_from_color = np.asarray(pose.world_from_body, float) @ self.rig.body_from_color
        pyramid = ImagePyramid(np.asarray(linear, np.float32))
        out = {}
        for plane in result.planes:
            if plane.grid is None or plane.plane_id not in self.tracker.tracks:
                continue
            out[plane.plane_id] = self.rectifier.rectify(
                self.tracker.tracks[plane.plane_id], plane.grid, plane.detection.mask, pyramid,
                world_from_color, plane.shift_px)
        return out

    def _registration(self, pid: int, image: F32, valid: NDArray[np.bool_], grid: WallGrid
                      ) -> tuple[float, float] | None:
        """The shift that aligns this view of wall ``pid`` to its background (None: not
        registered -- off, no background yet, or not trusted)."""
        if not self.options.registration.enabled:
            return None
        ref = self.backgrounds.mean(pid, grid)
        if ref is None:
            return None
        o = self.options.registration
        last = self._shifts.get(pid, (0.0, 0.0))
        reg = register(image, valid, ref[0], ref[1], o, last)
        if reg is not None:  # (an untrusted one leaves the last as the next start)
            self._shifts[pid] = reg.shift_px
        return trusted_shift(reg, o)

    def _patch(self, pid: int, t: float, step: int, image: F32, valid: NDArray[np.bool_],
               grid: WallGrid, frame: F64, relative: F32) -> PlanePatch | None:
        """The patch of one wall (None on its first step or after a gap) and the history."""
        prev = self._prev.get(pid)
        self._prev[pid] = _Previous(image, valid, grid, step)
        if prev is None or prev.step != step - 1:
            return None
        prev_img, prev_valid = place(prev.image, prev.valid, prev.grid.offset_in(grid),
                                     grid.shape)
        diff, both = difference(image, valid, prev_img, prev_valid)
        if not both.any():
            return None
        rows, cols = grid.shape
        return PlanePatch(plane_id=pid, t=t, image=image, diff=diff, valid=both,
                          world_from_plane=frame, size_m=(cols * grid.res, rows * grid.res),
                          size_px=(cols, rows), relative=relative)
