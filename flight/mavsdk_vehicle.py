"""The Vehicle API over MAVSDK 4.x (the ``mavsdk`` package: ctypes over bundled libcmavsdk).

MAVSDK 4.x is synchronous with its own I/O and callback threads (unlike the gRPC/asyncio
releases up to 3.x), so this class calls its blocking plugin methods directly and keeps the
latest telemetry from its subscription callbacks.

Mapping (MAVSDK plugin -> Vehicle):

- Action: arm, disarm, takeoff (``set_takeoff_altitude`` then ``takeoff``), goto
  (``goto_location``, AMSL altitude), hold, land, return to launch.
- Telemetry: attitude quaternion (its ``timestamp_us`` is the vehicle's ``time_boot_ms``),
  angular velocity, armed, in air, flight mode, battery, health, home, HIGHRES_IMU (``imu``).
- MavlinkDirect: LOCAL_POSITION_NED with its ``time_boot_ms`` (Telemetry's position stream
  has no time stamp) and MISSION_ITEM_REACHED (MissionRaw reports only the current item);
  DO_SET_MODE for modes Action has no call for.
- MissionRaw: upload (MISSION_ITEM_INT exactly as :meth:`Mission.to_mavlink` builds them),
  start, clear, set current, progress.
- Offboard: position/velocity NED setpoints (MAVSDK re-sends the last one at 20 Hz); a world
  yaw *rate* has no NED-velocity form in MAVSDK, so we integrate it into a yaw setpoint.
- Mocap: ODOMETRY for external vision (frame LOCAL_FRD, estimator VIO).
- Param: ``get_param``/``set_param``.

No MAVLink signing: MAVSDK does not implement it (use :class:`MavlinkVehicle`).
"""

from __future__ import annotations

import json
import logging
import math
import threading
from typing import Any

import numpy as np
from mavsdk import MavsdkError
from numpy.typing import ArrayLike

from flight import frames
from flight.errors import LinkError, VehicleError
from flight.frames import GeodeticHome
from flight.links import parse_link
from flight.mission import Mission
from flight.vehicle import (
    Battery,
    FlightMode,
    Home,
    ImuReading,
    MissionProgress,
    Vehicle,
    VehicleOptions,
    VehicleState,
    px4_mode_numbers,
)

log = logging.getLogger(__name__)

_LINK_RESULTS = {"NO_SYSTEM", "CONNECTION_ERROR", "TIMEOUT"}
_mavsdk_log = logging.getLogger("mavsdk")
_log_routed = False


def _route_mavsdk_logs() -> None:
    """Send libmavsdk's own log lines to Python logging (it prints to stdout otherwise)."""
    global _log_routed
    if _log_routed:
        return
    from mavsdk import LogLevel, log_subscribe
    levels = {LogLevel.DEBUG: logging.DEBUG, LogLevel.INFO: logging.INFO,
              LogLevel.WARN: logging.WARNING, LogLevel.ERROR: logging.ERROR}

    def handler(level: Any, message: str, _file: str | None, _line: int) -> bool:
        _mavsdk_log.log(levels.get(level, logging.INFO), "%s", message)
        return True

    log_subscribe(handler)
    _log_routed = True


