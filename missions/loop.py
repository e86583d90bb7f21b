"""The closed loop: a vehicle flies while perception estimates the hidden person.

:class:`ClosedLoop` runs one flight on the run clock of its sensor source:

1. the source starts (the run clock's zero); for ``ground_s`` seconds the vehicle stands on
   the ground while VIO initialises on the still IMU;
2. the pilot (``missions.planner``: the mission as written, or the relay-wall planner) arms,
   takes off and flies; the loop calls it every camera step with the newest fused estimate;
3. every camera step: the source's packet (rendered from the reported pose, with the
   vehicle's IMU) -> :class:`perception.pipeline.PerceptionPipeline` (VIO at camera rate;
   planes, NLOS and fusion at the estimation rate); healthy VIO poses go back to the
   autopilot as external vision (ODOMETRY); the recorder sees every step; a status line shows
   vehicle time, mode, position, the person estimate's error against the truth (and the
   room-centre answer's), the real-time factor and the lag;
4. when the pilot has landed -- or on Ctrl-C, an error, or a finite source (a video file) that
   has no frame left: the vehicle lands first -- the loop waits (bounded) for the autopilot's
   auto-disarm, and the summary -- the figures of ``pathfinder fly --json``, and the vehicle's
   final state as its telemetry reports it (``vehicle_final``) -- goes to the recorders.
   In flight, SIGINT sets a flag the loop checks every camera step (a KeyboardInterrupt could
   be swallowed by whatever library the main thread is in); it is ignored while landing and
   while the recorders write (a second Ctrl-C must not leave the vehicle in the air or the
   recording half-written).

Pacing (our design choice, measured by ``pathfinder bench fly``): the vehicle runs on its own
clock (real time, or ``--speed K``) and is never paused; the loop follows it and *drops
VIO-only frames* when it cannot keep up, never an estimation frame (difference images keep
their spacing), and VIO still gets every IMU sample (the source delivers the skipped steps'
IMU with the next frame; VIO bridges the frame gap with the IMU):

- the lag rule: more than ``max_lag_frames`` steps behind (a burst), the loop jumps to the
  newest complete step, but never past the next estimation step;
- decimation (``decimate``, off by default): from the measured cost of its VIO-only and
  estimation frames and the vehicle's measured speed, the loop processes every s-th camera
  frame, s the smallest divisor of camera rate / estimation rate (1, 2, 5, 10 at 20 and
  2 Hz, so the estimation frames stay on the grid) whose cost fits ``load_target`` of the
  wall clock: VIO then sees evenly spaced frames. Off, because it processes fewer frames
  than the loop can: in three paired runs of ``pathfinder bench fly`` (2 shared cores) the
  lag rule alone processed 338 / 389 / 428 of ~460 frames against 268 / 304 / 324 with
  decimation, VIO's position RMSE was 0.106 / 0.067 / 0.049 m against 0.118 / 0.098 /
  0.081 m, and the lag stayed below 0.4 s (0.32 s with decimation).

The cost is a coarser VIO frame rate (``frames_skipped``, ``vio_stride``); if even the
estimation steps cannot keep up, the lag grows and is reported (``lag_s``): then fly slower
(``--speed`` < 1) or lower the resolution. After the landing the loop *catches up*
(``catch_up``): it processes the camera steps up to the touch-down it had not reached yet,
with the same frame rules, so the estimates and the report cover the whole flight
(``caught_up_s``: how far behind it was); the pilot steered by the late estimates meanwhile.

Real-time factor: ``realtime_factor`` is perception's pace -- run-clock seconds of camera
steps processed per wall second of the loop, catching up included (1 at ``--speed 1``: it
kept up; below the vehicle's speed-up: it fell behind); ``vehicle_rate`` is the vehicle
clock's pace (its speed-up, as measured); ``perception_load`` the wall seconds of rendering +
perception per camera second if every frame were processed (below 1: keeps up without
dropping a frame), with a source that renders the next frame on its own thread while the loop
works on this one counted at the pace of the slower of the two (:func:`step_cost`;
``stage_ms.render`` is the rendering alone). All are measured on the machine at hand.
"""

from __future__ import annotations

import contextlib
import logging
import math
import selectors
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections import Counter
from collections.abc import Iterator
from concurrent.futures import Future
from dataclasses import dataclass, field
from typing import Any, Self, TextIO

import numpy as np
import pydantic
from numpy.typing import NDArray

from missions.errors import MissionsError
from missions.lifetime import death_signal
from missions.recording_api import NullRecorder, Recorder, RunInfo
from missions.sources.base import SensorSource, SourceTruth
from perception.config import Options
from perception.pipeline import PerceptionPipeline, PipelineStep, echo_options
from perception.planes.register import shift_stats
from perception.types import PoseEstimate

F64 = NDArray[np.float64]
log = logging.getLogger(__name__)


