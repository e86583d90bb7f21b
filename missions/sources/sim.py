"""``SimSource``: the simulated building seen from where the autopilot says the vehicle is.

A scenario gives the scene, the light transport, the hidden person and the sensors
(``sim.rig.SimRig.from_scenario``); the vehicle (any :class:`flight.vehicle.Vehicle`: the
built-in SITL, PX4 SITL or a real PX4) gives the motion:

- the cameras render from the pose the autopilot REPORTS: every telemetry sample
  (``VehicleState``, world ENU / body FLU) goes into an ``InterpolatedPoseSource`` that drives
  the rig, so the frame at time t shows the building from the reported pose interpolated to t;
- the IMU samples are the vehicle's HIGHRES_IMU (``ImuReading``), not the simulator's IMU
  model: VIO integrates exactly what the autopilot measured.

Clocks: the run clock starts at ``start()``, ``t_run = t_vehicle - clock_offset_s``; camera
step k is at ``k / rate_hz`` on it (the person walks on it from 0). A step is complete once
a pose sample and an IMU sample at or after its time have arrived, so frames are never
rendered from extrapolated poses (the loop is then one telemetry period behind the vehicle,
~33 ms at PX4's 30 Hz LOCAL_POSITION_NED).

``read(k, full=False)`` (a VIO-only step) renders only the stereo pair of the empty room (no
light transport, no colour camera): the stereo pair of a hidden person's room is the same to
VIO, and the colour frame is only read at the estimation rate.

``prefetch(k, full)`` renders step k on the source's render thread while the caller works on
the step before (the closed loop runs perception on step k-1 meanwhile); ``read(k, full)``
then takes that frame. A prefetch that the read does not ask for is waited for and dropped
(rendering is deterministic per step, so nothing else changes); the IMU samples are always
collected by ``read``.

Where the frames are rendered (``SimSourceOptions.render_process``): in this process, by
``sim_rig`` (the render kernels and the GL pass release the GIL, the rest of the rendering
holds it against the loop's perception), or in a child process of its own
(:class:`missions.sources.render_worker.RenderWorker`, truly beside the loop on a second
core): the render thread then waits for the step's telemetry as before, sends the child the
pose samples that arrived since its last request, and blocks in the pipe (the GIL released)
until the frame comes back. The child builds its own rig from the same scenario while this
process builds ``sim_rig`` (which the relay-wall planner uses: scene, transport, renderer,
colour sensor); ``sim_rig``'s sensors mirror the child's exposures after every frame.
``sim_rig``'s light transport is then built on first use (``SimRig.from_scenario(
lazy_transport=True)``), or at once, beside the child's rig, with ``preload_transport`` (the
relay-wall planner's flights): a fixed-planner flight never loads it (the default scenario's
parent, at its first frame: 6.6-7.5 s of CPU and 543 MB instead of 10.3-11.3 s and 767 MB,
``pathfinder fly --planner fixed --speed 4``). The
frames are the same pixel for pixel either way (tests/missions/test_render_worker.py);
``last_render_s`` is the child's rendering time.

Cameras on the ground: the autopilot reports the body (IMU) at floor level when landed, so
the cameras are mounted ``camera_height_m`` above the body origin (default 0.1 m, a small
quadrotor's camera height), so they do not sit in the floor before take-off.
"""

from __future__ import annotations

import collections
import dataclasses
import logging
import math
import threading
import time
from concurrent.futures import Future, ThreadPoolExecutor
from typing import Annotated, Any

import numpy as np
import pydantic
from numpy.typing import NDArray

from missions.errors import MissionsError
from missions.sources.base import SourceInfo, SourceStep, SourceTruth
from missions.sources.render_worker import (
    PoseSamples,
    RenderWorker,
    mirror_sensors,
    render_step,
    rig_fingerprint,
    warm_up_rig,
)
from perception.config import Options
from perception.types import ImuSample, SensorPacket
from sim.trajectory import BodyState, InterpolatedPoseSource

F64 = NDArray[np.float64]
log = logging.getLogger(__name__)


