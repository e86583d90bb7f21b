"""``RenderWorker``: the sim source's camera steps rendered by a ``SimRig`` in a child process.

The closed loop renders step k+1 while perception works on step k. On one interpreter the two
threads share the GIL (measured in the loop: VIO's thread ran 22 ms CPU in 32 ms wall per
frame), so the rendering moves into a child process of its own:

- the child is started with the ``spawn`` method, never ``fork`` (the parent has threads, an
  EGL context and a MAVLink link: a forked copy of them is undefined), as a daemon, connected
  by a ``multiprocessing.Pipe``; it builds its own ``SimRig.from_scenario`` from the scenario
  the parent passes (the source's, after ``with_cameras``), with an ``InterpolatedPoseSource``
  of its own, and runs the source's warm-up, while the parent builds its rig (the relay-wall
  planner needs the parent's scene, transport, renderer and colour sensor);
- per step the parent sends the telemetry pose samples that arrived since its last request,
  so the child's pose source holds the very samples of the parent's, and the child renders
  the step with :func:`render_step`, the function the in-process source renders with: the
  frames are the same pixel for pixel (tests/missions/test_render_worker.py);
- a reply carries the packet (without IMU: the parent adds the vehicle's), the step's truth,
  both sensors' exposures (the parent's sensors mirror them: the active pilot plans with the
  exposure its rig's colour sensor metered) and the child's rendering seconds;
- a source given a rig built elsewhere has the child build it with that rig's cameras,
  sensors and seed (``missions.sources.sim.render_scenario``), and refuses a child whose rig
  renders otherwise than its own (:func:`rig_fingerprint`, sent when the child is ready).

``spawn`` runs the parent's main script again in the child (as ``__mp_main__``), so a script
that builds the source needs the ``if __name__ == "__main__":`` guard (the ``pathfinder``
entry point and ``python -m`` modules have it or are not re-run).

Pickle is the wire format: the pipe is private to the parent and the child it started, with
the same code on both ends, so no untrusted bytes are ever unpickled.

Failures are :class:`~missions.errors.MissionsError` naming the render process: an exception
in the child comes back as its text; a child that died (or never answers) is noticed within
``POLL_S`` by polling the pipe and the process, never by a blocking read that could hang.
Ctrl-C is the parent's to handle (the child ignores SIGINT and is closed by the parent), and
the child exits when the parent is gone (its end of the pipe reads EOF).
"""

from __future__ import annotations

import hashlib
import logging
import multiprocessing
import signal
import threading
import time
import traceback
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from missions.errors import MissionsError
from missions.sources.base import SourceTruth
from perception.geometry import se3, yaw_pitch_roll_to_rot
from perception.types import SensorPacket
from sim.trajectory import InterpolatedPoseSource, StaticPose, facing_yaw

F64 = NDArray[np.float64]
log = logging.getLogger(__name__)

#: Seconds the child may take to build its rig and warm up once the parent waits for it (the
#: parent built its own rig meanwhile, so this is the difference: generous for a large
#: scenario's first light transport, which is cached afterwards).
START_TIMEOUT_S = 300.0
#: Seconds a reset or a frame may take (a frame takes tens of ms: this only catches a hang).
REPLY_TIMEOUT_S = 60.0
#: Seconds the parent's close waits for the child to exit before terminating it.
CLOSE_TIMEOUT_S = 5.0
#: How often a waiting parent checks that the child still lives (s).
POLL_S = 0.05

#: Telemetry pose samples: run-clock times (n,), world_from_body (n, 4, 4), velocities (n, 3).
PoseSamples = tuple[F64, F64, F64]


@dataclass(frozen=True)
class RenderedStep:
    """One camera step rendered: the packet (no IMU), its truth, exposures and cost."""

    packet: SensorPacket
    truth: SourceTruth
    #: The sensors' exposures after the frame (s): ``{"color": ..., "stereo": ...}``.
    exposures: dict[str, float]
    #: Whether each sensor has metered its episode's exposure (``SensorModel``'s own flag).
    metered: dict[str, bool]
    #: Wall seconds the rendering took (in the child, for a worker's step).
    render_s: float


