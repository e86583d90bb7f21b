"""The ``Vehicle`` interface the rest of PathFinder flies with, and its typed telemetry.

Everything at this interface is in the world frame (ENU, origin at home, z up) and the FLU
body frame; MAVLink's NED/FRD stays inside the implementations, converted only with
:mod:`flight.frames`. The API is synchronous: each implementation runs its own I/O (MAVSDK's
threads, a pymavlink receive thread) in the background.

Time: every telemetry sample carries ``t``, the *vehicle's* clock in seconds (from the
autopilot's ``time_boot_ms``/``time_usec``), so a flight at ``--speed K`` has consistent time
stamps. Timeouts of waits count vehicle time, as PX4's own tests do, and therefore hold at
any simulation speed; a separate wall-clock watchdog (``link_timeout_s``) raises
:class:`LinkError` when telemetry stops arriving altogether.

Implementations: :class:`flight.mavsdk_vehicle.MavsdkVehicle` (MAVSDK 4.x) and
:class:`flight.mavlink_vehicle.MavlinkVehicle` (pymavlink: signing, raw ODOMETRY, 200 Hz
HIGHRES_IMU). :func:`connect_vehicle` picks one by name.
"""

from __future__ import annotations

import abc
import dataclasses
import enum
import logging
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Self, TypeVar

import numpy as np
from numpy.typing import ArrayLike, NDArray

from flight.errors import LinkError, VehicleError
from flight.frames import GeodeticHome

if TYPE_CHECKING:
    from flight.geofence import Geofence
    from flight.mission import Mission

F64 = NDArray[np.float64]
T = TypeVar("T")
log = logging.getLogger(__name__)


class FlightMode(enum.Enum):
    """PX4 flight modes (main mode, AUTO sub-mode) as the vehicle reports them."""

    UNKNOWN = "unknown"
    MANUAL = "manual"
    ALTCTL = "altctl"
    POSCTL = "posctl"
    ACRO = "acro"
    STABILIZED = "stabilized"
    OFFBOARD = "offboard"
    READY = "ready"
    TAKEOFF = "takeoff"
    HOLD = "hold"
    MISSION = "mission"
    RTL = "rtl"
    LAND = "land"


# PX4 custom_mode = main_mode << 16 | sub_mode << 24 (px4_custom_mode.h).
PX4_MAIN = {1: FlightMode.MANUAL, 2: FlightMode.ALTCTL, 3: FlightMode.POSCTL, 5: FlightMode.ACRO,
            6: FlightMode.OFFBOARD, 7: FlightMode.STABILIZED}
PX4_AUTO = {1: FlightMode.READY, 2: FlightMode.TAKEOFF, 3: FlightMode.HOLD, 4: FlightMode.MISSION,
            5: FlightMode.RTL, 6: FlightMode.LAND}
PX4_AUTO_MAIN = 4