#: One image side (pixels), within the renderer's limits (sim.render's camera options): the
#: overrides below reach the cameras by ``model_copy``, which does not validate again.
_Side = Annotated[int, pydantic.Field(gt=0, le=8192)]


class SimSourceOptions(Options):
    """How the simulated source renders."""

    #: Cameras mounted this far above the body origin (m, body z): see the module docstring.
    camera_height_m: float = pydantic.Field(0.1, ge=0.0, le=1.0)
    #: Override the scenario's stereo resolution (width, height), e.g. (320, 240) to keep up.
    stereo_size: tuple[_Side, _Side] | None = None
    #: Override the scenario's colour resolution (width, height).
    color_size: tuple[_Side, _Side] | None = None
    #: Telemetry samples kept for interpolation (at 30 Hz: over two minutes).
    max_pose_samples: int = pydantic.Field(4096, ge=16)
    #: Render two frames before the run (compiles the kernels, warms the transport), so the
    #: first real frame is not late by the compilation time (with ``render_process``: in the
    #: child, whose rig renders the frames).
    warm_up: bool = True
    #: Render the frames in a child process (see the module docstring) instead of on a thread
    #: of this one, which shares the GIL with the loop's perception. Measured on this
    #: project's 2 shared cores (``pathfinder bench fly --json --repeat 2``, interleaved
    #: on/off pairs): in five quiet pairs both kept up (449-460 frames, none skipped), lag
    #: max 0.14-0.19 s on against 0.16-0.25 s off; in two pairs in a slow phase of the host,
    #: 380/411 and 420/445 frames processed on against 360/375 and 425/373 off (of ~455),
    #: perception_load 0.89-1.03 against 0.99-1.16; beside one busy process no difference;
    #: on a host overloaded by other work (load average 5-7) on lost (1.49 against 0.88).
    #: Costs: start-up 2-3 s longer (two rigs, partly overlapped), ~7 % more CPU in all (the
    #: child's rig, pickling the frames), ~650 MB more memory (less with the fixed planner,
    #: whose flights leave out the parent's light transport). Off here (a library default:
    #: a source for a few frames need not start a process); on in ``pathfinder fly``'s
    #: configuration, whose flights it speeds up.
    render_process: bool = False


class _LockedPoses:
    """The interpolated reported poses, safe against the telemetry thread's appends; with
    ``forward``, the samples also queue for a render process's own pose source."""

    def __init__(self, max_samples: int, forward: bool = False) -> None:
        self.poses = InterpolatedPoseSource(max_samples)
        self.lock = threading.Lock()
        self.last_t = -math.inf
        # the child keeps the last max_samples samples too: older ones need not travel
        self._new: collections.deque[tuple[float, F64, F64]] | None = \
            collections.deque(maxlen=max_samples) if forward else None

    def append(self, t: float, world_from_body: F64, velocity: F64) -> None:
        with self.lock:
            if t > self.last_t:  # telemetry stamps are ms: skip a repeated stamp
                self.poses.append(t, world_from_body, velocity)
                self.last_t = t
                if self._new is not None:
                    self._new.append((t, np.array(world_from_body, float),
                                      np.array(velocity, float)))

    def take_new(self) -> PoseSamples:
        """The samples appended since the last call: times (n,), poses (n, 4, 4), velocities
        (n, 3)."""
        with self.lock:
            new = list(self._new or ())
            if self._new is not None:
                self._new.clear()
        if not new:
            return np.zeros(0), np.zeros((0, 4, 4)), np.zeros((0, 3))
        t, T, v = zip(*new, strict=True)
        return np.array(t, float), np.stack(T), np.stack(v)

    def state(self, t: float) -> BodyState:
        with self.lock:
            return self.poses.state(t)