def render_step(rig: Any, index: int, full: bool) -> tuple[SensorPacket, SourceTruth]:
    """Render camera step ``index`` of ``rig``: the full packet (stereo and colour, with the
    hidden person), or for a VIO-only step the empty room's stereo pair alone."""
    t = rig.frame_time(index)
    if full:
        packet, ft = rig.packet(index, stereo=True, with_person=True)
        return packet, SourceTruth(t, ft.world_from_body, ft.person_position,
                                   ft.person_velocity)
    # the stereo pair of a hidden person's room is the empty room's to VIO, and the colour
    # camera costs ~40 % of a frame (SimRig.stereo_frame)
    person = rig.person.pose(t)
    packet = SensorPacket(t, rig.stereo_frame(index), None, ())
    return packet, SourceTruth(t, rig.world_from_body(t), np.asarray(person.position, float),
                               np.asarray(person.velocity, float))


def warm_up_rig(rig: Any, pose_source: Any) -> None:
    """Render a full and a VIO-only frame from the camera space's centre (not delivered),
    then give the rig ``pose_source`` back and start a new episode."""
    scene = rig.scene
    c = scene.camera_space.centre
    rig.pose_source = StaticPose(se3(yaw_pitch_roll_to_rot(facing_yaw(scene)),
                                     [c[0], c[1], 1.5]))
    try:
        render_step(rig, 0, True)
        render_step(rig, 1, False)
    finally:
        rig.pose_source = pose_source
        rig.reset()


def sensor_state(rig: Any) -> tuple[dict[str, float], dict[str, bool]]:
    """The rig's colour and stereo sensors' exposures (s) and whether they metered them."""
    sensors = {"color": rig.color_sensor, "stereo": rig.stereo_sensor}
    return ({k: float(s.exposure_s) for k, s in sensors.items()},
            {k: s.metered for k, s in sensors.items()})


def mirror_sensors(rig: Any, exposures: dict[str, float], metered: dict[str, bool]) -> None:
    """Give ``rig``'s sensors the exposures (and metering state) of the child's."""
    for name, sensor in (("color", rig.color_sensor), ("stereo", rig.stereo_sensor)):
        # the metering state too: a frame the parent's rig renders itself (the tests'
        # references) then keeps the episode's exposure as the child's does
        sensor.adopt_exposure(float(exposures[name]), bool(metered[name]))


def rig_fingerprint(rig: Any) -> str:
    """A digest of what a rig's frames depend on: its scene's rects, seed, cameras and their
    mounting, sensor options (the same in both processes when both render the same frames)."""
    h = hashlib.sha256()
    h.update(repr((rig.scene.name, int(rig.seed), rig.color_camera.as_dict(),
                   rig.stereo_camera.as_dict(),
                   rig.sensor_options.model_dump_json())).encode())
    h.update(np.concatenate([np.asarray(r.corners, float).reshape(-1)
                             for r in rig.scene.rects]).tobytes())
    for mount in (rig.rig.body_from_color, rig.rig.body_from_left, rig.rig.body_from_right):
        h.update(np.asarray(mount, float).tobytes())
    return h.hexdigest()


def describe(err: BaseException) -> str:
    """An exception as one line: its type and message."""
    return "".join(traceback.format_exception_only(type(err), err)).strip()


