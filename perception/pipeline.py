"""The perception pipeline: sensor packets in, the hidden person's estimate out.

``PerceptionPipeline.step(packet)`` composes the stages on one camera step:

1. pose: the stereo MSCKF (``perception.vio``) on EVERY packet, at camera rate -- or, for
   ablations, the ground-truth pose handed in (``pose_source = "truth"``);
2. at the estimation rate only (the paper's 2 Hz; ``estimation_rate_hz``), on the packet
   whose time reaches the next estimation time: the relay-wall front-end
   (``perception.planes``: detect -> track -> rectify -> difference, so the difference images
   span consecutive *estimation* steps, as in the paper), the NLOS network on the largest
   usable planes (``perception.nlos``), and fusion with the Kalman tracker
   (``perception.fusion``);
3. a typed :class:`PipelineStep`: the pose, the walls and patches, the per-plane estimates,
   the fused person estimate and the wall-clock seconds each stage took.

Pure computation: no I/O and no clock of its own -- results depend only on the packets (the
stage timings are measured with ``time.perf_counter`` for reports, never used). The same code
runs in the closed loop, on a replayed recording and in evaluation.

Choices where the paper is silent (written down):

- Estimation times are ``k / estimation_rate_hz`` on the run clock; a packet is an estimation
  step when its time reaches the next one (so a camera rate that is not a multiple still
  gives the right mean rate, and a late packet still counts). A packet without a colour frame
  on an estimation step is flagged ``no_color`` and the step is skipped.
- Planes handed to the network: those the network can read (at least one patch of valid
  pixels), in the checkpoint's ``plane_order`` (perception.nlos.selection: walls facing and
  nearest the hidden space's centre first, or the paper's largest first), at most
  ``nlos.planes_per_step`` (default: the checkpoint's own ``planes_per_step``, three).
- While VIO (re-)initialises its pose is flagged unhealthy; the plane front-end then keeps the
  wall IDs but makes no patches, and fusion only predicts.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any, Literal, Protocol

import numpy as np
import pydantic
from numpy.typing import NDArray

from perception.camera import StereoRig
from perception.config import Options
from perception.errors import InputError
from perception.fusion import FusionOptions, PersonFuser
from perception.nlos.options import InferOptions
from perception.nlos.selection import plane_order
from perception.planes.frontend import PlanesFrontend, PlanesResult
from perception.planes.options import PlanesOptions
from perception.types import PersonEstimate, PlaneEstimate, PlanePatch, PoseEstimate, SensorPacket
from perception.vio import StereoMsckf, VioOptions

F64 = NDArray[np.float64]

#: Covariance reported with a ground-truth pose (rotation rad^2, position m^2): "exact".
TRUTH_COV = np.eye(6) * 1e-8


class NlosStageOptions(Options):
    """How the NLOS network is run inside the pipeline."""

    #: One torch thread by default: the network shares the machine with rendering, VIO and
    #: the vehicle, and torch's thread pool spins against them (measured on this 2-core
    #: machine under load: 7.7 ms per 3-plane step of the small preset on one thread, 675 ms
    #: on two).
    infer: InferOptions = InferOptions(threads=1)
    #: Planes per step fed to the network; None: the checkpoint's ``planes_per_step``.
    planes_per_step: int | None = pydantic.Field(None, ge=1, le=64)
    #: World (x, y) of the hidden space's centre (m), from the scene / floor plan: the prior a
    #: ``center_offset`` network predicts offsets from (None: the checkpoint's own fallback).
    hidden_center: tuple[float, float] | None = None


class PipelineOptions(Options):
    """The whole pipeline, one section per stage (``[vio]``, ``[planes]``, ``[nlos]``,
    ``[fusion]``), validated once at the edge."""

    #: Planes + NLOS + fusion run at this rate (Hz, run clock); VIO runs on every packet.
    estimation_rate_hz: float = pydantic.Field(2.0, gt=0.0, le=100.0)
    #: "vio": the stereo MSCKF; "truth": the pose handed to ``step`` (ablations, benchmarks).
    pose_source: Literal["vio", "truth"] = "vio"
    vio: VioOptions = VioOptions()
    planes: PlanesOptions = PlanesOptions()
    nlos: NlosStageOptions = NlosStageOptions()
    fusion: FusionOptions = FusionOptions()


def echo_options(options: pydantic.BaseModel, prefix: str = "") -> str:
    """One ``section.field = value`` line per leaf option (the start-up echo)."""
    lines = []
    for name in type(options).model_fields:
        value = getattr(options, name)
        key = f"{prefix}{name}"
        if isinstance(value, pydantic.BaseModel):
            lines.append(echo_options(value, key + "."))
        else:
            lines.append(f"{key} = {value!r}")
    return "\n".join(lines)


class PlaneEstimator(Protocol):
    """What the pipeline needs of the NLOS network (``perception.nlos.infer.NlosEstimator``)."""

    opts: Any

    def usable(self, patch: PlanePatch) -> bool: ...

    def estimate(self, patches: list[PlanePatch]) -> list[PlaneEstimate]: ...


@dataclass(frozen=True)
class PipelineStep:
    """What one camera step produced.

    ``pose`` is the step's pose (VIO or truth); the rest is filled on estimation steps only:
    ``planes`` (the front-end's walls, patches and flags), ``estimates`` (per plane, in each
    wall's frame), ``person`` (the fused estimate at ``t``; None until the first usable plane).
    ``timings`` holds the wall-clock seconds of each stage run (``vio``, ``planes``, ``nlos``,
    ``fusion``, ``total``).
    """

    t: float
    pose: PoseEstimate | None
    estimation: bool = False
    planes: PlanesResult | None = None
    patches: tuple[PlanePatch, ...] = ()
    estimates: tuple[PlaneEstimate, ...] = ()
    person: PersonEstimate | None = None
    timings: dict[str, float] = field(default_factory=dict)
    flags: tuple[str, ...] = ()


class PerceptionPipeline:
    """VIO -> planes -> NLOS network -> fusion over a stream of sensor packets."""

    def __init__(self, rig: StereoRig, estimator: PlaneEstimator,
                 options: PipelineOptions | None = None,
                 initial_pose: F64 | None = None) -> None:
        self.rig = rig
        self.options = o = options or PipelineOptions()
        self.estimator = estimator
        self.vio = StereoMsckf(rig, o.vio, initial_pose) if o.pose_source == "vio" else None
        self.planes = PlanesFrontend(rig, o.planes)
        self.fuser = PersonFuser(o.fusion)
        per_step = o.nlos.planes_per_step
        if per_step is None:
            per_step = int(getattr(getattr(estimator, "opts", None), "planes_per_step", 3))
        self.planes_per_step = per_step
        if o.nlos.hidden_center is not None and hasattr(estimator, "set_hidden_center"):
            estimator.set_hidden_center(o.nlos.hidden_center)
        self._next_estimation: float | None = None
        self.last_person: PersonEstimate | None = None
        self.last_pose: PoseEstimate | None = None

    @classmethod
    def from_checkpoint(cls, rig: StereoRig, checkpoint: str, options: PipelineOptions | None
                        = None, initial_pose: F64 | None = None) -> PerceptionPipeline:
        """A pipeline around the NLOS checkpoint at ``checkpoint`` (CheckpointError if bad)."""
        from perception.nlos.infer import NlosEstimator  # torch: only when a model is used

        o = options or PipelineOptions()
        return cls(rig, NlosEstimator(checkpoint, o.nlos.infer), o, initial_pose)

    def warm_up(self) -> None:
        """Run the network once on a synthetic plane (first-call costs: allocation, kernel
        selection), so the first real estimation step is not late by them. No state changes."""
        net = getattr(getattr(self.estimator, "opts", None), "net", None)
        n = 2 * int(getattr(net, "patch", 32))
        img = np.full((n, n, 3), 0.2, np.float32)
        patch = PlanePatch(plane_id=-1, t=0.0, image=img, diff=np.zeros_like(img),
                           valid=np.ones((n, n), bool), world_from_plane=np.eye(4),
                           size_m=(n * 0.03, n * 0.03), size_px=(n, n),
                           relative=np.zeros_like(img))
        if self.estimator.usable(patch):
            self.estimator.estimate([patch] * self.planes_per_step)

    # ------------------------------------------------------------------ schedule
    @property
    def period_s(self) -> float:
        """Seconds between estimation steps."""
        return 1.0 / self.options.estimation_rate_hz

    @property
    def next_estimation_t(self) -> float | None:
        """Run-clock time of the next estimation step (None: the next packet is one)."""
        return self._next_estimation

    def is_estimation_time(self, t: float, after: float | None = None) -> bool:
        """Whether a packet at ``t`` would be an estimation step (the first packet is one);
        with ``after``: once the packet at that time (before ``t``) has been stepped."""
        nxt = self._next_estimation
        if after is not None and (nxt is None or after >= nxt - 1e-6):
            nxt = self._estimation_after(after)
        return nxt is None or t >= nxt - 1e-6

    def _estimation_after(self, t: float) -> float:
        """The estimation time that follows an estimation step at ``t``."""
        rate = self.options.estimation_rate_hz
        return float((np.floor((t + 1e-6) * rate) + 1.0) / rate)

    def _advance_schedule(self, t: float) -> None:
        self._next_estimation = self._estimation_after(t)

    # ------------------------------------------------------------------ one step
    def step(self, packet: SensorPacket, true_pose: F64 | None = None) -> PipelineStep:
        """Run the pipeline on one packet; ``true_pose`` (world_from_body) is needed with
        ``pose_source = "truth"`` and ignored otherwise."""
        if not isinstance(packet, SensorPacket):
            raise InputError(f"expected a SensorPacket, got {type(packet).__name__}")
        t = float(packet.t)
        timings: dict[str, float] = {}
        flags: list[str] = []
        t_start = time.perf_counter()
        pose = self._pose(packet, true_pose)
        timings["vio"] = time.perf_counter() - t_start
        if pose is not None:
            self.last_pose = pose
        if not self.is_estimation_time(t):
            timings["total"] = time.perf_counter() - t_start
            return PipelineStep(t, pose, timings=timings)
        self._advance_schedule(t)
        if packet.color is None:
            timings["total"] = time.perf_counter() - t_start
            return PipelineStep(t, pose, True, timings=timings, flags=("no_color",))

        t0 = time.perf_counter()
        planes = self.planes.process(packet.color, packet.stereo, pose)
        timings["planes"] = time.perf_counter() - t0
        flags.extend(planes.flags)

        t0 = time.perf_counter()
        chosen = self._choose(planes.patches)
        estimates = tuple(self.estimator.estimate(chosen)) if chosen else ()
        timings["nlos"] = time.perf_counter() - t0
        if not chosen:
            flags.append("no_usable_planes")

        t0 = time.perf_counter()
        person = self.fuser.update(t, estimates)
        timings["fusion"] = time.perf_counter() - t0
        if person is not None:
            self.last_person = person
        timings["total"] = time.perf_counter() - t_start
        return PipelineStep(t, pose, True, planes, tuple(chosen), estimates, person, timings,
                            tuple(flags))

    def _pose(self, packet: SensorPacket, true_pose: F64 | None) -> PoseEstimate | None:
        if self.vio is not None:
            return self.vio.process(packet)
        if true_pose is None:
            raise InputError("pose_source = 'truth' needs the true pose of every packet "
                             "(true_pose)")
        T = np.asarray(true_pose, dtype=float)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            raise InputError("true_pose: expected a finite 4x4 world_from_body matrix")
        return PoseEstimate(float(packet.t), T, np.zeros(3), TRUTH_COV.copy(), True, "truth")

    def _choose(self, patches: tuple[PlanePatch, ...]) -> list[PlanePatch]:
        """The patches the network reads, in its ``plane_order``, at most ``planes_per_step``."""
        usable = [p for p in patches if self.estimator.usable(p)]
        if not usable:
            return []
        opts = getattr(self.estimator, "opts", None)
        centre = None
        if getattr(opts, "plane_order", "largest") == "hidden_first" and \
                hasattr(self.estimator, "prior_center"):
            centre = self.estimator.prior_center()
        order = plane_order([p.world_from_plane for p in usable], [p.size_m for p in usable],
                            [int(np.count_nonzero(p.valid)) for p in usable], centre)
        return [usable[i] for i in order[:self.planes_per_step]]