def with_cameras(scenario: Any, options: SimSourceOptions) -> Any:
    """The scenario with the source's camera mounting height and resolution overrides."""
    cam = scenario.camera
    h = options.camera_height_m
    color = cam.color.model_copy(update={"offset_m": (cam.color.offset_m[0],
                                                      cam.color.offset_m[1],
                                                      cam.color.offset_m[2] + h)})
    stereo = cam.stereo.model_copy(update={"left_offset_m": (
        cam.stereo.left_offset_m[0], cam.stereo.left_offset_m[1],
        cam.stereo.left_offset_m[2] + h), "enabled": True})
    if options.color_size is not None:
        color = color.model_copy(update=dict(zip(("width", "height"), options.color_size)))
    if options.stereo_size is not None:
        stereo = stereo.model_copy(update=dict(zip(("width", "height"), options.stereo_size)))
    camera = cam.model_copy(update={"color": color, "stereo": stereo})
    return scenario.model_copy(update={"camera": camera})


def render_scenario(scenario: Any, rig: Any = None) -> Any:
    """The scenario a render process builds its rig from: the source's, with a given rig's
    cameras, sensors and seed (a given rig's own, which the in-process source renders with)."""
    if rig is None:
        return scenario
    return scenario.model_copy(update={"camera": rig.camera_options,
                                       "sensor": rig.sensor_options, "seed": rig.seed})