# ----------------------------------------------------------------------------- the parent
class RenderWorker:
    """A child process rendering a scenario's camera steps for the sim source."""

    def __init__(self, scenario: Any, max_pose_samples: int, warm_up: bool = True) -> None:
        ctx = multiprocessing.get_context("spawn")
        self._conn, child = ctx.Pipe(duplex=True)
        self._process = ctx.Process(target=serve, name="pathfinder-sim-render", daemon=True,
                                    args=(child, scenario, int(max_pose_samples),
                                          bool(warm_up)))
        # one request and its reply at a time (the render thread, a read, start and close)
        self._lock = threading.Lock()
        #: Why the worker can serve no more requests (None while it can).
        self._broken: str | None = None
        self._ready = False
        self._closed = False
        try:
            self._process.start()
        except Exception as err:  # noqa: BLE001 - OSError, pickling: named for the user
            self._conn.close()
            self._closed = True
            raise MissionsError(f"sim source: cannot start the render process: "
                                f"{describe(err)}") from None
        finally:
            child.close()  # the child's end lives in the child: EOF here once it is gone

    @property
    def pid(self) -> int | None:
        """The child's process id."""
        return self._process.pid

    def wait_ready(self, timeout_s: float = START_TIMEOUT_S) -> dict[str, Any]:
        """Wait until the child has built its rig and warmed up; its start-up figures."""
        with self._lock:
            if self._ready:
                return {}
            what = "building its rig"
            status, payload = self._receive(what, timeout_s)
            if status != "ok":
                self._broken = f"it failed to start: {payload}"
                raise MissionsError(f"sim source: the render process failed while {what}: "
                                    f"{payload}")
            self._ready = True
            return dict(payload)

    def reset(self) -> None:
        """Start a new episode in the child (``SimRig.reset``: exposures metered again)."""
        self._request(("reset",), "resetting its rig")

    def render(self, index: int, full: bool, poses: PoseSamples) -> RenderedStep:
        """Render camera step ``index`` in the child after adding ``poses`` (the telemetry
        samples since the last request) to its pose source."""
        reply = self._request(("render", int(index), bool(full), *poses),
                              f"rendering step {int(index)}")
        return RenderedStep(**reply)

    def _request(self, request: tuple[Any, ...], what: str) -> Any:
        """Send ``request`` and wait for its reply (building the rig first, if still)."""
        self.wait_ready()
        with self._lock:
            self._check(what)
            try:
                self._conn.send(request)
            except (BrokenPipeError, EOFError, OSError):
                raise self._died(what) from None
            try:
                status, payload = self._receive(what, REPLY_TIMEOUT_S)
            except BaseException:
                # a reply may still come (Ctrl-C, a timeout): requests and replies no longer
                # pair up, so the worker serves no more
                self._broken = self._broken or f"it was interrupted while {what}"
                raise
        if status != "ok":  # the child's exception: it serves on
            raise MissionsError(f"sim source: the render process failed while {what}: "
                                f"{payload}")
        return payload

    def _receive(self, what: str, timeout_s: float) -> tuple[str, Any]:
        """The child's next reply (status, payload); a MissionsError if it died or is silent."""
        self._check(what)
        deadline = time.monotonic() + timeout_s
        # poll, not a blocking recv: a child that dies or hangs must not hang the loop
        while not self._conn.poll(POLL_S):
            if not self._process.is_alive() and not self._conn.poll(0):
                raise self._died(what)
            if time.monotonic() > deadline:
                self._broken = f"it did not answer within {timeout_s:g} s while {what}"
                raise MissionsError(f"sim source: the render process (pid {self.pid}) did not "
                                    f"answer within {timeout_s:g} s while {what}")
        try:
            status, payload = self._conn.recv()
        except (EOFError, OSError):
            raise self._died(what) from None
        return str(status), payload

    def _check(self, what: str) -> None:
        """Raise if the worker can serve no more requests."""
        if self._closed:
            raise MissionsError(f"sim source: the render process is closed ({what})")
        if self._broken is not None:
            raise MissionsError(f"sim source: the render process (pid {self.pid}) cannot "
                                f"serve {what}: {self._broken}")

    def _died(self, what: str) -> MissionsError:
        """The error for a child that is gone (and the worker marked broken)."""
        self._process.join(1.0)
        code = self._process.exitcode
        how = "is gone" if code is None else (f"was killed by signal {-code}" if code < 0
                                              else f"exited with code {code}")
        self._broken = f"it died ({how})"
        # spawn runs the parent's main script again in the child (as __mp_main__): a script
        # that builds the source at import time starts the child again there and it fails
        hint = "" if self._ready else (" (a script that starts it needs the `if __name__ == "
                                       "\"__main__\":` guard: multiprocessing's \"Safe "
                                       "importing of main module\")")
        return MissionsError(f"sim source: the render process (pid {self.pid}) died while "
                             f"{what}: it {how}{hint}")

    def close(self) -> None:
        """Ask the child to stop, wait for it, terminate it if it will not (idempotent)."""
        if self._closed:
            return
        self._closed = True
        proc = self._process
        try:
            if proc.is_alive():
                try:
                    self._conn.send(("close",))
                except (BrokenPipeError, EOFError, OSError):
                    pass
                deadline = time.monotonic() + CLOSE_TIMEOUT_S
                while proc.is_alive() and time.monotonic() < deadline:
                    # drain a reply nobody waits for (an interrupted request): a child
                    # blocked sending it into a full pipe would never read the close
                    try:
                        if self._conn.poll(POLL_S):
                            self._conn.recv()
                    except (EOFError, OSError):
                        proc.join(CLOSE_TIMEOUT_S)
                        break
            proc.join(0)
            if proc.is_alive():
                log.warning("sim source: the render process (pid %s) did not stop within %g s; "
                            "terminating it", proc.pid, CLOSE_TIMEOUT_S)
                proc.terminate()
                proc.join(CLOSE_TIMEOUT_S)
            if proc.is_alive():
                proc.kill()
                proc.join(CLOSE_TIMEOUT_S)
        finally:
            self._conn.close()