def px4_mode(custom_mode: int) -> FlightMode:
    """Decode PX4's ``HEARTBEAT.custom_mode``."""
    main, sub = (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF
    if main == PX4_AUTO_MAIN:
        return PX4_AUTO.get(sub, FlightMode.UNKNOWN)
    return PX4_MAIN.get(main, FlightMode.UNKNOWN)


def px4_mode_numbers(mode: FlightMode) -> tuple[int, int]:
    """``(main_mode, sub_mode)`` for MAV_CMD_DO_SET_MODE params 2 and 3."""
    for k, v in PX4_MAIN.items():
        if v is mode:
            return k, 0
    for k, v in PX4_AUTO.items():
        if v is mode:
            return PX4_AUTO_MAIN, k
    raise ValueError(f"no PX4 mode number for {mode}")


@dataclass(frozen=True)
class Battery:
    """Battery state (``remaining`` in [0, 1], NaN where unknown)."""

    voltage_v: float
    remaining: float
    current_a: float = math.nan


@dataclass(frozen=True)
class Home:
    """The home position: geodetic origin of the world frame and its world position."""

    geodetic: GeodeticHome
    position: F64

    def origin(self) -> GeodeticHome:
        """Geodetic coordinates of the world origin (PX4's local-frame origin).

        The built-in SITL puts it at home; a real PX4 at its EKF origin, which can be metres
        from where it armed (home), so world <-> geodetic goes through this, not ``geodetic``.
        """
        if not np.any(self.position):
            return self.geodetic
        lat, lon, alt = self.geodetic.geodetic_from_world(-np.asarray(self.position))
        return GeodeticHome(lat, lon, alt)


@dataclass(frozen=True)
class VehicleState:
    """One telemetry sample (world ENU / body FLU, SI units, vehicle time ``t`` in s).

    ``world_from_body`` is the 4x4 pose, ``velocity`` the world velocity, ``angular_velocity``
    the body (FLU) rates and ``q_world_flu`` the attitude quaternion ``[w, x, y, z]``.
    """

    t: float
    world_from_body: F64
    velocity: F64
    angular_velocity: F64
    q_world_flu: F64
    armed: bool
    in_air: bool
    mode: FlightMode
    battery: Battery | None
    home: Home | None

    @property
    def position(self) -> F64:
        """World position (m)."""
        return self.world_from_body[:3, 3]

    @property
    def yaw(self) -> float:
        """World yaw of the body x axis (rad, counter-clockwise from +x/east)."""
        R = self.world_from_body
        return math.atan2(R[1, 0], R[0, 0])


@dataclass(frozen=True)
class ImuReading:
    """One IMU sample in the body FLU frame: specific force (m/s^2) and angular rate (rad/s)."""

    t: float
    accel: F64
    gyro: F64


@dataclass(frozen=True)
class MissionProgress:
    """Mission progress: the current item, how many there are, which were reached."""

    current: int
    total: int
    reached: tuple[int, ...]
    finished: bool


@dataclass(frozen=True)
class VehicleOptions:
    """Options common to both implementations."""

    #: Wall-clock seconds without any telemetry after which waits raise ``LinkError``.
    link_timeout_s: float = 5.0
    #: Command acknowledgement timeout (wall seconds) and retries, as MAVSDK's defaults.
    command_timeout_s: float = 1.0
    command_retries: int = 3
    #: Rate at which offboard setpoints are re-sent (PX4 needs > 2 Hz).
    offboard_rate_hz: float = 20.0
    #: HIGHRES_IMU rate to request (0: do not request).
    imu_rate_hz: float = 200.0
    #: Position tolerance for the waits of takeoff/goto (m).
    position_tolerance_m: float = 0.3
    #: Streams of PX4's API-link profile this client does not read, switched off on its link
    #: at connect (MAV_CMD_SET_MESSAGE_INTERVAL, interval -1; PX4 keeps intervals per link,
    #: so a ground station's link still gets them): 130 of ~440 messages a second that the
    #: telemetry thread would otherwise parse beside perception. The pymavlink backend only
    #: (MAVSDK picks its own streams).
    quiet_streams: tuple[str, ...] = ("ATTITUDE", "GLOBAL_POSITION_INT", "ODOMETRY")

    def __post_init__(self) -> None:
        from pymavlink.dialects.v20 import common as mavlink

        for name in self.quiet_streams:
            known = isinstance(getattr(mavlink, f"MAVLINK_MSG_ID_{name}", None), int)
            if not known:
                raise ValueError(f"VehicleOptions.quiet_streams: {name!r} is not a MAVLink "
                                 "message name (e.g. 'ATTITUDE')")


class Subscription:
    """A telemetry subscription; ``cancel()`` stops the callbacks."""

    def __init__(self, hub: _Hub, key: int) -> None:
        self._hub, self._key = hub, key

    def cancel(self) -> None:
        """Stop delivering callbacks (idempotent)."""
        self._hub.unsubscribe(self._key)


class _Hub:
    """Latest values and subscribers for the telemetry streams; thread-safe."""

    def __init__(self) -> None:
        self.cond = threading.Condition()
        self.latest: dict[str, Any] = {}
        self._subs: dict[int, tuple[str, Callable[[Any], None]]] = {}
        self._next = 0
        self.vehicle_time = math.nan
        self.last_rx_wall = math.nan

    def subscribe(self, stream: str, cb: Callable[[Any], None]) -> Subscription:
        with self.cond:
            self._next += 1
            self._subs[self._next] = (stream, cb)
            return Subscription(self, self._next)

    def unsubscribe(self, key: int) -> None:
        with self.cond:
            self._subs.pop(key, None)

    def touch(self, t_vehicle: float | None = None) -> None:
        """Note that something arrived (and the vehicle time if it carried one)."""
        with self.cond:
            self.last_rx_wall = time.monotonic()
            if t_vehicle is not None and math.isfinite(t_vehicle):
                if not math.isfinite(self.vehicle_time) or t_vehicle > self.vehicle_time:
                    self.vehicle_time = t_vehicle
                elif t_vehicle < self.vehicle_time - 1.0:
                    self.vehicle_time = t_vehicle  # the vehicle rebooted: follow its clock
            self.cond.notify_all()

    def publish(self, stream: str, value: Any) -> None:
        with self.cond:
            self.latest[stream] = value
            subs = [cb for s, cb in self._subs.values() if s == stream]
            self.cond.notify_all()
        for cb in subs:
            try:
                cb(value)
            except Exception:  # a subscriber's bug must not stop the receive thread
                log.exception("telemetry subscriber for %s failed", stream)


class Vehicle(abc.ABC):
    """A MAVLink vehicle (PX4 or the built-in SITL) seen in the world frame.

    Blocking calls raise :class:`VehicleError` (the vehicle refused; names the command and
    its result) or :class:`LinkError` (no answer; names the URL and the command).
    """

    def __init__(self, options: VehicleOptions | None = None) -> None:
        self.options = options or VehicleOptions()
        self.url = ""
        self._hub = _Hub()

    # ------------------------------------------------------------------ connection
    @abc.abstractmethod
    def connect(self, url: str, timeout: float = 10.0) -> None:
        """Open the link and wait (wall seconds) for the autopilot's heartbeat."""

    @abc.abstractmethod
    def close(self) -> None:
        """Stop setpoint streams and close the link (idempotent)."""

    def wait_ready(self, timeout: float = 30.0) -> VehicleState:
        """Wait (vehicle seconds) until the vehicle is healthy, armable and has a home."""
        def ready() -> VehicleState | None:
            s = self.latest()
            return s if s is not None and s.home is not None and self._armable() else None
        return self.wait_until(ready, timeout, "wait_ready (health, armable, home)")

    @abc.abstractmethod
    def _armable(self) -> bool:
        """True when the vehicle reports its pre-arm checks pass."""

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ actions
    @abc.abstractmethod
    def arm(self) -> None:
        """Arm (returns once the vehicle reports armed)."""

    @abc.abstractmethod
    def disarm(self) -> None:
        """Disarm (returns once the vehicle reports disarmed)."""

    @abc.abstractmethod
    def _takeoff(self, altitude_m: float) -> None:
        """Send the take-off command to ``altitude_m`` above home."""

    def takeoff(self, altitude_m: float, wait: bool = True, timeout: float = 30.0) -> None:
        """Take off to ``altitude_m`` above home; with ``wait``, until within tolerance."""
        _check_finite(altitude_m, "takeoff altitude")
        if altitude_m <= 0:
            raise VehicleError(f"takeoff: altitude must be > 0 m, got {altitude_m}")
        self._takeoff(altitude_m)
        if wait:
            tol = self.options.position_tolerance_m
            # Settled, not just passing through: close in altitude and nearly still.
            self.wait_until(lambda: (s := self.latest()) is not None and s.in_air
                            and abs(s.position[2] - altitude_m) < tol
                            and float(np.linalg.norm(s.velocity)) < 0.3 or None,
                            timeout, f"takeoff to {altitude_m:g} m")

    @abc.abstractmethod
    def _goto(self, position: F64, yaw: float | None) -> None:
        """Send a reposition to a world position (and world yaw)."""

    def goto(self, position: ArrayLike, yaw: float | None = None, wait: bool = True,
             timeout: float = 60.0) -> None:
        """Fly to a world position (m) and world yaw (rad, None: keep) in position control."""
        p = np.asarray(position, dtype=float).reshape(3)
        _check_finite(p, "goto position")
        self._goto(p, yaw)
        if wait:
            tol = self.options.position_tolerance_m
            self.wait_until(lambda: (s := self.latest()) is not None
                            and np.linalg.norm(s.position - p) < tol
                            and float(np.linalg.norm(s.velocity)) < 0.3 or None,
                            timeout, f"goto {p.round(2).tolist()}")

    @abc.abstractmethod
    def hold(self) -> None:
        """Hold position (PX4 AUTO.LOITER)."""

    @abc.abstractmethod
    def _land(self) -> None:
        """Send the land command."""

    def land(self, wait: bool = True, timeout: float = 60.0) -> None:
        """Land where the vehicle is; with ``wait``, until it reports on the ground."""
        self._land()
        if wait:
            self.wait_until(lambda: (s := self.latest()) is not None and not s.in_air or None,
                            timeout, "land")

    @abc.abstractmethod
    def rtl(self) -> None:
        """Return to launch (and land there, as PX4 does)."""

    @abc.abstractmethod
    def set_mode(self, mode: FlightMode) -> None:
        """Switch flight mode (PX4 DO_SET_MODE)."""

    # ------------------------------------------------------------------ offboard
    @abc.abstractmethod
    def offboard_start(self) -> None:
        """Enter OFFBOARD: starts streaming the last setpoint (hold here if none was set)."""

    @abc.abstractmethod
    def offboard_stop(self) -> None:
        """Leave OFFBOARD (to HOLD) and stop the setpoint stream."""

    @abc.abstractmethod
    def set_position_setpoint(self, position: ArrayLike, yaw: float | None = None) -> None:
        """Offboard position setpoint: world position (m), world yaw (rad)."""

    @abc.abstractmethod
    def set_velocity_setpoint(self, velocity: ArrayLike, yaw: float | None = None,
                              yaw_rate: float | None = None) -> None:
        """Offboard velocity setpoint: world velocity (m/s), world yaw or yaw rate (rad/s)."""

    # ------------------------------------------------------------------ missions
    @abc.abstractmethod
    def upload_mission(self, mission: Mission, current: int = 0) -> None:
        """Upload a mission (replacing the vehicle's); item ``current`` becomes current."""

    def upload_geofence(self, fence: Geofence, max_altitude_param: bool = False) -> None:
        """Upload the fence's zones (MAV_MISSION_TYPE_FENCE) so the vehicle enforces them;
        with ``max_altitude_param``, also set PX4's GF_MAX_VER_DIST to its altitude limit
        (a persistent parameter on a real PX4, hence off by default)."""
        from flight.mission import fence_to_mavlink
        h = self.home()
        if h is None:
            raise VehicleError(f"upload_geofence: the vehicle at {self.url} has no home yet")
        self._upload_fence_items(fence_to_mavlink(fence, h.origin()))
        if max_altitude_param and fence.max_altitude_m is not None:
            self.set_param("GF_MAX_VER_DIST", float(fence.max_altitude_m))

    @abc.abstractmethod
    def _upload_fence_items(self, items: list) -> None:
        """Upload fence items (replacing the vehicle's fence; an empty list clears it)."""

    @abc.abstractmethod
    def set_param(self, name: str, value: float) -> None:
        """Set a vehicle parameter (PX4 name), in the vehicle's own type for it."""

    @abc.abstractmethod
    def get_param(self, name: str) -> float:
        """Read a vehicle parameter (PX4 name)."""

    @abc.abstractmethod
    def start_mission(self) -> None:
        """Fly the uploaded mission (PX4 AUTO.MISSION) from the current item."""

    @abc.abstractmethod
    def clear_mission(self) -> None:
        """Delete the vehicle's mission."""

    @abc.abstractmethod
    def set_current_mission_item(self, index: int) -> None:
        """Make mission item ``index`` the next one flown."""

    @abc.abstractmethod
    def mission_progress(self) -> MissionProgress:
        """The mission's progress as the vehicle last reported it."""

    # ------------------------------------------------------------------ telemetry
    def latest(self) -> VehicleState | None:
        """The latest telemetry sample (None before the first), with the vehicle's newest
        mode, armed and in-air flags (they arrive in other messages than the pose)."""
        s = self._hub.latest.get("state")
        if s is None:
            return None
        flags = self._flags()
        if (s.mode, s.armed, s.in_air) != flags:
            s = dataclasses.replace(s, mode=flags[0], armed=flags[1], in_air=flags[2])
        return s

    @abc.abstractmethod
    def _flags(self) -> tuple[FlightMode, bool, bool]:
        """The newest (mode, armed, in_air) the vehicle reported."""

    def latest_imu(self) -> ImuReading | None:
        """The latest IMU sample (None before the first)."""
        return self._hub.latest.get("imu")

    def subscribe(self, callback: Callable[[VehicleState], None]) -> Subscription:
        """Call ``callback(state)`` on every telemetry sample (from a background thread)."""
        return self._hub.subscribe("state", callback)

    def subscribe_imu(self, callback: Callable[[ImuReading], None]) -> Subscription:
        """Call ``callback(imu)`` on every IMU sample (from a background thread)."""
        return self._hub.subscribe("imu", callback)

    @property
    def vehicle_time(self) -> float:
        """The vehicle's clock (s), from its latest time-stamped message (NaN before)."""
        return self._hub.vehicle_time

    def home(self) -> Home | None:
        """The vehicle's home (None until it reported one)."""
        s = self._hub.latest.get("home")
        return s

    def sleep(self, seconds: float) -> None:
        """Sleep for ``seconds`` of vehicle time."""
        t0 = self._wait_clock("sleep")
        self.wait_until(lambda: self.vehicle_time - t0 >= seconds or None, seconds + 1.0,
                        f"sleep {seconds:g} s")

    def wait_until(self, predicate: Callable[[], T | None], timeout: float, what: str) -> T:
        """Wait until ``predicate()`` is truthy; ``timeout`` counts vehicle seconds."""
        t0 = self._wait_clock(what)
        hub = self._hub
        with hub.cond:
            while True:
                value = predicate()
                if value:
                    return value
                if hub.vehicle_time - t0 > timeout:
                    raise VehicleError(f"{what}: timed out after {timeout:g} s of vehicle time "
                                       f"({self.url})")
                if time.monotonic() - hub.last_rx_wall > self.options.link_timeout_s:
                    raise LinkError(f"{what}: no telemetry from {self.url} for "
                                    f"{self.options.link_timeout_s:g} s")
                hub.cond.wait(0.05)

    def _wait_clock(self, what: str) -> float:
        """The vehicle time now, waiting briefly (wall) for the first time stamp."""
        deadline = time.monotonic() + self.options.link_timeout_s
        with self._hub.cond:
            while not math.isfinite(self._hub.vehicle_time):
                if time.monotonic() > deadline:
                    raise LinkError(f"{what}: no time-stamped telemetry from {self.url}")
                self._hub.cond.wait(0.05)
            return self._hub.vehicle_time

    # ------------------------------------------------------------------ external vision
    @abc.abstractmethod
    def send_vision_odometry(self, world_from_body: ArrayLike, velocity: ArrayLike,
                             covariance: ArrayLike | None, t: float,
                             velocity_covariance: ArrayLike | None = None,
                             reset_counter: int = 0, quality: int = 100) -> None:
        """Send a VIO estimate as ODOMETRY (LOCAL_FRD / BODY_FRD, estimator VIO) to EKF2.

        ``world_from_body`` is the 4x4 pose (world ENU, body FLU), ``velocity`` the world
        velocity (m/s), ``covariance`` the 6x6 pose covariance (world position, then body
        rotation angles) or None, ``t`` the estimate's time on the vehicle clock (s).
        """


def upper_triangle(cov: ArrayLike | None, n: int = 6) -> list[float]:
    """Row-major upper triangle of an n x n covariance (21 values for 6x6); NaN-first if None."""
    if cov is None:
        return [math.nan] + [0.0] * (n * (n + 1) // 2 - 1)
    c = np.asarray(cov, dtype=float)
    if c.shape != (n, n):
        raise VehicleError(f"covariance must be {n}x{n}, got shape {c.shape}")
    return [float(x) for x in c[np.triu_indices(n)]]


def _check_finite(x: Any, what: str) -> None:
    if not np.all(np.isfinite(np.asarray(x, dtype=float))):
        raise VehicleError(f"{what} must be finite, got {x}")


def connect_vehicle(url: str, backend: str = "mavsdk", timeout: float = 10.0,
                    options: VehicleOptions | None = None, **kwargs: Any) -> Vehicle:
    """Connect a Vehicle over ``backend`` ('mavsdk' or 'pymavlink') to ``url``."""
    if backend == "mavsdk":
        from flight.mavsdk_vehicle import MavsdkVehicle
        v: Vehicle = MavsdkVehicle(options, **kwargs)
    elif backend == "pymavlink":
        from flight.mavlink_vehicle import MavlinkVehicle
        v = MavlinkVehicle(options, **kwargs)
    else:
        raise VehicleError(f"unknown vehicle backend '{backend}' (use 'mavsdk' or 'pymavlink')")
    try:
        v.connect(url, timeout)
    except BaseException:
        v.close()
        raise
    return v