class SimSource:
    """Rendered camera steps of a scenario, driven by a vehicle's telemetry and IMU."""

    def __init__(self, scenario: Any, vehicle: Any, options: SimSourceOptions | None = None,
                 rig: Any = None, preload_transport: bool = True) -> None:
        """``preload_transport=False`` (with ``render_process``): leave ``sim_rig``'s light
        transport to its first use, which only the relay-wall planner makes (see the module
        docstring); rendering in this process always needs it at once."""
        from sim.rig import SimRig  # the scene generator and transport: only when simulating

        self.options = o = options or SimSourceOptions()
        self.vehicle = vehicle
        self.scenario = with_cameras(scenario, o)
        self._poses = _LockedPoses(o.max_pose_samples, forward=o.render_process)
        # started first: the child builds its rig while this process builds its own
        self._worker = RenderWorker(render_scenario(self.scenario, rig), o.max_pose_samples,
                                    o.warm_up) if o.render_process else None
        try:
            #: The simulator behind the source (scene, transport, person, sensors); with
            #: ``render_process`` it renders no frames and its sensors mirror the child's.
            self.sim_rig = rig if rig is not None else SimRig.from_scenario(
                self.scenario, pose_source=self._poses, lazy_transport=o.render_process)
            if self._worker is not None:
                if preload_transport:
                    self.sim_rig.transport  # noqa: B018 - built now, beside the child's rig
                self._check_worker(self._worker.wait_ready())
        except BaseException:
            if self._worker is not None:
                self._worker.close()
            raise
        self.sim_rig.pose_source = self._poses
        self.sim_rig.imu = None  # the IMU is the vehicle's, added per read
        self.rig = self.sim_rig.rig
        scene = self.sim_rig.scene
        hs = scene.hidden_space
        self.info = SourceInfo("sim", float(self.sim_rig.camera_options.rate_hz), True,
                               (hs.lo[:2].copy(), hs.hi[:2].copy()))
        self.clock_offset_s = math.nan
        self._imu: list[tuple[float, F64, F64]] = []
        self._imu_lock = threading.Lock()
        self._last_imu_t = -math.inf
        self._cond = threading.Condition()
        self._subs: list[Any] = []
        self._last_index: int | None = None
        self._started = False
        #: Wall seconds the last :meth:`read` waited for its step's telemetry (idle time, not
        #: rendering: a caller that paces itself by the cost of a step leaves it out).
        self.last_wait_s = 0.0
        #: Wall seconds the last read step's rendering took once its telemetry was there (the
        #: child's own time with ``render_process``), and whether it ran on the render thread
        #: (prefetched: beside the caller's work on the step before) or inside the read.
        self.last_render_s = 0.0
        self.last_prefetched = False
        self._render_thread: ThreadPoolExecutor | None = None
        self._prefetched: tuple[int, bool, Future] | None = None
        self._closing = False
        if o.warm_up and self._worker is None:  # a child warms its own rig: this one renders
            self.warm_up()                     # no frames then

    def _check_worker(self, ready: dict[str, Any]) -> None:
        """Refuse a render process whose rig would not render this process's frames."""
        assert self._worker is not None
        if ready.get("fingerprint") != rig_fingerprint(self.sim_rig):
            raise MissionsError("sim source: the render process built another rig than "
                                "this process's (scene, seed, cameras or sensors differ): "
                                "a given rig must be built from the source's scenario")
        log.debug("render process %s ready in %.2f s", self._worker.pid,
                  ready.get("start_s", math.nan))

    def warm_up(self) -> None:
        """Render a full and a VIO-only frame from the camera space's centre (not delivered)."""
        warm_up_rig(self.sim_rig, self._poses)

    # ------------------------------------------------------------------ telemetry
    def _on_state(self, s: Any) -> None:
        t = float(s.t) - self.clock_offset_s
        self._poses.append(t, np.asarray(s.world_from_body, float),
                           np.asarray(s.velocity, float))
        with self._cond:
            self._cond.notify_all()

    def _on_imu(self, m: Any) -> None:
        # on the nanosecond grid a recording stores (ROS stamps): a replay then hands VIO
        # the very same sample times, not ones rounded by up to 0.5 ns
        t = round((float(m.t) - self.clock_offset_s) * 1e9) / 1e9
        with self._imu_lock:
            if t <= self._last_imu_t:
                return  # out of order or repeated: VIO needs increasing times
            self._imu.append((t, np.asarray(m.accel, float), np.asarray(m.gyro, float)))
            self._last_imu_t = t
        with self._cond:
            self._cond.notify_all()

    # ------------------------------------------------------------------ protocol
    def start(self) -> None:
        """Fix the run clock at the vehicle's time now and subscribe to its telemetry."""
        if self._started:
            return
        t_vehicle = float(self.vehicle.vehicle_time)
        if not math.isfinite(t_vehicle):
            raise MissionsError("sim source: the vehicle has not reported its time yet "
                                "(connect and wait_ready first)")
        self.clock_offset_s = t_vehicle
        self.sim_rig.reset()
        if self._worker is not None:
            self._worker.reset()
        self._subs = [self.vehicle.subscribe(self._on_state),
                      self.vehicle.subscribe_imu(self._on_imu)]
        self._started = True

    def time_of(self, index: int) -> float:
        """Run-clock time of camera step ``index``."""
        return self.sim_rig.frame_time(int(index))

    def latest_index(self) -> int:
        """The newest step with a pose sample and an IMU sample at or after its time."""
        if not self._started:
            return -1
        with self._imu_lock:
            t_imu = self._last_imu_t
        t = min(self._poses.last_t, t_imu)
        if not math.isfinite(t) or t < 0:
            return -1
        rate = self.info.rate_hz
        k = math.floor(t * rate + 1e-9)
        return k if self.time_of(k) <= t + 1e-9 else k - 1

    def prefetch(self, index: int, full: bool = True, timeout_s: float = 10.0) -> None:
        """Start rendering camera step ``index`` on the render thread (as :meth:`read` would
        with these arguments); the next :meth:`read` of it takes the frame."""
        if not self._started:
            raise MissionsError("sim source: prefetch before start()")
        index = int(index)
        if self._last_index is not None and index <= self._last_index:
            return  # already read: nothing to prepare
        self._drop_prefetch()
        if self._render_thread is None:
            self._render_thread = ThreadPoolExecutor(1, thread_name_prefix="sim-render")
        self._prefetched = (index, bool(full),
                            self._render_thread.submit(self._render, index, bool(full),
                                                       timeout_s))

    def read(self, index: int, full: bool = True, timeout_s: float = 10.0) -> SourceStep:
        """Render camera step ``index`` (or take its prefetched frame) with the IMU samples
        since the last read step."""
        if not self._started:
            raise MissionsError("sim source: read before start()")
        index = int(index)
        if self._last_index is not None and index <= self._last_index:
            raise MissionsError(f"sim source: step {index} was asked after step "
                                f"{self._last_index}: steps are read in increasing order")
        pre = self._prefetched
        prefetched = pre is not None and pre[0] == index and pre[1] == bool(full)
        if prefetched:
            self._prefetched = None
            began = time.monotonic()
            packet, truth, ready_at, render_s = pre[2].result()
            # idle: the part of this wait before the step's telemetry had arrived (the render
            # thread may have waited for it before the read began), not the rendering after
            # (ready_at is None: the telemetry was complete when the rendering began)
            self.last_wait_s = 0.0 if ready_at is None else \
                min(max(ready_at - began, 0.0), time.monotonic() - began)
        else:
            self._drop_prefetch()
            began = time.monotonic()
            packet, truth, ready_at, render_s = self._render(index, bool(full), timeout_s)
            self.last_wait_s = 0.0 if ready_at is None else max(ready_at - began, 0.0)
        self.last_render_s = render_s
        self.last_prefetched = prefetched
        t = self.time_of(index)
        prev = self.time_of(index - 1) if self._last_index is None else \
            self.time_of(self._last_index)
        skipped = 0 if self._last_index is None else index - self._last_index - 1
        self._last_index = index
        with self._imu_lock:
            keep = [s for s in self._imu if s[0] > prev]
            imu = tuple(ImuSample(s[0], s[1], s[2]) for s in keep if s[0] <= t + 1e-9)
            self._imu = [s for s in keep if s[0] > t + 1e-9]
        return SourceStep(index, dataclasses.replace(packet, imu=imu), truth, skipped)

    def _drop_prefetch(self) -> None:
        """Wait for a prefetch nobody asked for and forget it (its errors too)."""
        pre, self._prefetched = self._prefetched, None
        if pre is not None:
            try:
                pre[2].result()
            except Exception as err:  # noqa: BLE001 - a frame nobody reads; a read of it
                log.debug("dropped prefetch of step %d: %s", pre[0], err)  # re-raises

    def _render(self, index: int, full: bool, timeout_s: float
                ) -> tuple[SensorPacket, SourceTruth, float | None, float]:
        """Wait for step ``index``'s telemetry, then render it: (packet without IMU, truth,
        the monotonic time the telemetry was complete -- None if it was on arrival --, the
        rendering's seconds)."""
        began = time.monotonic()
        deadline = began + timeout_s
        waited = False
        with self._cond:
            while self.latest_index() < index:
                waited = True
                if self._closing:
                    raise MissionsError(f"sim source: closed before step {index}'s telemetry")
                left = deadline - time.monotonic()
                if left <= 0:
                    raise MissionsError(
                        f"sim source: no telemetry/IMU up to t={self.time_of(index):.3f} s "
                        f"(run clock) within {timeout_s:g} s; last pose at "
                        f"{self._poses.last_t:.3f} s, last IMU at {self._last_imu_t:.3f} s")
                self._cond.wait(min(left, 0.05))
        # complete already: no idle time at all (not the few microseconds, or on a loaded
        # host the milliseconds, this check took)
        ready_at = time.monotonic() if waited else None
        if self._worker is not None:
            # blocks in the pipe, the GIL released, while the child renders
            step = self._worker.render(index, full, self._poses.take_new())
            # the parent's sensors as the child's: the active pilot plans with the exposure
            # this rig's colour sensor metered on the first frame
            mirror_sensors(self.sim_rig, step.exposures, step.metered)
            return step.packet, step.truth, ready_at, step.render_s
        # a VIO-only step is the empty room's stereo pair alone (SimRig.stereo_frame: the pair
        # SimRig.packet(index, with_person=False) renders, compared pixel for pixel in
        # tests/missions/test_sources_sim.py)
        rendering = time.monotonic()
        packet, truth = render_step(self.sim_rig, index, full)
        return packet, truth, ready_at, time.monotonic() - rendering

    def close(self) -> None:
        """Unsubscribe, stop the render thread and process, release the renderer
        (idempotent)."""
        for s in self._subs:
            s.cancel()
        self._subs = []
        with self._cond:  # a prefetch still waiting for telemetry gives up
            self._closing = True
            self._cond.notify_all()
        self._drop_prefetch()
        if self._render_thread is not None:
            self._render_thread.shutdown(wait=True)
            self._render_thread = None
        if self._worker is not None:
            self._worker.close()
        if self.sim_rig is not None:
            self.sim_rig.close()