# ----------------------------------------------------------------------------- the child
class _Renderer:
    """The child's rig, fed with the parent's telemetry pose samples."""

    def __init__(self, scenario: Any, max_pose_samples: int, warm_up: bool) -> None:
        from sim.rig import SimRig  # the child's heavy imports: here, not at module import

        self.poses = InterpolatedPoseSource(max_pose_samples)
        self.rig = SimRig.from_scenario(scenario, pose_source=self.poses)
        self.rig.imu = None  # the IMU is the vehicle's, added by the parent
        if warm_up:
            warm_up_rig(self.rig, self.poses)

    def handle(self, request: tuple[Any, ...]) -> Any:
        """Serve one request (``reset`` or ``render``): the reply's payload."""
        kind = request[0]
        if kind == "reset":
            self.rig.reset()
            return None
        if kind == "render":
            _, index, full, t, world_from_body, velocity = request
            for ti, T, v in zip(t, world_from_body, velocity, strict=True):
                self.poses.append(float(ti), T, v)
            began = time.perf_counter()
            packet, truth = render_step(self.rig, index, full)
            render_s = time.perf_counter() - began
            exposures, metered = sensor_state(self.rig)
            return {"packet": packet, "truth": truth, "exposures": exposures,
                    "metered": metered, "render_s": render_s}
        raise ValueError(f"unknown request {kind!r}")

    def close(self) -> None:
        """Release the child's renderer."""
        self.rig.close()


def serve(conn: Any, scenario: Any, max_pose_samples: int, warm_up: bool) -> None:
    """The child's main: build the rig, then answer requests until ``close`` or EOF."""
    # Ctrl-C reaches the whole process group: the parent handles it and closes the child
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    began = time.perf_counter()
    try:
        renderer = _Renderer(scenario, max_pose_samples, warm_up)
    except Exception as err:  # noqa: BLE001 - sent to the parent, which names it
        _send(conn, ("error", describe(err)))
        return
    try:
        ready = {"start_s": time.perf_counter() - began,
                 "fingerprint": rig_fingerprint(renderer.rig)}
        if not _send(conn, ("ok", ready)):
            return
        while True:
            try:
                request = conn.recv()
            except (EOFError, OSError):
                return  # the parent is gone: so is the child
            if request[0] == "close":
                return
            try:
                reply: tuple[str, Any] = ("ok", renderer.handle(request))
            except Exception as err:  # noqa: BLE001 - the step's error, for the parent
                reply = ("error", describe(err))
            if not _send(conn, reply):
                return
    finally:
        renderer.close()
        conn.close()


def _send(conn: Any, message: tuple[str, Any]) -> bool:
    """Send ``message`` to the parent; False if the parent is gone."""
    try:
        conn.send(message)
    except (BrokenPipeError, EOFError, OSError):
        return False
    return True