class MavsdkVehicle(Vehicle):
    """A Vehicle over MAVSDK 4.x."""

    def __init__(self, options: VehicleOptions | None = None, **_ignored: Any) -> None:
        super().__init__(options)
        self._mavsdk: Any = None
        self._system: Any = None
        self._armed = False
        self._in_air = False
        self._mode = FlightMode.UNKNOWN
        self._battery: Battery | None = None
        self._armable_flag = False
        self._q_ned_frd: np.ndarray | None = None
        self._rates_frd = np.zeros(3)
        self._mission_current = -1
        self._mission_total = 0
        self._reached: list[int] = []
        self._has_setpoint = False
        self._yaw_rate_job: tuple[float, float, np.ndarray, float] | None = None
        self._stop = threading.Event()
        self._yaw_thread: threading.Thread | None = None
        self._lock = threading.Lock()

    # ================================================================ connection
    def connect(self, url: str, timeout: float = 10.0) -> None:
        from mavsdk import ComponentType, Configuration, ConnectionResult, Mavsdk
        from mavsdk.plugins.action import Action
        from mavsdk.plugins.mavlink_direct import MavlinkDirect
        from mavsdk.plugins.mission_raw import MissionRaw
        from mavsdk.plugins.mocap import Mocap
        from mavsdk.plugins.offboard import Offboard
        from mavsdk.plugins.param import Param
        from mavsdk.plugins.telemetry import Telemetry

        link = parse_link(url)
        self.url = link.url
        _route_mavsdk_logs()
        config = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
        self._mavsdk = Mavsdk(config)
        result = self._mavsdk.add_any_connection(link.mavsdk_url())
        if result != ConnectionResult.SUCCESS:
            self.close()
            raise LinkError(f"connect: MAVSDK cannot open {url}: {result.name}")
        system = self._mavsdk.first_autopilot(timeout)
        if system is None:
            self.close()
            raise LinkError(f"connect: no autopilot heartbeat on {url} within {timeout:g} s")
        self._system = system
        self.action = Action(system)
        self.telemetry = Telemetry(system)
        self.mission_raw = MissionRaw(system)
        self.offboard = Offboard(system)
        self.mocap = Mocap(system)
        self.param = Param(system)
        self.direct = MavlinkDirect(system)
        self._subscribe()
        if self.options.imu_rate_hz > 0:
            try:
                self.telemetry.set_rate_imu(self.options.imu_rate_hz)
            except MavsdkError as err:  # TelemetryError on a refusal
                log.warning("vehicle refused a %g Hz IMU stream: %s",
                            self.options.imu_rate_hz, err)

    def close(self) -> None:
        self._stop.set()
        if self._yaw_thread is not None:
            self._yaw_thread.join(timeout=2.0)
        if self._mavsdk is not None:
            try:
                self._mavsdk.destroy()
            finally:
                self._mavsdk = None
                self._system = None

    def _subscribe(self) -> None:
        t = self.telemetry
        t.subscribe_attitude_quaternion(self._on_quaternion)
        t.subscribe_attitude_angular_velocity_body(self._on_rates)
        t.subscribe_armed(lambda v, _ud: self._set("_armed", bool(v)))
        t.subscribe_in_air(lambda v, _ud: self._set("_in_air", bool(v)))
        t.subscribe_flight_mode(self._on_mode)
        t.subscribe_battery(self._on_battery)
        t.subscribe_health(lambda h, _ud: self._set("_armable_flag", bool(h.is_armable)))
        if self.options.imu_rate_hz > 0:  # 200 Hz of Python callbacks: only when wanted
            t.subscribe_imu(self._on_imu)
        self.mission_raw.subscribe_mission_progress(self._on_progress)
        self.direct.subscribe_message("LOCAL_POSITION_NED", self._on_local_position)
        self.direct.subscribe_message("MISSION_ITEM_REACHED", self._on_reached)
        self.direct.subscribe_message("HOME_POSITION", self._on_home)

    # ---------------------------------------------------------------- callbacks
    def _set(self, name: str, value: Any) -> None:
        setattr(self, name, value)
        self._hub.touch()

    def _on_quaternion(self, q: Any, _ud: Any) -> None:
        v = np.array([q.w, q.x, q.y, q.z], dtype=float)
        n = float(np.linalg.norm(v))
        if not (np.all(np.isfinite(v)) and 0.5 < n < 1.5):
            return
        self._q_ned_frd = v / n
        self._hub.touch(q.timestamp_us / 1e6 if q.timestamp_us else None)

    def _on_rates(self, w: Any, _ud: Any) -> None:
        r = np.array([w.roll_rad_s, w.pitch_rad_s, w.yaw_rad_s], dtype=float)
        if np.all(np.isfinite(r)):
            self._rates_frd = r
        self._hub.touch()

    def _on_mode(self, mode: Any, _ud: Any) -> None:
        self._mode = _MODES.get(mode.name, FlightMode.UNKNOWN)
        self._hub.touch()

    def _on_battery(self, b: Any, _ud: Any) -> None:
        rem = b.remaining_percent / 100.0 if math.isfinite(b.remaining_percent) else math.nan
        self._battery = Battery(b.voltage_v, rem, b.current_battery_a)
        self._hub.touch()

    def _on_home(self, msg: Any, _ud: Any) -> None:
        # HOME_POSITION via MavlinkDirect: Telemetry's home has no local (x, y, z), which a
        # real PX4 needs (its local origin is the EKF origin, not home).
        if msg.system_id != self._system_id():
            return
        self._hub.touch()
        try:
            f = json.loads(msg.fields_json)
            geo = GeodeticHome(f["latitude"] / 1e7, f["longitude"] / 1e7, f["altitude"] / 1000.0)
            local = np.array([f["x"], f["y"], f["z"]], dtype=float)
        except (ValueError, KeyError, TypeError):
            return
        if np.all(np.isfinite(local)):
            self._hub.publish("home", Home(geo, frames.ned_to_enu(local)))

    def _on_imu(self, imu: Any, _ud: Any) -> None:
        a, g = imu.acceleration_frd, imu.angular_velocity_frd
        acc = np.array([a.forward_m_s2, a.right_m_s2, a.down_m_s2], dtype=float)
        gyro = np.array([g.forward_rad_s, g.right_rad_s, g.down_rad_s], dtype=float)
        if not (np.all(np.isfinite(acc)) and np.all(np.isfinite(gyro))):
            return
        t = imu.timestamp_us / 1e6
        self._hub.touch(t)
        self._hub.publish("imu", ImuReading(t, frames.frd_to_flu(acc), frames.frd_to_flu(gyro)))

    def _on_progress(self, p: Any, _ud: Any) -> None:
        self._mission_current, self._mission_total = int(p.current), int(p.total)
        self._hub.touch()

    def _on_reached(self, msg: Any, _ud: Any) -> None:
        try:
            seq = int(json.loads(msg.fields_json)["seq"])
        except (ValueError, KeyError, TypeError):
            return
        if msg.system_id == self._system_id() and seq not in self._reached:
            self._reached.append(seq)
        self._hub.touch()

    def _on_local_position(self, msg: Any, _ud: Any) -> None:
        if msg.system_id != self._system_id():
            return
        try:
            f = json.loads(msg.fields_json)
            t = float(f["time_boot_ms"]) / 1000.0
            ned = np.array([f["x"], f["y"], f["z"]], dtype=float)
            vel = np.array([f["vx"], f["vy"], f["vz"]], dtype=float)
        except (ValueError, KeyError, TypeError):
            return
        if not (np.all(np.isfinite(ned)) and np.all(np.isfinite(vel))):
            return
        self._hub.touch(t)
        q = self._q_ned_frd
        if q is None:
            return
        q_world_flu = frames.quat_ned_frd_to_world_flu(q)
        T = np.eye(4)
        T[:3, :3] = frames.quat_to_rot(q_world_flu)
        T[:3, 3] = frames.ned_to_enu(ned)
        self._hub.publish("state", VehicleState(
            t=t, world_from_body=T, velocity=frames.ned_to_enu(vel),
            angular_velocity=frames.frd_to_flu(self._rates_frd),
            q_world_flu=q_world_flu, armed=self._armed,
            in_air=self._in_air, mode=self._mode, battery=self._battery, home=self.home()))

    def _system_id(self) -> int:
        s = self._system
        if not hasattr(self, "_sysid"):
            self._sysid = s.get_system_id() if s is not None else 1
        return self._sysid

    def _flags(self) -> tuple[FlightMode, bool, bool]:
        return self._mode, self._armed, self._in_air

    def _armable(self) -> bool:
        return self._armable_flag

    # ================================================================ actions
    def _action(self, name: str, fn: Any, *args: Any) -> None:
        try:
            fn(*args)
        except MavsdkError as err:
            result = getattr(err, "result", None)
            rname = getattr(result, "name", str(err))
            if rname in _LINK_RESULTS:
                raise LinkError(f"{name}: no answer from {self.url} ({rname})") from None
            raise VehicleError(f"{name}: refused by the vehicle at {self.url}: {rname}") from None

    def arm(self) -> None:
        self._action("arm", self.action.arm)
        self.wait_until(lambda: self._armed or None, 5.0, "arm")

    def disarm(self) -> None:
        self._action("disarm", self.action.disarm)
        self.wait_until(lambda: (not self._armed) or None, 5.0, "disarm")

    def _takeoff(self, altitude_m: float) -> None:
        self._action(f"takeoff({altitude_m:g} m)", self.action.set_takeoff_altitude, altitude_m)
        self._action(f"takeoff({altitude_m:g} m)", self.action.takeoff)

    def _goto(self, position: np.ndarray, yaw: float | None) -> None:
        h = self.home()
        if h is None:
            raise VehicleError(f"goto: the vehicle at {self.url} has no home position")
        lat, lon, alt = h.origin().geodetic_from_world(position)
        yaw_deg = math.nan if yaw is None else math.degrees(frames.yaw_world_to_ned(yaw))
        self._action(f"goto({np.round(position, 2).tolist()})", self.action.goto_location,
                     lat, lon, alt, yaw_deg)

    def hold(self) -> None:
        self._action("hold", self.action.hold)
        self.wait_until(lambda: self._mode is FlightMode.HOLD or None, 5.0, "hold")

    def _land(self) -> None:
        self._action("land", self.action.land)

    def rtl(self) -> None:
        self._action("rtl", self.action.return_to_launch)

    def set_mode(self, mode: FlightMode) -> None:
        if mode is FlightMode.HOLD:
            return self.hold()
        if mode is FlightMode.MISSION:
            return self.start_mission()
        if mode is FlightMode.OFFBOARD:
            return self.offboard_start()
        from mavsdk.plugins.mavlink_direct import MavlinkMessage
        main, sub = px4_mode_numbers(mode)
        base = 1 | (128 if self._armed else 0)
        fields = {"target_system": self._system_id(), "target_component": 1,
                  "command": 176, "confirmation": 0, "param1": base, "param2": main,
                  "param3": sub, "param4": 0, "param5": 0, "param6": 0, "param7": 0}
        cmd = MavlinkMessage(message_name="COMMAND_LONG", system_id=0, component_id=0,
                             target_system_id=self._system_id(), target_component_id=1,
                             fields_json=json.dumps(fields))
        try:
            ack = self.direct.send_command(cmd)
        except MavsdkError as err:
            raise LinkError(f"set_mode({mode.value}): no answer from {self.url}: {err}") from None
        result = json.loads(ack.fields_json or "{}").get("result", -1)
        if result != 0:
            raise VehicleError(f"set_mode({mode.value}): refused by the vehicle at {self.url}: "
                               f"MAV_RESULT {result}")
        self.wait_until(lambda: self._mode is mode or None, 5.0, f"set_mode({mode.value})")

    # ---------------------------------------------------------------- parameters
    def get_param(self, name: str) -> float:
        """Read a parameter (tries float, then int, as PX4 types them)."""
        try:
            return self.param.get_param_float(name)
        except MavsdkError:
            try:
                return self.param.get_param_int(name)
            except MavsdkError as err:
                raise VehicleError(f"get_param({name}) failed on {self.url}: {err}") from None

    def set_param(self, name: str, value: float) -> None:
        """Set a parameter (int for Python ints, else float)."""
        fn = self.param.set_param_int if isinstance(value, int) else self.param.set_param_float
        self._action(f"set_param({name}={value})", fn, name, value)

    # ================================================================ offboard
    def set_position_setpoint(self, position: ArrayLike, yaw: float | None = None) -> None:
        from mavsdk.plugins.offboard import PositionNedYaw
        p = frames.enu_to_ned(np.asarray(position, dtype=float).reshape(3))
        if not np.all(np.isfinite(p)):
            raise VehicleError(f"position setpoint must be finite, got {p.tolist()}")
        yaw_deg = math.degrees(frames.yaw_world_to_ned(self._yaw_or_current(yaw)))
        with self._lock:  # no yaw-rate resend may overtake this setpoint
            self._yaw_rate_job = None
            self._has_setpoint = True
            self._action("set_position_setpoint", self.offboard.set_position_ned,
                         PositionNedYaw(float(p[0]), float(p[1]), float(p[2]), yaw_deg))

    def set_velocity_setpoint(self, velocity: ArrayLike, yaw: float | None = None,
                              yaw_rate: float | None = None) -> None:
        v = frames.enu_to_ned(np.asarray(velocity, dtype=float).reshape(3))
        if not np.all(np.isfinite(v)):
            raise VehicleError(f"velocity setpoint must be finite, got {v.tolist()}")
        yaw0 = self._yaw_or_current(yaw)
        with self._lock:
            self._has_setpoint = True
            if yaw_rate is not None:
                self._yaw_rate_job = (self.vehicle_time, yaw0, v, float(yaw_rate))
                if self._yaw_thread is None or not self._yaw_thread.is_alive():
                    self._yaw_thread = threading.Thread(target=self._yaw_rate_loop,
                                                        daemon=True, name="mavsdk-yaw-rate")
                    self._yaw_thread.start()
            else:
                self._yaw_rate_job = None
            self._send_velocity(v, yaw0)

    def _send_velocity(self, v_ned: np.ndarray, yaw_world: float) -> None:
        from mavsdk.plugins.offboard import VelocityNedYaw
        yaw_deg = math.degrees(frames.yaw_world_to_ned(yaw_world))
        self._action("set_velocity_setpoint", self.offboard.set_velocity_ned,
                     VelocityNedYaw(float(v_ned[0]), float(v_ned[1]), float(v_ned[2]), yaw_deg))

    def _yaw_rate_loop(self) -> None:
        while not self._stop.wait(1.0 / self.options.offboard_rate_hz):
            with self._lock:
                job = self._yaw_rate_job
                if job is None:
                    continue
                t0, yaw0, v, rate = job
                try:
                    self._send_velocity(v, yaw0 + rate * (self.vehicle_time - t0))
                except (VehicleError, LinkError) as err:
                    log.warning("yaw-rate setpoint failed: %s", err)

    def _yaw_or_current(self, yaw: float | None) -> float:
        if yaw is not None:
            return float(yaw)
        s = self.latest()
        return s.yaw if s is not None else math.pi / 2

    def offboard_start(self) -> None:
        try:
            active = self.offboard.is_active()
        except MavsdkError:
            active = False
        if not active and self._mode is not FlightMode.OFFBOARD:
            s = self.latest()
            if s is None:
                raise VehicleError("offboard_start: no telemetry yet to hold position at")
            # MAVSDK refuses to start without a setpoint; hold here unless one was set.
            if not self._has_setpoint:
                self.set_position_setpoint(s.position, s.yaw)
        self._action("offboard_start", self.offboard.start)
        self.wait_until(lambda: self._mode is FlightMode.OFFBOARD or None, 5.0, "offboard_start")

    def offboard_stop(self) -> None:
        with self._lock:
            self._yaw_rate_job = None
        self._has_setpoint = False
        self._action("offboard_stop", self.offboard.stop)  # MAVSDK switches to HOLD
        self.wait_until(lambda: self._mode is not FlightMode.OFFBOARD or None, 5.0,
                        "offboard_stop")

    # ================================================================ missions
    def upload_mission(self, mission: Mission, current: int = 0) -> None:
        from mavsdk.plugins.mission_raw import MissionItem
        h = self.home()
        raw = mission.to_mavlink(h.origin() if h else None, current=current)
        items = [MissionItem(seq=r.seq, frame=r.frame, command=r.command, current=r.current,
                             autocontinue=r.autocontinue, param1=r.param1, param2=r.param2,
                             param3=r.param3, param4=r.param4, x=r.x, y=r.y, z=r.z,
                             mission_type=0) for r in raw]
        self._action("upload_mission", self.mission_raw.upload_mission, items)
        self._reached = []
        self._mission_total = len(items)

    def _upload_fence_items(self, items: list) -> None:
        from mavsdk.plugins.mission_raw import MissionItem
        raw = [MissionItem(seq=r.seq, frame=r.frame, command=r.command, current=0,
                           autocontinue=0, param1=r.param1, param2=r.param2, param3=r.param3,
                           param4=r.param4, x=r.x, y=r.y, z=r.z, mission_type=1) for r in items]
        self._action("upload_geofence", self.mission_raw.upload_geofence, raw)

    def start_mission(self) -> None:
        self._action("start_mission", self.mission_raw.start_mission)
        self.wait_until(lambda: self._mode is FlightMode.MISSION or None, 5.0, "start_mission")

    def clear_mission(self) -> None:
        self._action("clear_mission", self.mission_raw.clear_mission)
        self._reached = []
        self._mission_total = 0

    def set_current_mission_item(self, index: int) -> None:
        self._action(f"set_current_mission_item({index})",
                     self.mission_raw.set_current_mission_item, index)

    def mission_progress(self) -> MissionProgress:
        total = self._mission_total
        reached = tuple(self._reached)
        # MissionRaw reports current == total once done: a fallback should MAVSDK have
        # dropped the last MISSION_ITEM_REACHED callback under load.
        finished = total > 0 and ((total - 1) in reached or self._mission_current >= total)
        return MissionProgress(self._mission_current, total, reached, finished)

    # ================================================================ external vision
    def send_vision_odometry(self, world_from_body: ArrayLike, velocity: ArrayLike,
                             covariance: ArrayLike | None, t: float,
                             velocity_covariance: ArrayLike | None = None,
                             reset_counter: int = 0, quality: int = 100) -> None:
        from mavsdk.plugins.mocap import (
            AngularVelocityBody,
            Covariance,
            Odometry,
            PositionBody,
            Quaternion,
            SpeedBody,
        )

        from flight.mavlink_vehicle import vision_odometry_fields
        (time_usec, _frame, _child, x, y, z, q, vx, vy, vz, rr, pr, yr, pose_cov, vel_cov,
         reset, _est, qual) = vision_odometry_fields(world_from_body, velocity, covariance, t,
                                                     velocity_covariance, reset_counter,
                                                     quality)
        odo = Odometry(
            time_usec=time_usec, frame_id=Odometry.MavFrame.LOCAL_FRD,
            position_body=PositionBody(x, y, z), q=Quaternion(*q),
            speed_body=SpeedBody(vx, vy, vz), angular_velocity_body=AngularVelocityBody(rr, pr, yr),
            pose_covariance=Covariance(pose_cov), velocity_covariance=Covariance(vel_cov),
            reset_counter=reset, estimator_type=Odometry.MavEstimatorType.VIO,
            quality_percent=qual)
        self._action("send_vision_odometry", self.mocap.set_odometry, odo)


_MODES = {
    "READY": FlightMode.READY, "TAKEOFF": FlightMode.TAKEOFF, "HOLD": FlightMode.HOLD,
    "MISSION": FlightMode.MISSION, "RETURN_TO_LAUNCH": FlightMode.RTL, "LAND": FlightMode.LAND,
    "OFFBOARD": FlightMode.OFFBOARD, "MANUAL": FlightMode.MANUAL, "ALTCTL": FlightMode.ALTCTL,
    "POSCTL": FlightMode.POSCTL, "ACRO": FlightMode.ACRO, "STABILIZED": FlightMode.STABILIZED,
}

__all__ = ["MavsdkVehicle"]