class LoopOptions(Options):
    """Pacing and side effects of the closed loop."""

    #: Drop VIO-only frames when the loop is more than this many camera steps behind.
    max_lag_frames: int = pydantic.Field(2, ge=0)
    #: Process every s-th camera frame when the measured cost says the loop cannot keep up
    #: with every one (see the module docstring); False: only the lag rule drops frames.
    decimate: bool = False
    #: Decimation keeps the loop's measured busy time below this fraction of the wall clock.
    load_target: float = pydantic.Field(0.85, gt=0.0, le=1.0)
    #: Run-clock seconds on the ground before the pilot starts (VIO's static initialisation).
    ground_s: float = pydantic.Field(1.5, ge=0.0)
    #: Wall seconds a landing waits for a pilot still starting (uploading, arming) to finish.
    pilot_start_timeout_s: float = pydantic.Field(30.0, gt=0.0)
    #: Send healthy VIO poses to the autopilot as external vision (ODOMETRY).
    vision_odometry: bool = True
    #: Wall seconds between status lines.
    status_period_s: float = pydantic.Field(0.5, gt=0.0)
    #: Vehicle seconds the flight may take before the loop lands the vehicle and gives up.
    flight_timeout_s: float = pydantic.Field(900.0, gt=0.0)
    #: Wall seconds to wait for a camera step's telemetry before the link counts as lost.
    read_timeout_s: float = pydantic.Field(15.0, gt=0.0)
    #: After the landing, process the camera steps up to it that the loop could not keep up
    #: with (every estimation step; the report then covers the whole flight).
    catch_up: bool = True
    #: Vehicle seconds to wait, once landed, for the autopilot's auto-disarm (PX4's
    #: COM_DISARM_LAND: 2 s) before the final state is recorded (0: do not wait).
    disarm_wait_s: float = pydantic.Field(4.0, ge=0.0)


# ============================================================================ metrics
@dataclass
class _Series:
    """What the loop keeps of every estimation step (for the report)."""

    t: list[float] = field(default_factory=list)
    estimate: list[list[float]] = field(default_factory=list)  # x, y, vx, vy (NaN: none)
    truth: list[list[float]] = field(default_factory=list)     # x, y, vx, vy (NaN: unknown)
    planes: list[list[int]] = field(default_factory=list)
    vehicle: list[list[float]] = field(default_factory=list)   # x, y, z, yaw (telemetry)


def step_cost(total_s: float, read_s: float, source: Any) -> float:
    """Wall seconds a camera step costs the loop's pace: what limits how many steps a second
    it can process, not how long one step takes from its telemetry to its estimate.

    The time a read waited for the step's telemetry is idle (a source that is ahead of the
    vehicle waits; counted as cost, it made the loop think it could afford only every 10th
    frame: 179 of 378 ms per step in the default fly). A frame that a source rendered on its
    own thread (``last_prefetched``) while the loop worked on the step before is
    overlapped: the pace is set by the slower of the two, ``max(loop's work, rendering)``
    (2 cores; the contention between them is in both wall times). Rendered inside the read,
    the two add up. Sources that render nothing report no ``last_render_s``.
    """
    wait = float(getattr(source, "last_wait_s", 0.0) or 0.0)
    render = getattr(source, "last_render_s", None)
    if render is None or not getattr(source, "last_prefetched", False):
        return total_s - wait
    return max(total_s - read_s, float(render))


def rmse(a: F64, b: F64) -> float:
    """Root-mean-square Euclidean distance of the rows of ``a`` and ``b`` (NaN when empty)."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    if len(a) == 0:
        return math.nan
    return float(np.sqrt(np.mean(np.sum((a - b) ** 2, axis=1))))


def tracking_errors(series: _Series, centre_xy: F64 | None) -> dict[str, float]:
    """RMSE of position (mm) and velocity (mm/s) over the estimation steps that have both an
    estimate and the truth, of always answering the hidden space's centre (mm) and of always
    answering "standing still" (mm/s: the floor for the velocity)."""
    est, tru = np.array(series.estimate).reshape(-1, 4), np.array(series.truth).reshape(-1, 4)
    ok = np.all(np.isfinite(est), axis=1) & np.all(np.isfinite(tru), axis=1)
    out = {"rmse_x_mm": 1000 * rmse(est[ok, :2], tru[ok, :2]),
           "rmse_v_mm_s": 1000 * rmse(est[ok, 2:], tru[ok, 2:]),
           "centre_rmse_x_mm": math.nan,
           "still_rmse_v_mm_s": 1000 * rmse(np.zeros((int(ok.sum()), 2)), tru[ok, 2:]),
           "scored_steps": int(ok.sum())}
    if centre_xy is not None:
        c = np.broadcast_to(np.asarray(centre_xy, float), (int(ok.sum()), 2))
        out["centre_rmse_x_mm"] = 1000 * rmse(c, tru[ok, :2])
    return out


def _finite(x: Any) -> Any:
    """JSON-safe: NaN/inf floats become None (recursively)."""
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    if isinstance(x, dict):
        return {k: _finite(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_finite(v) for v in x]
    return x


@contextlib.contextmanager
def _sigint_held() -> Iterator[None]:
    """SIGINT ignored inside (main thread only; elsewhere signals cannot be set): for landing
    and for writing the recording after a first Ctrl-C."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    old = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, old)


@contextlib.contextmanager
def _sigint_requested() -> Iterator[threading.Event]:
    """An event that SIGINT sets (main thread only; elsewhere it never fires), checked once a
    camera step: a Ctrl-C then always reaches the loop, even when it arrives inside a library
    that turns a KeyboardInterrupt into something else or swallows it."""
    stop = threading.Event()
    if threading.current_thread() is not threading.main_thread():
        yield stop
        return
    old = signal.signal(signal.SIGINT, lambda *_: stop.set())
    try:
        yield stop
    finally:
        signal.signal(signal.SIGINT, old)


# ============================================================================ the loop
class ClosedLoop:
    """One flight: source -> pipeline -> vehicle (external vision) and pilot, recorded."""

    def __init__(self, vehicle: Any, source: SensorSource, pipeline: PerceptionPipeline,
                 pilot: Any, recorder: Recorder | None = None,
                 options: LoopOptions | None = None, status: TextIO | None = None,
                 run_options: dict[str, Any] | None = None,
                 initial_pose: F64 | None = None) -> None:
        self.vehicle, self.source, self.pipeline, self.pilot = vehicle, source, pipeline, pilot
        self.initial_pose = None if initial_pose is None else np.asarray(initial_pose, float)
        self.recorder = recorder or NullRecorder()
        self.options = options or LoopOptions()
        self.status = status
        self.run_options = run_options or {}
        self.series = _Series()
        self.events: list[tuple[float, str, str]] = []
        self._walls: Counter[int] = Counter()
        self._shifts: list[float] = []
        self._timing: dict[str, list[float]] = {}
        self._vio_err: list[float] = []
        self._vio_healthy = 0
        self._odometry_sent = 0
        self._frames = 0
        self._skipped = 0
        self._planned: int | None = None  # the step prefetched for the next iteration
        self._lags: list[float] = []
        self._busy_s = 0.0
        self._cost: dict[bool, list[float]] = {True: [], False: []}  # estimation step or not
        self._cpu: dict[bool, list[float]] = {True: [], False: []}   # the same, CPU seconds
        self._ema: dict[bool, float | None] = {True: None, False: None}
        self.stride = 1
        self._strides: list[int] = []
        self._last_status = -math.inf
        self._last_truth: SourceTruth | None = None
        self._t_last = 0.0       # run-clock time of the last step processed
        self._caught_up_s = 0.0  # run-clock seconds processed after the landing
        self._wall0 = self._veh0 = math.nan
        self._t_flight0: float | None = None
        self._t_done: float | None = None
        self._pilot_start: Future | None = None
        self._tty = bool(getattr(status, "isatty", lambda: False)())

    # ------------------------------------------------------------------ events
    def event(self, kind: str, message: str = "") -> None:
        """Record a flight event (run clock) and pass it to the recorder."""
        t = self._run_time()
        self.events.append((t, kind, message))
        log.info("flight event %s %s", kind, message)
        self.recorder.event(t, kind, message)
        if self.status is not None and kind not in ("current",):
            clear = "\r\033[K" if self._tty else ""
            self._print(f"{clear}[{t:7.2f} s] {kind} {message}".rstrip() + "\n")

    def _run_time(self) -> float:
        off = self.source.clock_offset_s
        t = self.vehicle.vehicle_time
        return float(t - off) if math.isfinite(off) and math.isfinite(t) else math.nan

    # ------------------------------------------------------------------ run
    def run(self) -> dict[str, Any]:
        """Fly; return the summary (also given to the recorder). Ctrl-C lands first."""
        o = self.options
        src = self.source
        self.pilot.on_event = self.event
        src.start()
        info = RunInfo(src.rig, src.info, src.clock_offset_s,
                       {**self.run_options, "pipeline": echo_options(self.pipeline.options)},
                       getattr(self.pilot, "mission", None), self.pilot.name,
                       self.initial_pose)
        self.recorder.start(info)
        wall0, veh0 = time.monotonic(), float(self.vehicle.vehicle_time)
        self._wall0, self._veh0 = wall0, veh0
        self._t_flight0: float | None = None
        self._t_done: float | None = None
        interrupted, error = False, None
        try:
            with _sigint_requested() as stop:
                k = self._fly(stop)
            self._t_done = float(self.vehicle.vehicle_time)
            if o.catch_up and not getattr(src, "exhausted", False):
                self._catch_up(k)
        except KeyboardInterrupt:
            interrupted = True
            self.event("interrupted", "Ctrl-C: landing")
            self._land()
        except BaseException as err:
            error = err
            self.event("error", str(err))
            self._land("after the error")
            raise
        finally:
            with _sigint_held():  # a second Ctrl-C must not lose the recording
                if self._t_done is None:
                    self._t_done = float(self.vehicle.vehicle_time)
                # the loop's work, catching up included (not the wait for the disarm)
                wall = time.monotonic() - wall0
                veh = float(self.vehicle.vehicle_time) - veh0
                if self._t_flight0 is not None:
                    self._wait_disarmed()
                summary = self._summary(wall, veh, self._t_flight0, interrupted, error)
                if self._tty:
                    self._print("\n")
                self.recorder.close(summary)
                self.summary = summary
        return summary

    def _fly(self, stop: threading.Event) -> int:
        """The camera steps until the pilot is done (KeyboardInterrupt once ``stop`` is set);
        returns the last step's index."""
        o, src = self.options, self.source
        k = -1
        while not self.pilot.done:
            if stop.is_set():
                raise KeyboardInterrupt
            k = self._advance(k)
            state = self._process(k)
            t_flight0 = self._t_flight0
            if t_flight0 is None and self._t_last >= o.ground_s:
                self._start_pilot()
                self._t_flight0 = t_flight0 = float(self.vehicle.vehicle_time)
            if t_flight0 is not None and self._pilot_started():
                self.pilot.update(float(self.vehicle.vehicle_time), self.pipeline.last_person,
                                  self.vehicle.latest())
                if self.vehicle.vehicle_time - t_flight0 > o.flight_timeout_s:
                    raise MissionsError(f"the flight took more than {o.flight_timeout_s:g} "
                                        "s of vehicle time: landing and giving up")
            self._show(state)
            if getattr(src, "exhausted", False) and not self.pilot.done:
                # a video file (or a recording) has no frame left: nothing more to see
                self.event("source_ended", "the camera source has no more frames: landing")
                self._land("after the source ended")
                break
        return k

    def _start_pilot(self) -> None:
        """Start the pilot (arm, uploads, take-off) on a thread of its own: the commands'
        round trips -- 1.7 s for the fixed pilot's geofence and mission uploads on the
        built-in SITL, longer over a radio -- would stall the camera steps, and the loop then
        ran 2 s behind for the next 5 s of the flight."""
        started: Future = Future()

        def run() -> None:
            try:
                self.pilot.start()
            except BaseException as err:  # noqa: BLE001 - re-raised on the loop's thread
                started.set_exception(err)
            else:
                started.set_result(None)

        self._pilot_start = started
        threading.Thread(target=run, name="pilot-start", daemon=True).start()

    def _pilot_started(self, wait_s: float = 0.0) -> bool:
        """Whether the pilot's start has finished (waiting up to ``wait_s``); its error, if
        it failed, is raised here."""
        started = self._pilot_start
        if started is None:
            return False
        try:
            started.result(timeout=wait_s)
        except TimeoutError:
            return False
        return True

    def _process(self, k: int) -> Any:
        """Camera step ``k``: read, perception, figures, recorder; returns the telemetry."""
        o, src = self.options, self.source
        started, cpu0 = time.monotonic(), time.process_time()
        step = src.read(k, self.pipeline.is_estimation_time(src.time_of(k)), o.read_timeout_s)
        read_s = time.monotonic() - started
        self._prefetch(k, float(step.packet.t))
        true_pose = step.truth.world_from_body if step.truth is not None else None
        out = self.pipeline.step(step.packet, true_pose)
        cost = step_cost(time.monotonic() - started, read_s, src)
        render = getattr(src, "last_render_s", None)
        if render is not None:
            self._timing.setdefault("render", []).append(float(render))
        self._busy_s += cost
        self._cost[out.estimation].append(cost)
        self._cpu[out.estimation].append(time.process_time() - cpu0)
        e = self._ema[out.estimation]
        self._ema[out.estimation] = cost if e is None else 0.8 * e + 0.2 * cost
        if (self._frames + 1) % 10 == 0:  # re-decide every ten frames processed
            self._update_stride(self._wall0, self._veh0)
        self._frames += 1
        self._skipped += step.skipped
        self._t_last = float(step.packet.t)
        if not self._caught_up_s:  # after the landing the vehicle's clock runs on: no lag
            self._lags.append(self._run_time() - step.packet.t)
        state = self.vehicle.latest()
        self._after_step(step, out, state)
        return state

    def _prefetch(self, k: int, t: float) -> None:
        """Let a source that can (the simulator) render the step after ``k`` while perception
        works on ``k``; that step is then the loop's next (decided now, with the pacing
        figures of now: a stride change or a lag jump takes effect one step later)."""
        prefetch = getattr(self.source, "prefetch", None)
        self._planned = None
        if prefetch is None:
            return
        self._planned = nxt = self._next_index(k)
        prefetch(nxt, self.pipeline.is_estimation_time(self.source.time_of(nxt), after=t),
                 self.options.read_timeout_s)

    def _advance(self, k: int) -> int:
        """The next camera step: the prefetched one, else the pacing rules' choice."""
        planned, self._planned = self._planned, None
        return self._next_index(k) if planned is None else planned

    def _catch_up(self, k: int) -> None:
        """After the landing: the camera steps up to it that the loop has not processed yet
        (it ran behind), with the same frame rules, so the estimates cover the whole flight;
        the pilot is done and steers nothing."""
        end = self._last_step_before_done()
        behind = self.source.time_of(end) - self._t_last if end > k else 0.0
        if behind <= 0.0:
            return
        if behind >= self.pipeline.period_s:  # more than the usual last step or two
            self.event("catching_up", f"perception is {behind:.1f} s behind the landing: "
                                      "processing the camera steps up to it")
        self._caught_up_s = behind
        while True:
            k = self._advance(k)
            if k > end:
                break
            state = self._process(k)
            self._show(state)
            if getattr(self.source, "exhausted", False):
                break

    def _last_step_before_done(self, wait_s: float = 0.5) -> int:
        """The newest camera step the source has, once it has the step at the moment the
        pilot was done (the telemetry of that moment arrives a period later, ~33 ms); the
        wait is bounded, for sources whose clock is not the vehicle's."""
        src = self.source
        offset = float(getattr(src, "clock_offset_s", math.nan))
        if self._t_done is None or not math.isfinite(offset):
            return src.latest_index()
        want = math.floor((self._t_done - offset) * src.info.rate_hz + 1e-9)
        deadline = time.monotonic() + wait_s
        while src.latest_index() < want and time.monotonic() < deadline:
            time.sleep(0.01)
        return src.latest_index()

    def _land(self, why: str = "after the interruption") -> None:
        """Land the vehicle (if it flies), tolerating a second failure; the event says where
        the telemetry has it afterwards (on the ground or not, armed or not)."""
        # A second Ctrl-C while landing would leave the vehicle in the air, so SIGINT is
        # ignored until it is down (or the pilot's bounded landing wait gives up).
        with _sigint_held():
            self._land_now(why)

    def _land_now(self, why: str) -> None:
        try:
            if self._pilot_start is not None and not self._pilot_start.done():
                # mid-start (uploading, arming, taking off): let it finish, then land
                with contextlib.suppress(Exception):
                    self._pilot_start.result(timeout=self.options.pilot_start_timeout_s)
            s = self.vehicle.latest()
            if s is not None and s.in_air:
                self.pilot.abort()
                s = self.vehicle.latest()
                if s is not None and not s.in_air:
                    self.event("landed", f"{why}: on the ground at "
                               f"({s.position[0]:.2f}, {s.position[1]:.2f}, "
                               f"{s.position[2]:.2f}), {'armed' if s.armed else 'disarmed'}")
                else:
                    self.event("error", f"landing {why}: the vehicle still reports flying")
        except Exception as err:  # noqa: BLE001 - reported, the summary is still written
            log.error("landing %s failed: %s", why, err)
            self.event("error", f"landing {why} failed: {err}")

    def _wait_disarmed(self) -> None:
        """On the ground and still armed: wait (bounded) for the auto-disarm, then say so."""
        wait = getattr(self.vehicle, "wait_until", None)
        if wait is None or self.options.disarm_wait_s <= 0:
            return
        try:
            s = self.vehicle.latest()
            if s is None or s.in_air or not s.armed:
                return
            wait(lambda: (x := self.vehicle.latest()) is not None and not x.armed or None,
                 self.options.disarm_wait_s, "auto-disarm after landing")
            self.event("disarmed", "on the ground")
        except Exception as err:  # noqa: BLE001 - reported in the final state
            log.warning("the vehicle did not disarm after landing: %s", err)

    def _final_state(self) -> dict[str, Any] | None:
        """The vehicle as its telemetry reports it when the loop ends (None: no telemetry)."""
        try:
            s = self.vehicle.latest()
        except Exception:  # noqa: BLE001 - a lost link: nothing to report
            return None
        if s is None:
            return None
        mode = getattr(s.mode, "value", s.mode)
        return {"t": float(s.t) - float(self.source.clock_offset_s)
                if math.isfinite(self.source.clock_offset_s) else math.nan,
                "in_air": bool(s.in_air), "armed": bool(s.armed), "mode": str(mode),
                "position": [float(x) for x in s.position]}

    def _strides_allowed(self) -> list[int]:
        """Frame strides that keep every estimation frame: the divisors of the camera rate's
        ratio to the estimation rate (1, 2, 5, 10 for 20 and 2 Hz)."""
        ratio = self.source.info.rate_hz / self.pipeline.options.estimation_rate_hz
        n = round(ratio)
        if n < 1 or abs(ratio - n) > 1e-6:
            return [1]
        return [d for d in range(1, n + 1) if n % d == 0]

    def _update_stride(self, wall0: float, veh0: float) -> None:
        """The smallest stride whose measured cost per vehicle second fits the load target at
        the vehicle's measured speed (vehicle seconds per wall second)."""
        c_est, c_vio = self._ema[True], self._ema[False]
        wall = time.monotonic() - wall0
        if not self.options.decimate or c_est is None or c_vio is None or wall < 1.0:
            return
        speed = max((self.vehicle.vehicle_time - veh0) / wall, 1e-3)
        rate, est = self.source.info.rate_hz, self.pipeline.options.estimation_rate_hz
        allowed = self._strides_allowed()
        stride = allowed[-1]
        for s in allowed:
            if (est * c_est + max(rate / s - est, 0.0) * c_vio) * speed <= \
                    self.options.load_target:
                stride = s
                break
        if stride != self.stride:
            log.info("loop: processing every %d. camera frame (measured %.0f ms per VIO frame, "
                     "%.0f ms per estimation frame, vehicle at %.2fx)", stride, 1000 * c_vio,
                     1000 * c_est, speed)
        self.stride = stride
        self._strides.append(stride)

    def _next_index(self, k: int) -> int:
        """The next camera step: the next one on the stride's grid (every frame at stride 1),
        or -- when behind by more than ``max_lag_frames`` -- the newest, but never past the
        next estimation step."""
        s = self.stride
        nxt = (k // s + 1) * s
        latest = self.source.latest_index()
        if latest - nxt > self.options.max_lag_frames:
            ne = self.pipeline.next_estimation_t
            rate = self.source.info.rate_hz
            ke = nxt if ne is None else max(nxt, math.ceil(ne * rate - 1e-6))
            nxt = max(min(latest, ke), nxt)
        # a finite source (a video file): the stride's grid may step past its last frame
        end = getattr(self.source, "final_index", None)
        return nxt if end is None else min(nxt, int(end))

    def _after_step(self, step: Any, out: PipelineStep, state: Any) -> None:
        pose = out.pose
        truth = step.truth
        self._last_truth = truth
        for name, v in out.timings.items():
            self._timing.setdefault(name, []).append(v)
        if pose is not None and pose.healthy:
            self._vio_healthy += 1
            if truth is not None and truth.world_from_body is not None:
                self._vio_err.append(float(np.linalg.norm(
                    pose.world_from_body[:3, 3] - truth.world_from_body[:3, 3])))
            if self.options.vision_odometry and self.pipeline.vio is not None:
                self._send_odometry(pose)
        self.recorder.camera_step(step, pose, state)
        if not out.estimation:
            return
        p = out.person
        est = [math.nan] * 4 if p is None else [*map(float, p.position[:2]),
                                                *map(float, p.velocity[:2])]
        tru = [math.nan] * 4
        if truth is not None and truth.person_position is not None:
            tru = [*map(float, truth.person_position[:2]),
                   *map(float, (truth.person_velocity if truth.person_velocity is not None
                                else [math.nan, math.nan])[:2])]
        s = self.series
        s.t.append(float(out.t))
        s.estimate.append(est)
        s.truth.append(tru)
        used = list(p.planes_used) if p is not None else []
        s.planes.append([int(x) for x in used])
        self._walls.update(used)
        if out.planes is not None:  # the walls' registration to their backgrounds (px)
            self._shifts += [float(np.hypot(*tp.shift_px)) for tp in out.planes.planes
                             if tp.grid is not None]
        if state is not None:
            s.vehicle.append([*map(float, state.position), float(state.yaw)])
        self.recorder.estimation_step(out.t, out, truth)

    def _send_odometry(self, pose: PoseEstimate) -> None:
        """A VIO pose to the autopilot: covariance reordered to (world position, body
        rotation) as ``Vehicle.send_vision_odometry`` takes it."""
        R = np.asarray(pose.world_from_body, float)[:3, :3]
        C = np.asarray(pose.covariance, float)
        J = np.zeros((6, 6))
        J[:3, 3:] = np.eye(3)     # position from the second block
        J[3:, :3] = R.T           # world-frame rotation error -> body frame
        try:
            self.vehicle.send_vision_odometry(
                pose.world_from_body, pose.velocity, J @ C @ J.T,
                float(pose.t + self.source.clock_offset_s),
                reset_counter=int(getattr(self.pipeline.vio, "reinit_count", 0)) % 256)
            self._odometry_sent += 1
        except Exception as err:  # noqa: BLE001 - a lost odometry message is not fatal
            log.warning("vision odometry not sent: %s", err)

    # ------------------------------------------------------------------ display
    def _print(self, text: str) -> None:
        if self.status is not None:
            self.status.write(text)
            self.status.flush()

    def _show(self, state: Any) -> None:
        now = time.monotonic()
        if self.status is None or now - self._last_status < self.options.status_period_s:
            return
        self._last_status = now
        wall = now - self._wall0
        rtf = self._t_last / wall if wall > 0 else math.nan  # perception's pace
        mode = "-" if state is None else state.mode.value.upper()
        pos = "(   -,    -,    -)" if state is None else \
            "({:5.2f}, {:5.2f}, {:5.2f})".format(*state.position)
        err = "person -"
        p, tr = self.pipeline.last_person, self._last_truth
        if p is not None and tr is not None and tr.person_position is not None:
            e = float(np.linalg.norm(p.position[:2] - tr.person_position[:2]))
            err = f"person err {e:4.2f} m"
            c = self.source.info.hidden_centre_xy
            if c is not None:
                err += f" (centre {float(np.linalg.norm(c - tr.person_position[:2])):4.2f} m)"
        lag = self._lags[-1] if self._lags else math.nan
        line = (f"t={self.vehicle.vehicle_time:7.2f} s {mode:<8} {pos} {err}  rtf {rtf:4.2f}"
                f"  lag {lag:4.2f} s  skipped {self._skipped}")
        self._print(line + ("\r" if self._tty else "\n"))

    # ------------------------------------------------------------------ summary
    def _summary(self, wall: float, veh: float, t_flight0: float | None, interrupted: bool,
                 error: BaseException | None) -> dict[str, Any]:
        centre = self.source.info.hidden_centre_xy
        errs = tracking_errors(self.series, centre)
        # Wall seconds per camera second if every frame were processed: VIO-only frames at the
        # camera rate, estimation frames at the estimation rate (below 1: keeps up, no drops).
        # The same from CPU seconds: what an uncontended core would need (the loop's work is
        # one thread; on a busy machine the wall figures include waiting for a core).
        rate, est_rate = self.source.info.rate_hz, self.pipeline.options.estimation_rate_hz

        def load_of(costs: dict[bool, list[float]]) -> tuple[float, dict[bool, float]]:
            mean = {k: float(np.mean(v)) if v else math.nan for k, v in costs.items()}
            vio = mean[False] if costs[False] else 0.0
            return mean[True] * est_rate + vio * max(rate - est_rate, 0.0), mean

        load, mean = load_of(self._cost)
        cpu_load, cpu_mean = load_of(self._cpu)
        t_end = self._t_done if self._t_done is not None else float(self.vehicle.vehicle_time)
        moved = shift_stats(self._shifts) or (None, None)
        summary: dict[str, Any] = {
            **errs,
            # take-off command to touch-down (or to the interruption), vehicle seconds
            "duration_s": (t_end - t_flight0) if t_flight0 is not None else 0.0,
            # perception's pace: run-clock seconds of camera steps processed per wall second
            # of the loop (catching up after the landing included); the vehicle's own pace
            # (its clock, never paused) is vehicle_rate
            "realtime_factor": self._t_last / wall if wall > 0 else math.nan,
            "vehicle_rate": veh / wall if wall > 0 else math.nan,
            "caught_up_s": self._caught_up_s,
            "planner": self.pilot.name,
            "walls_used": sorted(int(w) for w in self._walls),
            "wall_steps": {str(k): int(v) for k, v in sorted(self._walls.items())},
            # how far the walls' registration moved their rectified views: the VIO pose's
            # drift against the walls, in wall pixels (perception/planes/register.py)
            "registration": {"views": len(self._shifts), "registered_fraction": moved[0],
                             "shift_px_rms": moved[1]},
            "interrupted": interrupted,
            "error": None if error is None else str(error),
            "vehicle_final": self._final_state(),
            "wall_s": wall,
            "vehicle_s": veh,
            "frames": self._frames,
            "frames_skipped": self._skipped,
            "vio_stride": {"final": self.stride,
                           "max": max(self._strides) if self._strides else self.stride},
            "estimation_steps": len(self.series.t),
            "estimates": int(np.sum(np.all(np.isfinite(np.array(self.series.estimate)
                                                        .reshape(-1, 4)), axis=1))),
            "perception_load": load,
            "perception_cpu_load": cpu_load,
            "busy_fraction": self._busy_s / wall if wall > 0 else math.nan,
            "step_cost_ms": {"estimation": 1000 * mean[True], "vio_only": 1000 * mean[False]},
            "step_cpu_ms": {"estimation": 1000 * cpu_mean[True],
                            "vio_only": 1000 * cpu_mean[False]},
            "lag_s": {"mean": float(np.mean(self._lags)) if self._lags else math.nan,
                      "max": float(np.max(self._lags)) if self._lags else math.nan},
            "stage_ms": {k: 1000 * float(np.mean(v)) for k, v in self._timing.items()},
            "vio": {"healthy_fraction": self._vio_healthy / self._frames if self._frames
                    else math.nan,
                    "position_rmse_m": float(np.sqrt(np.mean(np.square(self._vio_err))))
                    if self._vio_err else math.nan,
                    "odometry_sent": self._odometry_sent,
                    "reinitialisations": int(getattr(self.pipeline.vio, "reinit_count", 0))},
            "run": {k: v for k, v in self.run_options.items()},
            "pilot": self.pilot.summary(),
            "events": [{"t": t, "kind": k, "message": m} for t, k, m in self.events],
            "series": {"t": self.series.t, "estimate": self.series.estimate,
                       "truth": self.series.truth, "planes": self.series.planes,
                       "vehicle": self.series.vehicle},
        }
        return _finite(summary)


# ============================================================================ composition
def run_flight(vehicle: Any, source: SensorSource, mission: Any, estimator: Any, config: Any,
               recorder: Recorder | None = None, status: TextIO | None = None,
               run_options: dict[str, Any] | None = None, planner: Any = None
               ) -> dict[str, Any]:
    """One flight on a ready vehicle: the pipeline (VIO started at the vehicle's pose), the
    pilot ``config.planner.kind`` names, and the loop. ``config`` has the sections
    ``pipeline``, ``planner`` and ``loop``; ``planner`` reuses a built ``RelayWallPlanner``
    (its views are the costly part); ``estimator`` is the NLOS network (loaded once)."""
    from missions.planner import ActivePilot, MissionPilot, RelayWallPlanner

    state = vehicle.latest()
    initial = None if state is None else state.world_from_body
    pipeline = PerceptionPipeline(source.rig, estimator, with_hidden_centre(
        config.pipeline, source.info.hidden_centre_xy), initial_pose=initial)
    pipeline.warm_up()
    if config.planner.kind == "active":
        if planner is None:
            sim_rig = getattr(source, "sim_rig", None)
            if sim_rig is None:
                raise MissionsError("--planner active needs the simulator's forward model "
                                    "(--camera sim); use --planner fixed with this source")
            planner = RelayWallPlanner(sim_rig, mission, config.planner.model_copy(
                update={"estimation_rate_hz": config.pipeline.estimation_rate_hz}))
        pilot: Any = ActivePilot(vehicle, mission, planner, config.planner)
    else:
        pilot = MissionPilot(vehicle, mission)
    loop = ClosedLoop(vehicle, source, pipeline, pilot, recorder, config.loop, status,
                      run_options, initial)
    return loop.run()


def with_hidden_centre(options: Any, centre_xy: F64 | None) -> Any:
    """The pipeline's options with the hidden space's floor centre (the source's: the scene's
    in simulation) as the NLOS stage's prior, where the options have that field
    (``nlos.hidden_center``) and it was not set; else the options unchanged."""
    nlos = options.nlos
    if centre_xy is None or "hidden_center" not in type(nlos).model_fields or \
            getattr(nlos, "hidden_center", None) is not None:
        return options
    c = (float(centre_xy[0]), float(centre_xy[1]))
    return options.model_copy(update={"nlos": nlos.model_copy(update={"hidden_center": c})})


class NoNetwork:
    """The NLOS stage without a network: reads every plane, estimates nothing (fusion then
    only predicts and the person estimate stays empty). ``pathfinder fly`` uses it when the
    shipped checkpoint is not in the checkout, so a flight still runs VIO and the relay-wall
    front-end and writes its recording and report (``nlos_network`` says "absent")."""

    opts = None

    def usable(self, patch: Any) -> bool:
        """Every patch (so the front-end's walls are chosen as with a network)."""
        return True

    def estimate(self, patches: list[Any]) -> list[Any]:
        """No estimate."""
        return []


# ============================================================================ the SITL
class BuiltinSitl:
    """The built-in SITL vehicle as a ``pathfinder sitl`` child process in a session of its own.

    Its own session (process group), unlike ``pathfinder mission fly``'s child: a Ctrl-C in
    the terminal then reaches only the loop, which lands the vehicle before stopping it.
    """

    def __init__(self, speed: float = 1.0, instance: int = 0) -> None:
        self.speed, self.instance = float(speed), int(instance)
        self._proc: subprocess.Popen | None = None
        self._err: Any = None

    def start(self, timeout_s: float = 60.0) -> BuiltinSitl:
        """Start the vehicle and wait (wall seconds) until its links are open."""
        from flight.sitl.options import SitlOptions
        from perception.config import field_errors

        try:
            SitlOptions(speed=self.speed, instance=self.instance)
        except pydantic.ValidationError as err:
            flags = {"speed": "--speed", "instance": "--instance"}
            why = field_errors(err, lambda loc: flags.get(str(loc[0]), str(loc[0])))
            raise MissionsError(f"built-in SITL: {why}") from None
        self._err = tempfile.TemporaryFile(mode="w+")  # noqa: SIM115 - closed in stop()
        cmd = [sys.executable, "-m", "missions.cli.main", "sitl", "--speed", repr(self.speed),
               "--instance", str(self.instance)]
        self._proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                                      stderr=self._err, text=True, start_new_session=True,
                                      preexec_fn=death_signal())  # noqa: PLW1509 - see there
        deadline = time.monotonic() + timeout_s
        sel = selectors.DefaultSelector()
        sel.register(self._proc.stdout, selectors.EVENT_READ)
        while True:
            left = deadline - time.monotonic()
            if left <= 0 or self._proc.poll() is not None:
                why = self._stderr_tail() or ("timeout" if left <= 0 else "it exited")
                self.stop()
                raise MissionsError(f"the built-in SITL vehicle failed to start: {why}")
            if sel.select(min(left, 0.2)):
                line = self._proc.stdout.readline()
                if "ready" in line:
                    break
        sel.close()
        return self

    def _stderr_tail(self) -> str:
        if self._err is None:
            return ""
        self._err.seek(0)
        lines = [x for x in self._err.read().strip().splitlines() if x.strip()]
        return lines[-1] if lines else ""

    def stop(self) -> None:
        """Stop the vehicle (SIGTERM, then SIGKILL); idempotent."""
        p = self._proc
        if p is None:
            return
        if p.poll() is None:
            p.send_signal(signal.SIGTERM)
            try:
                p.wait(timeout=5.0)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(timeout=2.0)
        if p.stdout is not None:
            p.stdout.close()
        if self._err is not None:
            self._err.close()
            self._err = None
        self._proc = None

    def __enter__(self) -> Self:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()
